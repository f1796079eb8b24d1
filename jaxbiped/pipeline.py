"""The simulation step and the one loop that runs it.

``step`` reads top to bottom like the paper: measure the ground contact (forces, foot wrenches, ZMP), the
gait's reference at t, the ZMP compensator, the impedance controller's torques, the push, the dynamics and the
integrator. Each line calls one module of ``jaxbiped.physics``.

``simulate`` is the only loop around the step: a ``lax.scan`` with an optional ``Observer`` (what a run
accumulates: the metrics, a tuning cost, the warm-start prefix's largest |d|; it may freeze the run) and an
optional recording (one sample every ``record_every`` steps). ``rollout`` records every sample's ``StepOut``;
``metrics.evaluate`` observes the metrics. A sweep runs ``simulate`` batch-last (``batch_last=True``): the
step is traced on per-run vectors directly, every leaf moved to (..., batch) at the loop's boundary
(docs/performance.md). Tuning differentiates a loss of ``simulate``.

Static versus traced: ``Config`` (and its ``StepConfig``) is a frozen, hashable dataclass passed as a static
argument (changing it recompiles); ``Params`` and ``State`` are pytrees whose every leaf is an array.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from jaxbiped.params import (Config, PDGains, Params, State, StepConfig, StepOut, default_compensator,
                             default_gait, default_ground, default_impedance, default_robot, initial_comp_state,
                             no_push, as_float)
from jaxbiped.physics import algebra as alg
from jaxbiped.physics import compensator, contact, controller, dynamics, gait, integrator, kinematics, push, recovery
from jaxbiped.physics.algebra import stage

__all__ = ["Config", "StepConfig", "Params", "State", "StepOut", "Observer", "default_params",
           "walk_initial_pose", "initial_state", "canonical", "step", "simulate", "rollout"]


def default_params() -> Params:
    """The package's defaults: ``default_robot``, flat ``default_ground``, no push, the PD servo holding the
    standing pose, the nominal gait, the impedance gains, 10 walking steps, no compensator."""
    robot = default_robot()
    q0 = _standing_pose(robot)
    return Params(robot, default_ground(), no_push(), PDGains(as_float([300.0] * 6), as_float([5.0] * 6), q0[3:]),
                  default_gait(), default_impedance(), as_float(10.0), default_compensator("none"))


# jitted: one small compile, where eager evaluation compiles ~40 single-operation programs (~1.5 s at startup)
_standing_pose = jax.jit(kinematics.standing_pose)


def walk_initial_pose(params: Params):
    """q (9,) standing at the start of the walk: feet at x = -S (left) and 0 (right), base at rest at the gait's
    initial x (over the rear foot), at the gait's base height, upright."""
    gp = params.gait
    x0 = gait.initial_base_x(gp)
    return kinematics.standing_pose(params.robot, gp.Hz, x=x0, dx_feet=(-gp.S - x0, -x0))


def _step_config(cfg: Config | StepConfig) -> StepConfig:
    return cfg if isinstance(cfg, StepConfig) else cfg.step


def initial_state(cfg: Config | StepConfig, params: Params, q0=None, qd0=None) -> State:
    """State at t = 0 (at rest at the walk's initial pose, sunk by the static sinkage, unless q0 (9,) is given)
    with the anchors at the sole
    points (no initial tangential spring force), in the dtype of the parameters (so a float32 run stays float32
    when x64 is enabled)."""
    if q0 is None:
        q0 = walk_initial_pose(params)
        # Sunk into the ground by the static sinkage of an even share of the weight per sole point, so that
        # every point starts loaded: at zero penetration the contact's stick/slip switch (and its implicit
        # tangential damper) flips on round-off, and the first step then amplified a 1e-16 difference to
        # ~1e-4 (docs/design-notes.md section 9).
        g, r = params.ground, params.robot
        share = r.total_mass * r.gravity / (2.0 * _step_config(cfg).n_contacts)
        q0 = q0.at[1].add(-(share / g.k_n) ** (1.0 / g.p))
    q0 = jnp.asarray(q0, dtype=jnp.result_type(params.robot.m_base))
    qd0 = jnp.zeros_like(q0) if qd0 is None else jnp.asarray(qd0, q0.dtype)
    pts = contact.sole_points(params.robot, q0, qd0, None, _step_config(cfg).n_contacts)
    p_ref = kinematics.feet(params.robot, q0, qd0).x[:, :2]
    wrench = contact.foot_wrench(pts, contact.forces(params.ground, pts, pts.p).f, p_ref)
    return State(jnp.zeros((), q0.dtype), q0, qd0, pts.p, jnp.zeros((), q0.dtype), wrench,
                 initial_comp_state(q0.dtype))


