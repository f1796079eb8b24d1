"""Single runs: simulate one scenario and plot it (paper Fig. 4 / Fig. 8 style)."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np


def run_single(duration=None, push_force=15.0, push_start=1.8, push_duration=0.2, float64=False, dt=1e-3,
               record_every=5, walk_steps=4):
    """Walk ``walk_steps`` steps of the GCIPM gait under the paper's impedance controller and take a push from
    behind at the base centre. The run ends with the last step's double support (the stop transition is not
    stable yet). Returns a dict of numpy arrays (time series) and a ``summary`` dict of scalars."""
    import jax
    import jax.numpy as jnp

    if float64:
        jax.config.update("jax_enable_x64", True)
    from jaxbiped import kinematics, pipeline

    dtype = jnp.float64 if float64 else jnp.float32
    params = pipeline.default_params()
    params = dataclasses.replace(params, walk_steps=jnp.asarray(float(walk_steps)), push=dataclasses.replace(
        params.push, force=jnp.asarray(push_force), start=jnp.asarray(push_start),
        duration=jnp.asarray(push_duration)))
    gp = params.gait
    if duration is None:
        duration = float(gp.t_hold + gp.t_start + walk_steps * gp.T)
    n = int(round(duration / dt / record_every)) * record_every
    cfg = pipeline.Config(dt=dt, n_steps=n, record_every=record_every)
    s0 = pipeline.canonical(pipeline.initial_state(cfg, params, pipeline.walk_initial_pose(params)), dtype)
    _, out = pipeline.rollout(cfg, params, s0)
    out = jax.tree_util.tree_map(np.asarray, out)
    robot = params.robot
    feet = np.asarray(jax.vmap(lambda q: kinematics.feet(robot, q, jnp.zeros_like(q)).x)(jnp.asarray(out.q)))
    half = float(robot.sole_length) / 2
    loaded = out.fz > 1.0
    heel = np.where(loaded, feet[:, :, 0] - half, np.inf).min(1)
    toe = np.where(loaded, feet[:, :, 0] + half, -np.inf).max(1)
    res = dict(t=out.t, q=out.q, zmp=out.zmp, fz=out.fz, f_push=out.f_push, feet=feet, heel=heel, toe=toe,
               base_ref=out.cmd.base_ref, support=out.cmd.support)
    ok = np.isfinite(heel) & np.isfinite(toe)
    margin = np.minimum(out.zmp - heel, toe - out.zmp)[ok]
    fell = bool(~np.isfinite(out.q).all() or out.q[:, 1].min() < 0.45)
    res["summary"] = dict(duration_s=duration, push_force_N=push_force, walk_steps=walk_steps,
                          min_zmp_margin_m=float(margin.min()) if margin.size else float("nan"),
                          base_height_err_max_m=float(np.nanmax(np.abs(out.q[:, 1] - out.cmd.base_ref[:, 1]))),
                          base_x_err_max_m=float(np.nanmax(np.abs(out.q[:, 0] - out.cmd.base_ref[:, 0]))),
                          base_pitch_max_rad=float(np.nanmax(np.abs(out.q[:, 2]))), fell=float(fell))
    return res


def plot_single(res, out_dir):
    """Write ``walk.png`` (paper Fig. 4 / Fig. 8 style): ZMP with the support bounds, base height and pitch
    against their references, joint angles, and the feet's trajectories."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
    fig.suptitle(f"jaxbiped: {s['walk_steps']} steps, push {s['push_force_N']:.1f} N; "
                 f"min ZMP margin {100 * s['min_zmp_margin_m']:.1f} cm; fell={bool(s['fell'])}")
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
