"""The paper's Figs. 4-8 from the study's results (``jaxbiped.study.paper.run_study``'s dict, numpy arrays
only): ZMP with the support polygon, the push with and without compensation, the desired base acceleration,
the base height and the left foot's path."""
from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

FIGURES = (("fig4_nominal_zmp.png", "nominal walk: ZMP and the support-foot bounds (Fig. 4)"),
           ("fig5_push_zmp.png", "ZMP during and after the push, with and without compensation (Fig. 5)"),
           ("fig6_desired_accel.png", "desired extra base vertical acceleration, cubic vs quintic (Fig. 6)"),
           ("fig7_base_height.png", "base height, desired and actual: none / cubic / quintic (Fig. 7)"),
           ("fig8_left_foot.png", "left-foot trajectory (Fig. 8)"))


STYLE = {"nominal": ("0.4", "-"), "push_none": ("C3", "-"), "push_cubic": ("C0", "-"),
         "push_quintic": ("C2", "-"), "push_ref9": ("C4", "--")}
LABEL = {"nominal": "nominal (no push)", "push_none": "push, no compensation", "push_cubic": "push, cubic return",
         "push_quintic": "push, quintic return", "push_ref9": "push, ref. [9]"}


def _ds_spans(c, ax, i, t0, t1):
    """Shade case i's samples outside the compensator's single-support gate within [t0, t1]."""
    t = c.t
    ss = c.out.cmd.ss[i] > 0.5
    edges = np.flatnonzero(np.diff(ss.astype(int)))
    bounds = np.concatenate([[0], edges + 1, [len(t)]])
    for a, b in zip(bounds[:-1], bounds[1:]):
        if not ss[a] and t[b - 1] >= t0 and t[a] <= t1:
            ax.axvspan(max(t[a], t0), min(t[b - 1], t1), color="0.93", lw=0)


def _push_span(c, ax):
    ax.axvspan(c.ps, c.pe, color="C3", alpha=0.12, lw=0, label=f"push {c.study['push_force']:g} N")


def _save(c, fig, name):
    fig.tight_layout()
    path = c.out_dir / name
    fig.savefig(path, dpi=110)
    plt.close(fig)
    c.files.append(path)


def _fig4(c):
    """Fig. 4: the nominal walk's ZMP with the support polygon, and d with the safety region."""
    i = c.idx["nominal"]
    heel, toe = c.res["hull"][0][i], c.res["hull"][1][i]
    ok = np.isfinite(heel) & np.isfinite(toe)
    fig, ax = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
    ax[0].fill_between(c.t[ok], heel[ok], toe[ok], color="0.85", label="support polygon (loaded soles)")
    ax[0].plot(c.t[ok], heel[ok], "0.5", lw=0.7)
    ax[0].plot(c.t[ok], toe[ok], "0.5", lw=0.7)
    ax[0].plot(c.t, c.out.zmp[i], "k", lw=1, label="ZMP")
    ax[0].set_ylabel("x [m]")
    ax[0].legend(loc="upper left", fontsize=8)
    ax[0].set_title("Fig. 4: ZMP without disturbance (nominal walk)")
    _ds_spans(c, ax[1], i, c.t[0], c.t[-1])
    ax[1].plot(c.t, 100 * c.out.cmd.d[i], "k", lw=1, label="d = support-foot ZMP - sole centre")
    for y, s, lab in ((c.half, "-", "heel / toe"), (-c.half, "-", None), (c.d0, ":", "safety region ±d0"), (-c.d0, ":", None)):
        ax[1].axhline(100 * y, color="C3" if s == "-" else "C0", ls=s, lw=0.8, label=lab)
    ax[1].set_ylabel("d [cm]")
    ax[1].set_xlabel("t [s] (grey: double support / load transfer, d not gated)")
    ax[1].legend(loc="lower left", fontsize=8, ncol=3)
    _save(c, fig, FIGURES[0][0])


def _fig5(c):
    """Fig. 5: d during and after the push for every case, and its deviation from the nominal walk."""
    t0, t1 = 1.5, min(3.6, c.t[-1])
    w = (c.t >= t0) & (c.t <= t1)
    fig, ax = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    _ds_spans(c, ax[0], c.idx["push_none"], t0, t1)
    _push_span(c, ax[0])
    for n in ("nominal", "push_none", "push_cubic", "push_quintic", "push_ref9"):
        col, ls = c.style[n]
        ax[0].plot(c.t[w], 100 * c.out.cmd.d[c.idx[n]][w], color=col, ls=ls, lw=1, label=c.label[n])
    ax[0].axhline(100 * c.half, color="k", lw=1)
    ax[0].text(t0 + 0.01, 100 * c.half - 0.8, "toe", fontsize=8)
    ax[0].axhline(100 * c.d0, color="0.5", ls=":", lw=0.8)
    ax[0].text(t0 + 0.01, 100 * c.d0 + 0.3, "d0", fontsize=8)
    ax[0].axhline(100 * float(c.p.comp.d_boundary[c.idx["push_ref9"]]), color="C4", ls=":", lw=0.8)
    ax[0].set_ylabel("d [cm]")
    ax[0].set_ylim(-12, 12)
    ax[0].legend(loc="lower left", fontsize=7, ncol=2)
    ax[0].set_title(f"Fig. 5: ZMP (support foot) when pushed from behind by {c.study['push_force']:g} N")
    comp0 = c.out.cmd.ss[0] > 0.5
    for n in ("push_none", "push_cubic", "push_quintic", "push_ref9"):
        j = c.idx[n]
        col, ls = c.style[n]
        dev = np.where(comp0 & (c.out.cmd.ss[j] > 0.5), 1000 * (c.out.cmd.d[j] - c.out.cmd.d[0]), np.nan)
        ax[1].plot(c.t[w], dev[w], color=col, ls=ls, lw=1, label=c.label[n])
    ax[1].axhspan(-1000 * c.study['settle_band_m'], 1000 * c.study['settle_band_m'], color="C2", alpha=0.1, label="±5 mm settle band")
    for y in (-1000 * c.study['settle_band_2mm_m'], 1000 * c.study['settle_band_2mm_m']):
        ax[1].axhline(y, color="C2", ls=":", lw=0.8)
    for n in ("push_cubic", "push_quintic"):
        ts = c.res["rows"][n]["return_start_s"] if "rows" in c.res else None
        if ts is not None:
            ax[1].axvline(ts, color=c.style[n][0], ls="--", lw=0.8)
    ax[1].set_ylim(-15, 15)
    ax[1].set_ylabel("d - d_nominal [mm]")
    ax[1].set_xlabel("t [s] (grey: double support; dashed: return starts; single support only below)")
    ax[1].legend(loc="lower right", fontsize=7, ncol=2)
    _save(c, fig, FIGURES[1][0])