def canonical(tree, dtype):
    """Cast every leaf to ``dtype`` and drop weak types, so that a leaf replaced by a Python float (weakly
    typed) or by a float64 array does not trigger a new compilation or mixed-precision arithmetic."""
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype=dtype), tree)


# --------------------------------------------------------------------------------------------------- the step
def step(cfg: Config | StepConfig, params: Params, state: State):
    """One time step: (new State, StepOut). Jitted per ``StepConfig``: JAX traces the step once per such key
    and dtype and reuses it in every program that calls it (inlined there by XLA)."""
    return _step_jit(_step_config(cfg), params, state)


@functools.partial(jax.jit, static_argnums=0)
def _step_jit(cfg: StepConfig, params: Params, state: State):
    return _step(cfg, params, state)


@functools.partial(jax.jit, static_argnums=0)
def _step_last_jit(cfg: StepConfig, params: Params, state: State):
    # the batch-last step (``simulate(batch_last=True)``), jitted like ``step``: traced once per StepConfig,
    # dtype and batch and reused by every program that runs it (XLA inlines it)
    with jax.numpy_rank_promotion("allow"):
        return _step(cfg, params, state, trailing=1)


def _step(cfg: StepConfig, params: Params, state: State, trailing=0):
    """The step on any batch layout: ``trailing`` batch axes at the end of every leaf (0: one run, or vmapped;
    1: batch-last). The hot path works on nested lists of scalars, staged where many consumers share them
    (``jaxbiped.physics.algebra``); arrays are formed only for the state and the outputs."""
    p, s, robot = params, state, params.robot
    legs, blk, feet = _bodies(robot, s)
    with jax.named_scope("contact"):  # 1. ground forces, the measured foot wrenches, the ZMP
        ground = contact.measure(p.ground, robot, s.q, legs, feet, s.anchor, cfg.n_contacts, cfg.terrain)
    cs, ctl = _control(cfg, p, s, legs, blk, feet, ground, trailing)  # 2.-3.
    with jax.named_scope("push"):  # 4. the disturbance
        Q_push, f_push = push.push_force(p.push, s.q, s.t, legs[0]["cs"][0])
    with jax.named_scope("dynamics"):  # 5. dynamics and integration
        q, qd = integrator.advance(robot, s.q, s.qd, Q_push, ground.Q, ctl.tau, ctl.kd,
                                   contact.damping(feet, ground), cfg.dt, blk)
    out = _out(s, ctl, ground, f_push)
    new = State(s.t + cfg.dt, q, qd, alg.stack(ground.forces.anchor, s.q[0]), ctl.support, ctl.h_filt, cs)
    return new, out


def _bodies(robot, s):
    with jax.named_scope("kinematics"):  # bodies, feet, mass matrix and bias: computed once, shared
        legs = stage(kinematics.leg_scalars(robot, s.q, s.qd))
        blk = stage(dynamics.blocks_s(robot, s.q, s.qd, legs))
        feet = stage(kinematics.feet_s(robot, s.q, s.qd, legs))
    return legs, blk, feet


def _control(cfg, p, s, legs, blk, feet, ground, trailing):
    """Steps 2-3 of the step, from the contact's readings: (new CompState, ``controller.Control``)."""
    with jax.named_scope("compensator"):  # 2. the gait at t, the ZMP compensator's offset, the footsteps
        stride = s.comp.stride if cfg.recovery else None  # (static: without the baselines, the plan's footsteps)
        ref = stage(gait.walk_reference(p.gait, s.t, p.walk_steps, stride, p.comp.t_lock, p.comp.t_shift))
        x0 = s.q[0] + alg.rot(*legs[0]["cs"][0], p.robot.c_base[0], p.robot.c_base[1])[0]  # base CoM x
        # the swing leg (channel 2): its mass at the midpoint of the hip and the swing foot
        x_swing = jnp.where(s.support > 0.5, feet.x[0][0], feet.x[1][0])
        m_leg = p.robot.m_seg[0] + p.robot.m_seg[1] + p.robot.m_seg[2]
        cs, d, ss = compensator.update(p.comp, s.comp, s.t, cfg.dt, s.support, ground, ref.phase, x0,
                                       p.robot.m_base, 0.5 * (s.q[0] + x_swing), m_leg, cfg.refinements)
        if cfg.recovery:  # the capture-point step and its timing: where and when the landing foot goes
            # (docs/gait.md section 6, docs/compensator.md section 13)
            reach = kinematics.step_reach(p.robot, p.gait.Hz, p.comp.knee_min)
            half = 0.5 * p.robot.sole_length  # the feet's references are their soles' centres
            polygon = (jnp.minimum(ref.left.x, ref.right.x) - half, jnp.maximum(ref.left.x, ref.right.x) + half)
            stride = stage(recovery.stride_update(p.comp, s.comp.stride, p.gait, ref.phase, s.q[0], s.qd[0],
                                                  ref.base_x, ref.base_xd, cfg.dt, reach, polygon, p.walk_steps))
            cs = dataclasses.replace(cs, stride=stride)
    with jax.named_scope("controller"):  # 3. the impedance controller's torques (Sec. 3)
        ctl = controller.control(cfg.controller, cfg.dt, p, s, feet, blk, ground.wrench, cs, ref, d, ss, trailing,
                                 cfg.recovery)
    # the controller's sensitivity of the support wrench to the base's height, for the next step's sign rule
    cs = dataclasses.replace(cs, dh_dz=ctl.cmd.dh_dz)
    return cs, ctl


