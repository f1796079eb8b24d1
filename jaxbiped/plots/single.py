"""Figures of a single run (``jaxbiped.study.single.run_single``'s dict): the time series in the style of the
paper's Figs. 4 and 8, and a stick-figure animation. matplotlib and numpy only."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import animation  # noqa: E402


def plot_single(res, out_dir):
    """Write ``walk.png`` (paper Fig. 4 / Fig. 8 style): ZMP with the support bounds, base height and pitch
    against their references, joint angles, and the feet's trajectories."""
    out_dir = Path(out_dir)
    t, q = res["t"], res["q"]
    fig, ax = plt.subplots(5, 1, figsize=(9, 12), sharex=True)
    ok = np.isfinite(res["heel"]) & np.isfinite(res["toe"])
    ax[0].fill_between(t[ok], res["heel"][ok], res["toe"][ok], color="0.88", label="support polygon")
    ax[0].plot(t, res["zmp"], "k", lw=1, label="ZMP")
    push = np.abs(res["f_push"][:, 0]) > 1e-6
    if push.any():
        ax[0].axvspan(t[push][0], t[push][-1], color="C3", alpha=0.15, label=f"push {res['summary']['push_force_N']:.0f} N")
    ax[0].set_ylabel("x [m]")
    ax[0].legend(loc="upper left", fontsize=8)
    ax[1].plot(t, q[:, 1], "C0", label="base z")
    ax[1].plot(t, res["base_ref"][:, 1], "C0--", lw=0.8, label="reference")
    ax[1].set_ylabel("base height [m]")
    ax[1].legend(loc="upper left", fontsize=8)
    ax[2].plot(t, np.degrees(q[:, 2]), "C1")
    ax[2].set_ylabel("base pitch [deg]")
    names = ["hip L", "knee L", "ankle L", "hip R", "knee R", "ankle R"]
    for j in range(6):
        ax[3].plot(t, np.degrees(q[:, 3 + j]), f"C{j}", ls="-" if j < 3 else "--", lw=1, label=names[j])
    ax[3].set_ylabel("joint angle [deg]")
    ax[3].legend(loc="upper left", fontsize=7, ncol=6)
    ax[4].plot(t, res["feet"][:, 0, 1] * 100, "C2", label="left foot z")
    ax[4].plot(t, res["feet"][:, 1, 1] * 100, "C3", label="right foot z")
    ax[4].set_ylabel("foot height [cm]")
    ax[4].set_xlabel("t [s]")
    ax[4].legend(loc="upper left", fontsize=8)
    s = res["summary"]
    if s.get("t_fall_s") is not None:  # the run is frozen from its fall on
        for a in ax:
            a.axvline(s["t_fall_s"], color="k", ls="--", lw=1)
        ax[0].text(s["t_fall_s"], ax[0].get_ylim()[1], " fell (frozen from here)", va="top", fontsize=8)
    end = f"fell at t = {s['t_fall_s']:.2f} s" if s.get("t_fall_s") is not None else "did not fall"
    fig.suptitle(f"jaxbiped: {s['walk_steps']:g} steps, push {s['push_force_N']:.1f} N; "
                 f"min ZMP margin {100 * s['min_zmp_margin_m']:.1f} cm; {end}")
    fig.tight_layout()
    path = out_dir / "walk.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(9, 3))
    ax.plot(res["feet"][:, 0, 0], res["feet"][:, 0, 1] * 100, "C2", label="left foot")
    ax.plot(res["feet"][:, 1, 0], res["feet"][:, 1, 1] * 100, "C3", label="right foot")
    ax.plot(q[:, 0], (q[:, 1] - q[0, 1]) * 100, "C0", label="base (z - z0)")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [cm]")
    ax.legend(fontsize=8)
    ax.set_title("Foot and base paths (paper Fig. 8 style)")
    fig.tight_layout()
    path2 = out_dir / "paths.png"
    fig.savefig(path2, dpi=100)
    plt.close(fig)
    return [path, path2]


