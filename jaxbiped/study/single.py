"""Single runs: one walk with a push, simulated once with its recording and its metrics, for
``jaxbiped simulate`` (the figures: ``jaxbiped.plots.single``)."""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxbiped import engine, metrics, pipeline
from jaxbiped.physics import kinematics
from jaxbiped.errors import SpecError
from jaxbiped.study import paths, validate
from jaxbiped.study.variants import VARIANTS, with_variant


@functools.partial(jax.jit, static_argnums=0)
def _run(cfg, params):
    """(StepOut series, Metrics, support hull (heel, toe) series, feet (n, 2, 3), stick figure) of one run."""
    robot = params.robot
    _, acc, out = pipeline.simulate(cfg, params, pipeline.initial_state(cfg, params), metrics.observer(),
                                    record=lambda s, o: o)
    hull = jax.vmap(metrics.support_hull, in_axes=(0, None))(out, robot)
    feet = jax.vmap(lambda q: kinematics.feet(robot, q, jnp.zeros_like(q)).x)(out.q)
    stick = jax.vmap(lambda q: stick_points(robot, q))(out.q)
    return out, acc.m, hull, feet, stick


def run_single(duration=None, push_force=15.0, push_start=1.8, push_duration=0.2, float64=False, dt=1e-3,
               record_every=5, walk_steps=4, t_stand=1.0, overrides=None, variant=None):
    """Walk ``walk_steps`` steps of the GCIPM gait under the paper's impedance controller and take a push from
    behind at the base centre. By default the run goes on through the stop transition and ``t_stand`` [s] of
    standing still (``duration`` [s] overrides). Returns a dict of numpy arrays (time series; ``stick`` holds
    the stick figure's points, see ``stick_points``, and ``push_point`` the push's application point in W) and
    a ``summary`` dict of scalars. overrides: {dotted path: value} applied first (a parameter file, e.g. tuned
    compensator gains with ``"comp.kind" = 1``); the push arguments, walk_steps and the compensator variant
    ``variant`` (a name of ``study.variants.VARIANTS``, or None: as the parameters say) are set after them.
    Raises ``SpecError`` for inconsistent parameters (before compiling). float64 needs jax_enable_x64
    (``engine.require_x64``). The summary's fell, diverged and t_fall are ``jaxbiped.metrics``' (the same
    definition as a sweep's); the run is frozen at its fall or divergence (as in a sweep), and the summary's
    margin (``metrics.support_margin``), tracking errors and pitch cover the samples up to it."""
    engine.require_x64("float64" if float64 else "float32")
    dtype = jnp.float64 if float64 else jnp.float32
    params = paths.apply_overrides(pipeline.default_params(), overrides or {})
    if variant is not None:
        if variant not in VARIANTS:
            raise SpecError(f"unknown compensator variant {variant!r} (variants: {', '.join(VARIANTS)})")
        params = dataclasses.replace(params, comp=with_variant(params.comp, variant))
    params = dataclasses.replace(params, walk_steps=jnp.asarray(float(walk_steps)), push=dataclasses.replace(
        params.push, force=jnp.asarray(push_force), start=jnp.asarray(push_start),
        duration=jnp.asarray(push_duration)))
    gp = params.gait
    if duration is None:
        duration = float(gp.t_hold + gp.t_start + walk_steps * gp.T + gp.t_stop) + t_stand
    n = int(round(duration / dt / record_every)) * record_every
    cfg = pipeline.Config(pipeline.StepConfig(dt=dt), n_steps=n, record_every=record_every)
    validate.check(jax.tree_util.tree_map(np.asarray, params), dt, duration=duration)
    params = pipeline.canonical(params, dtype)
    out, m, hull, feet, stick = _run(cfg, params)
    out, m = jax.tree_util.tree_map(np.asarray, (out, m))
    heel, toe = np.asarray(hull[0]), np.asarray(hull[1])
    feet = np.asarray(feet)
    stick = jax.tree_util.tree_map(np.asarray, stick)
    push_point = out.q[:, :2] + np.asarray(jax.vmap(lambda q: kinematics.rot(q[2], params.push.point))(
        jnp.asarray(out.q)))
    res = dict(t=out.t, q=out.q, zmp=out.zmp, fz=out.fz, f_push=out.f_push, feet=feet, heel=heel, toe=toe,
               base_ref=out.cmd.base_ref, support=out.cmd.support, stick=stick, push_point=push_point)
    # the run is frozen at its fall (metrics.observer): the summary covers the samples up to it
    upto = out.t <= (float(m.t_fall) if np.isfinite(m.t_fall) else np.inf)
    ok = np.isfinite(heel) & np.isfinite(toe) & upto
    margin = np.minimum(out.zmp - heel, toe - out.zmp)[ok]
    err = lambda i: float(np.max(np.abs(out.q[upto, i] - out.cmd.base_ref[upto, i])))  # noqa: E731
    res["summary"] = dict(duration_s=duration, push_force_N=push_force, walk_steps=walk_steps,
                          fell=float(m.fell), diverged=float(m.diverged),
                          t_fall_s=float(m.t_fall) if np.isfinite(m.t_fall) else None,
                          min_zmp_margin_m=float(margin.min()) if margin.size else float("nan"),
                          base_height_err_max_m=err(1), base_x_err_max_m=err(0),
                          base_pitch_max_rad=float(np.max(np.abs(out.q[upto, 2]))))
    return res


def stick_points(robot, q):
    """Points of the stick figure at one configuration q (9,), in W [m] (pure jnp; vmap over samples).

    Returns a dict: ``base`` (5, 2) the closed outline of the base (a 0.12 x 0.30 m block standing on the hip,
    turned with the pitch), ``legs`` (2, 5, 2) left and right hip, knee, ankle, sole centre (the foot's
    reference point) and the ankle again, ``soles`` (2, 2, 2) heel and toe of each sole."""
    kin = kinematics.legs(robot, q)
    o = q[:2]
    joints = o[None, None] + kin.joints_rel[:, 1:]  # (2, 3, 2) hip, knee, ankle
    ref = o[None, None] + kinematics.segment_points(kin, 2, kinematics.foot_ref_local(robot))  # (2, 1, 2)
    soles = o[None, None] + kinematics.segment_points(kin, 2, kinematics.sole_points_local(robot, 2))  # (2, 2, 2)
    legs = jnp.concatenate([joints, ref, joints[:, 2:3]], axis=1)
    box = jnp.asarray([[-0.06, 0.0], [0.06, 0.0], [0.06, 0.30], [-0.06, 0.30], [-0.06, 0.0]], q.dtype)
    base = o[None] + kinematics.rot(q[2], box + robot.p_hip[None])
    return dict(base=base, legs=legs, soles=soles)