def _out(s, ctl, ground, f_push):
    return StepOut(s.t, s.q, s.qd, ctl.tau, ground.wrench, ground.zmp, ground.zmp_feet, ground.fz,
                   jnp.stack(f_push), ground.sole_x, ground.sole_angle, ground.sole_cos, ctl.cmd)


@functools.partial(jax.jit, static_argnums=0)
def control_from_forces(cfg: StepConfig, params: Params, state: State, f):
    """The controller half of ``step`` (steps 1-4 without the package's ground and dynamics) on the state of
    another engine: f (2, n_contacts, 2) the point forces (f_x, f_z) in W [N] that engine's ground applies at
    the sole points (``contact.readings``). Returns (State with the controller's parts advanced, t + dt and
    q, qd, anchor unchanged; StepOut of this step, its f_push the push to apply). One run, jitted per
    ``StepConfig``."""
    p, s, robot = params, state, params.robot
    legs, blk, feet = _bodies(robot, s)
    pts, R = stage(contact.sole_frame_s(robot, s.q, legs, feet, cfg.n_contacts))
    ground = contact.readings(s.q, pts, R, [[(f[leg, i, 0], f[leg, i, 1]) for i in range(cfg.n_contacts)]
                                            for leg in range(2)])
    cs, ctl = _control(cfg, p, s, legs, blk, feet, ground, 0)
    _, f_push = push.push_force(p.push, s.q, s.t, legs[0]["cs"][0])
    new = State(s.t + cfg.dt, s.q, s.qd, s.anchor, ctl.support, ctl.h_filt, cs)
    return new, _out(s, ctl, ground, f_push)


# --------------------------------------------------------------------------------------------------- the loop
class Observer(NamedTuple):
    """What a run accumulates while ``simulate`` steps it (one run's values; ``simulate`` vmaps them for a
    batch-last batch).

    init(params, state) -> carry; update(carry, params, out, i) -> carry, after step i (0-based, a traced
    int) with its ``StepOut``; stop(carry) -> () bool or None: from the step at which it is true on, the run's
    state is frozen (the step still runs, shapes are static, but its result is discarded)."""

    init: Callable[[Params, State], Any]
    update: Callable[[Any, Params, StepOut, jax.Array], Any]
    stop: Callable[[Any], jax.Array] | None = None


def _last(tree):
    return jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, 0, -1), tree)


def _first(tree):
    return jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, -1, 0), tree)


class _Layout(NamedTuple):
    """How ``simulate`` steps and observes its runs: batch-first (one run, vmapped by the caller) or batch-last."""
    advance: Callable  # state -> (state, StepOut)
    update: Callable | None  # the observer's update, vmapped over the batch where the layout needs it
    to_obs: Callable  # StepOut as the step gives it -> StepOut as the observer sees it
    freeze: Callable  # (stop, a, b) -> a where the run stopped, else b (state leaves)
    keep: Callable  # (live, a, b) -> a where the run is live, else b (carry leaves)
    state: State  # the initial state in the step's layout
    carry0: object  # the observer's initial carry (or the carry to continue from)


def _batch_first_layout(cfg, params, state, obs, carry, start):
    def advance(s):
        return step(cfg.step, params, s)

    carry0 = obs.init(params, state) if obs and carry is None else carry
    return _Layout(advance, obs.update if obs else None, lambda out: out, jnp.where, jnp.where, state, carry0)


def _batch_last_layout(cfg, params, state, obs, carry, start):
    P = _last(params)

    def advance(s):
        return _step_last_jit(cfg.step, P, s)

    per_run = start is not None and jnp.ndim(start) == 1
    update = jax.vmap(obs.update, in_axes=(0, 0, 0, 0 if per_run else None)) if obs else None
    freeze = lambda stop, a, b: jnp.where(jnp.broadcast_to(stop, a.shape), a, b)  # noqa: E731
    # a per-run flag against a batch-first carry leaf (batch, ...)
    keep = lambda live, a, b: jnp.where(jnp.reshape(live, live.shape + (1,) * (a.ndim - live.ndim)),  # noqa: E731
                                        a, b)
    carry0 = jax.vmap(obs.init)(params, state) if obs and carry is None else carry
    return _Layout(advance, update, _first, freeze, keep, _last(state), carry0)


