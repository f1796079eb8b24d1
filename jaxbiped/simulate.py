"""Single runs: simulate one scenario and plot it (paper Fig. 4 / Fig. 8 style)."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np


def run_single(duration=3.0, push_force=15.0, push_start=1.8, push_duration=0.2, float64=False, dt=1e-3,
               record_every=5):
    """Stand on the compliant ground under joint PD servos and take a push from behind at the base centre.

    Returns a dict of numpy arrays (time series) and a ``summary`` dict of scalars."""
    import jax
    import jax.numpy as jnp

    if float64:
        jax.config.update("jax_enable_x64", True)
    from jaxbiped import kinematics, model, pipeline

    dtype = jnp.float64 if float64 else jnp.float32
    n = int(round(duration / dt / record_every)) * record_every
    cfg = pipeline.Config(dt=dt, n_steps=n, record_every=record_every, controller="pd")
    params = pipeline.default_params()
    params = dataclasses.replace(params, push=dataclasses.replace(
        params.push, force=jnp.asarray(push_force), start=jnp.asarray(push_start),
        duration=jnp.asarray(push_duration)))
    q0 = model.standing_pose(params.robot, 0.6)
    s0 = pipeline.canonical(pipeline.initial_state(cfg, params, q0), dtype)
    _, out = pipeline.rollout(cfg, params, s0)
    out = jax.tree_util.tree_map(np.asarray, out)
    robot = params.robot
    feet_x = np.asarray(jax.vmap(lambda q: kinematics.feet(robot, q, jnp.zeros_like(q)).x)(jnp.asarray(out.q)))
    half = float(robot.sole_length) / 2
    res = dict(t=out.t, q=out.q, zmp=out.zmp, fz=out.fz, f_push=out.f_push, feet_x=feet_x,
               heel=feet_x[:, :, 0].min(1) - half - float(robot.ankle_x),
               toe=feet_x[:, :, 0].max(1) + half - float(robot.ankle_x))
    margin = np.minimum(res["zmp"] - res["heel"], res["toe"] - res["zmp"])
    res["summary"] = dict(duration_s=duration, push_force_N=push_force, min_zmp_margin_m=float(margin.min()),
                          base_height_min_m=float(out.q[:, 1].min()), base_pitch_max_rad=float(np.abs(out.q[:, 2]).max()),
                          fell=float(out.q[:, 1].min() < 0.4))
    return res


def plot_single(res, out_dir):
    """Write ``single.png``: ZMP with the support bounds, base height and pitch, vertical foot forces."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    t = res["t"]
    fig, ax = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    ax[0].fill_between(t, res["heel"], res["toe"], color="0.9", label="support polygon")
    ax[0].plot(t, res["zmp"], "k", lw=1, label="ZMP")
    ax[0].set_ylabel("x [m]")
    ax[0].legend(loc="upper left", fontsize=8)
    ax[1].plot(t, res["q"][:, 1], "C0")
    ax[1].set_ylabel("base height [m]")
    ax[2].plot(t, np.degrees(res["q"][:, 2]), "C1")
    ax[2].set_ylabel("base pitch [deg]")
    ax[3].plot(t, res["fz"][:, 0], "C2", label="left")
    ax[3].plot(t, res["fz"][:, 1], "C3", label="right")
    ax[3].plot(t, res["f_push"][:, 0], "C4--", label="push F_x")
    ax[3].set_ylabel("force [N]")
    ax[3].set_xlabel("t [s]")
    ax[3].legend(loc="upper right", fontsize=8)
    fig.suptitle(f"jaxbiped single run: push {res['summary']['push_force_N']:.1f} N")
    fig.tight_layout()
    path = out_dir / "single.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]