def _fig6(c):
    """Fig. 6: the desired extra base vertical acceleration, cubic vs quintic return."""
    t0, t1 = 1.7, min(2.6, c.t[-1])
    w = (c.t >= t0) & (c.t <= t1)
    fig, ax = plt.subplots(figsize=(9, 3.8))
    _push_span(c, ax)
    for n in ("push_cubic", "push_quintic"):
        col, ls = c.style[n]
        ax.plot(c.t[w], c.out.cmd.comp_udd[c.idx[n]][w], color=col, ls=ls, lw=1.2, label=c.label[n])
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("desired extra base zdd [m/s^2]")
    ax.set_title(f"Fig. 6: desired base vertical acceleration (pushed by {c.study['push_force']:g} N)")
    ax.legend(fontsize=8)
    _save(c, fig, FIGURES[2][0])


def _fig7(c):
    """Fig. 7: base height, desired and actual, with no, cubic and quintic compensation."""
    t0, t1 = 1.5, min(3.2, c.t[-1])
    w = (c.t >= t0) & (c.t <= t1)
    fig, ax = plt.subplots(figsize=(9, 4.2))
    _push_span(c, ax)
    for n in ("push_none", "push_cubic", "push_quintic"):
        col, _ = c.style[n]
        j = c.idx[n]
        ax.plot(c.t[w], 100 * (c.out.cmd.base_ref[j][w, 1] - c.Hz), color=col, ls="--", lw=1, label=f"{c.label[n]}: desired")
        ax.plot(c.t[w], 100 * (c.out.q[j][w, 1] - c.Hz), color=col, ls="-", lw=1.2, label=f"{c.label[n]}: actual")
    ax.axhline(100 * float(c.p.comp.h_max[c.idx["push_quintic"]]), color="0.5", ls=":", lw=0.8)
    ax.text(t0 + 0.01, 100 * float(c.p.comp.h_max[c.idx["push_quintic"]]) + 0.05, "h_max", fontsize=8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("base height - nominal [cm]")
    ax.set_title("Fig. 7: modification of the base height")
    ax.legend(fontsize=7, ncol=2, loc="upper right")
    _save(c, fig, FIGURES[3][0])


def _fig8(c):
    """Fig. 8: the left foot's path, and its height with the base's over time."""
    feet = c.res["feet"]
    fig, ax = plt.subplots(2, 1, figsize=(9, 6.5))
    for n in ("nominal", "push_none", "push_cubic", "push_quintic"):
        col, ls = c.style[n]
        j = c.idx[n]
        ax[0].plot(feet[j][:, 0, 0], 100 * feet[j][:, 0, 1], color=col, ls=ls, lw=1, label=c.label[n])
        ax[1].plot(c.t, 100 * feet[j][:, 0, 1], color=col, ls=ls, lw=1, label=f"{c.label[n]}")
    j = c.idx["push_quintic"]
    ax[1].plot(c.t, 100 * (c.out.q[j][:, 1] - c.Hz), color="C2", ls=":", lw=1.2, label="push, quintic: base height - nominal")
    _push_span(c, ax[1])
    ax[0].set_xlabel("left foot x [m]")
    ax[0].set_ylabel("left foot z [cm]")
    ax[0].set_title("Fig. 8: trajectory of the left foot (below the ankle)")
    ax[0].legend(fontsize=7)
    ax[1].set_xlabel("t [s]")
    ax[1].set_ylabel("z [cm]")
    ax[1].legend(fontsize=7, loc="upper left")
    _save(c, fig, FIGURES[4][0])


def plot_figures(res, out_dir):
    """Write ``FIGURES`` into out_dir; returns their paths."""
    out, p, st = res["out"], res["params"], res["study"]
    c = SimpleNamespace(res=res, out=out, p=p, study=st, out_dir=Path(out_dir), files=[], t=out.t[0],
                        half=0.5 * float(p.robot.sole_length[0]), d0=float(p.comp.d0[0]), Hz=float(p.gait.Hz[0]),
                        ps=st["push_start"], pe=st["push_start"] + st["push_duration"],
                        idx={n: i for i, n in enumerate(st["cases"])}, style=STYLE, label=LABEL)
    for fig in (_fig4, _fig5, _fig6, _fig7, _fig8):
        fig(c)
    return c.files