def simulate(cfg: Config, params: Params, state: State, observer: Observer | None = None, record=None,
             batch_last=False, carry=None, start=None, horizon=None, hold=True):
    """Run ``cfg.n_steps`` steps from ``state`` (not jitted here: jit or vmap the caller).

    observer: an ``Observer`` or None. record: None, or a function (state before the step, StepOut) -> pytree
    recorded at the first step of every ``cfg.record_every`` steps (the steps run as a scan of windows of
    ``record_every`` steps).
    batch_last: params and state carry a leading batch axis; the step runs on (..., batch) leaves directly
    (``_step`` with trailing=1, NumPy broadcasting of per-run scalars against per-run vectors allowed there)
    and the observer is vmapped over the batch. Returns (final State, observer's carry or None, recording or
    None); batch axes lead.

    A run continued in segments (``engine.lanes``): carry, the observer's carry to continue from (default
    ``observer.init``); start, the index of the run's first step here (int32, () or (batch,) per run with
    batch_last; default 0), which the observer sees as step start + j; horizon (static int or None), the run's
    length in steps: from step index horizon on the run's state and carry stay as they are. A run of
    ``horizon`` steps simulated as consecutive segments, each starting where the last ended, goes through the
    same arithmetic as one call of ``horizon`` steps.

    hold (static): freeze a run's state where the observer stops it or past its horizon (default). False
    keeps only the observer's carry as it is there and lets the state go on: for a caller that discards the
    states of ended runs (``engine.lanes``), one select per state leaf and step less (~10 % of the step's
    time, docs/performance.md section 9). A lane's arithmetic is its own, so the other runs are unchanged,
    and XLA's CPU runtime flushes denormals, so a fallen run's state cannot slow them down."""
    obs = observer
    k = cfg.record_every
    if (carry is not None or start is not None or horizon is not None) and (obs is None or record is not None):
        raise ValueError("simulate: carry, start and horizon continue an observed run without recording")
    if batch_last and record is not None:
        raise ValueError("simulate: batch_last runs do not record")
    lay = (_batch_last_layout if batch_last else _batch_first_layout)(cfg, params, state, obs, carry, start)
    advance, update, to_obs, freeze, keep = lay.advance, lay.update, lay.to_obs, lay.freeze, lay.keep
    state, carry0 = lay.state, lay.carry0
    i0 = None if start is None else jnp.asarray(start, jnp.int32)

    def one(c, j):
        s, acc = c
        i = j if i0 is None else i0 + j
        s_new, out = advance(s)
        if obs is not None:
            acc_new = update(acc, params, to_obs(out), i)
            stop = obs.stop(acc_new) if obs.stop is not None and hold else None
            if horizon is not None:  # past its last step a run is left as it is
                live = i < horizon
                acc_new = jax.tree_util.tree_map(lambda a, b: keep(live, a, b), acc_new, acc)
                if hold:
                    stop = ~live if stop is None else stop | ~live
            acc = acc_new
            if stop is not None:
                # staged: computed once, not again in the select of every state leaf (paired with its negation:
                # a stage of one leaf would not be kept apart, ``algebra.stage``)
                stop = stage((stop, ~stop))[0] if batch_last else stop
                s_new = jax.tree_util.tree_map(lambda a, b: freeze(stop, a, b), s, s_new)
        return (s_new, acc), (record(s, out) if record is not None else None)

    if k == 1:
        (s, acc), rec = jax.lax.scan(one, (state, carry0), jnp.arange(cfg.n_steps))
    else:
        def window(carry, j):
            run = lambda c: jax.lax.scan(one, c, j * k + jnp.arange(k))  # noqa: E731
            carry, rec = run(carry)
            return carry, jax.tree_util.tree_map(lambda x: x[0], rec)

        (s, acc), rec = jax.lax.scan(window, (state, carry0), jnp.arange(cfg.n_steps // k))
    return (_first(s) if batch_last else s), acc, rec


def _record_out(state, out):
    return out


@functools.partial(jax.jit, static_argnums=0)
def _rollout_jit(cfg: Config, params: Params, state: State):
    s, _, outs = simulate(cfg, params, state, record=_record_out)
    return s, outs


def rollout(cfg: Config, params: Params, state: State):
    """Simulate ``cfg.n_steps`` steps from ``state``, in the dtype of ``state.q``.

    Returns (final State, StepOut with a leading axis of n_steps // record_every samples, the first of each
    recording window). Jitted with ``cfg`` static: a new Config recompiles, new Params/State values do not."""
    dtype = jnp.asarray(state.q).dtype
    return _rollout_jit(cfg, canonical(params, dtype), canonical(state, dtype))


rollout._cache_size = _rollout_jit._cache_size