def write_gif(res, path, fps=25, dpi=80, push_scale=0.01, max_frames=400):
    """Write a stick-figure animation of a run (``run_single``'s result) as a GIF at ``path``.

    Base, both legs (left green, right red, as in ``plot_single``), the soles, the ground, the ZMP as a marker
    on the ground (while the feet carry load) and the push as an arrow ending at its application point while
    it acts (``push_scale`` [m/N] long). The recorded samples are decimated to ``fps`` frames per second (real
    time), at most ``max_frames`` frames (longer runs are decimated further). Returns the path."""
    path = Path(path)
    t, st = np.asarray(res["t"]), res["stick"]
    dt_rec = float(t[1] - t[0]) if len(t) > 1 else 1.0 / fps
    every = max(1, int(round(1.0 / (fps * dt_rec))))
    idx = np.arange(0, len(t), every)
    if len(idx) > max_frames:
        idx = idx[np.linspace(0, len(idx) - 1, max_frames).round().astype(int)]
    legs, soles, base = st["legs"], st["soles"], st["base"]
    xs = np.concatenate([legs[..., 0].ravel(), soles[..., 0].ravel(), base[..., 0].ravel()])
    x_lo, x_hi = np.nanmin(xs) - 0.25, np.nanmax(xs) + 0.25
    z_hi = max(0.9, float(np.nanmax(base[..., 1])) + 0.1)
    fig, ax = plt.subplots(figsize=(min(12.0, 1.0 + 3.0 * (x_hi - x_lo) / (z_hi + 0.08)), 3.6))
    ax.set_xlim(x_lo, x_hi)
    ax.set_ylim(-0.08, z_hi)
    ax.set_aspect("equal")
    ax.axhline(0.0, color="0.3", lw=1.2)
    ax.fill_between([x_lo, x_hi], -0.08, 0.0, color="0.85", hatch="///", edgecolor="0.6", lw=0)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [m]")
    colors = ("C2", "C3")
    leg_lines = [ax.plot([], [], "-o", color=c, lw=2.5, ms=4, label=n)[0] for c, n in zip(colors, ("left", "right"))]
    sole_lines = [ax.plot([], [], "-", color=c, lw=4, solid_capstyle="butt")[0] for c in colors]
    base_line, = ax.plot([], [], "-", color="C0", lw=2)
    zmp_mark, = ax.plot([], [], "k^", ms=8, label="ZMP")
    text = ax.text(0.01, 0.97, "", transform=ax.transAxes, va="top", fontsize=9)
    ax.legend(loc="upper right", fontsize=7)
    f_push, p_push = np.asarray(res["f_push"]), np.asarray(res["push_point"])
    fz = np.asarray(res["fz"]).sum(1)
    arrow = [None]
    fig.tight_layout()

    def draw(i):
        for leg in (0, 1):
            leg_lines[leg].set_data(legs[i, leg, :, 0], legs[i, leg, :, 1])
            sole_lines[leg].set_data(soles[i, leg, :, 0], soles[i, leg, :, 1])
        base_line.set_data(base[i, :, 0], base[i, :, 1])
        on = fz[i] > 1.0  # the ZMP is drawn just below the ground line, pointing at it
        zmp_mark.set_data([res["zmp"][i]] if on else [], [-0.035] if on else [])
        if arrow[0] is not None:
            arrow[0].remove()
            arrow[0] = None
        F = f_push[i]
        if np.hypot(*F) > 1e-3:
            d = push_scale * F
            arrow[0] = ax.annotate("", xy=p_push[i], xytext=p_push[i] - d,
                                   arrowprops=dict(arrowstyle="-|>", color="C1", lw=2))
        text.set_text(f"t = {t[i]:.2f} s" + (f"   push {np.hypot(*F):.0f} N" if arrow[0] is not None else ""))
        return [*leg_lines, *sole_lines, base_line, zmp_mark, text]

    anim = animation.FuncAnimation(fig, draw, frames=idx, blit=False)
    anim.save(path, writer=animation.PillowWriter(fps=fps), dpi=dpi)
    plt.close(fig)
    return path
