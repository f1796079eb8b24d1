"""The simulation step and the rollout.

One pure step reads top to bottom like the physics:
contact forces from the ground model (the measured foot wrenches, the ZMP) -> ZMP compensator -> controller
torques -> external push -> forward dynamics -> integrator.
``rollout`` is a ``lax.scan`` of that step with decimated recording; a sweep is ``vmap`` of ``rollout``.

Static versus traced: ``Config`` is a frozen, hashable dataclass passed as a static argument (changing it
recompiles). ``Params`` and ``State`` are pytrees whose every leaf is an array (vmappable, differentiable).
"""
from __future__ import annotations

import dataclasses
import functools
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxbiped import compensator as comp_
from jaxbiped import contact, controller, dynamics, gait, integrator, soa
from jaxbiped import kinematics as kin_
from jaxbiped.model import Ground, Robot, _f, _pytree_dataclass, default_ground, default_robot
from jaxbiped.soa import stage


@dataclasses.dataclass(frozen=True)
class Config:
    """Static configuration (hashable; a new value recompiles).

    dt: time step [s]; n_steps: steps per rollout; record_every: record one sample every this many steps;
    n_contacts: contact points per sole (heel to toe); controller: "walk" (the paper's impedance controller
    following the GCIPM walk) or "pd" (joint PD servo about q_ref, for standing and benchmarks).
    """

    dt: float = 1e-3
    n_steps: int = 1000
    record_every: int = 10
    n_contacts: int = 4
    controller: str = "walk"

    def __post_init__(self):
        if self.controller not in ("walk", "pd"):
            raise ValueError(f"controller must be 'walk' or 'pd', got {self.controller!r}")
        if self.n_steps % self.record_every:
            raise ValueError(f"n_steps={self.n_steps} must be a multiple of record_every={self.record_every}")


@_pytree_dataclass
class Push:
    """External push on a point of the base link.

    force: () magnitude [N]; angle: () direction in the x-z plane [rad], 0 = along +x (a push from behind),
    pi/2 = upward; start: () [s]; duration: () [s]; ramp: () rise/fall time of the C1 edges [s] (small: a
    near-rectangular pulse whose timing stays differentiable); point: (2,) application point in the base frame [m].
    """

    force: jax.Array
    angle: jax.Array
    start: jax.Array
    duration: jax.Array
    ramp: jax.Array
    point: jax.Array


def no_push() -> Push:
    return Push(_f(0.0), _f(0.0), _f(1.8), _f(0.2), _f(0.005), _f([0.0, 0.0]))


@_pytree_dataclass
class PDGains:
    """Joint PD servo on the 6 leg joints: tau = kp (q_ref - q) + kd (0 - qd), kd integrated implicitly.

    kp: (6,) [N m/rad]; kd: (6,) [N m s/rad]; q_ref: (6,) [rad]."""

    kp: jax.Array
    kd: jax.Array
    q_ref: jax.Array


@_pytree_dataclass
class Params:
    """Everything traced: robot, ground, push, gait, controller gains, ZMP compensator.

    walk_steps: () number of walking steps (integer-valued float, traced: a sweep may vary it)."""

    robot: Robot
    ground: Ground
    push: Push
    pd: PDGains
    gait: gait.GaitParams
    imp: controller.Impedance
    walk_steps: jax.Array
    comp: comp_.Compensator


def default_params() -> Params:
    from jaxbiped.model import standing_pose

    robot = default_robot()
    q0 = standing_pose(robot)
    return Params(robot, default_ground(), no_push(), PDGains(_f([300.0] * 6), _f([5.0] * 6), q0[3:]),
                  gait.default_gait(), controller.default_impedance(), _f(10.0),
                  comp_.default_compensator("none"))


def walk_initial_pose(params: Params):
    """q (9,) standing at the start of the walk: feet at x = -S (left) and 0 (right), base at rest at the gait's
    initial x (over the rear foot), at the gait's base height, upright."""
    from jaxbiped.model import standing_pose

    gp = params.gait
    x0 = gait.initial_base_x(gp)
    return standing_pose(params.robot, gp.Hz, x=x0, dx_feet=(-gp.S - x0, -x0))


@_pytree_dataclass
class State:
    """Simulation state.

    t: () time [s]; q: (9,) generalized coordinates, layout in ``jaxbiped.model``; qd: (9,);
    anchor: (2, n_contacts, 2) tangential-spring anchors of the sole points in W [m];
    support: () constrained leg of the walking controller (0.0 left, 1.0 right);
    h_filt: (2, 3) low-pass filtered foot wrenches the controller reads (its force sensors) [N, N, N m];
    comp: the ZMP compensator's state (base-height offset and its return path).
    """

    t: jax.Array
    q: jax.Array
    qd: jax.Array
    anchor: jax.Array
    support: jax.Array
    h_filt: jax.Array
    comp: comp_.CompState


def initial_state(cfg: Config, params: Params, q0, qd0=None) -> State:
    """State at t = 0 with the anchors at the sole points (no initial tangential spring force), in the dtype of
    the parameters (so a float32 run stays float32 when x64 is enabled)."""
    q0 = jnp.asarray(q0, dtype=jnp.result_type(params.robot.m_base))
    qd0 = jnp.zeros_like(q0) if qd0 is None else jnp.asarray(qd0, q0.dtype)
    pts = contact.sole_points(params.robot, q0, qd0, None, cfg.n_contacts)
    p_ref = kin_.feet(params.robot, q0, qd0).x[:, :2]
    wrench = contact.foot_wrench(pts, contact.forces(params.ground, pts, pts.p).f, p_ref)
    return State(jnp.zeros((), q0.dtype), q0, qd0, pts.p, jnp.zeros((), q0.dtype), wrench,
                 comp_.initial_comp_state(q0.dtype))


def push_profile(push: Push, t):
    """Time profile in [0, 1] of the push: C1 ramps of length ``ramp`` centred on start and start + duration."""
    up, _ = contact._smoothstep((t - push.start) / push.ramp + 0.5)
    down, _ = contact._smoothstep((t - push.start - push.duration) / push.ramp + 0.5)
    return up - down


def push_generalized_force_s(robot: Robot, push: Push, q, t, cs_pitch=None):
    """Generalized force of the push, J_point^T F, as 9 scalars (the joint entries are the structural 0.0),
    and the force (2 scalars) in W [N]. cs_pitch: (cos, sin) of the base pitch q[2] if already computed."""
    mag = push.force * push_profile(push, t)
    F = [mag * jnp.cos(push.angle), mag * jnp.sin(push.angle)]
    c, s = (jnp.cos(q[2]), jnp.sin(q[2])) if cs_pitch is None else cs_pitch
    rx, rz = soa.rot(c, s, push.point[0], push.point[1])  # the push point relative to the base origin
    tau_pitch = F[0] * rz - F[1] * rx  # F . perp(r)
    return [F[0], F[1], tau_pitch] + [0.0] * 6, F


def push_generalized_force(robot: Robot, push: Push, q, t):
    """(9,) generalized force of the push, J_point^T F, and the force (2,) in W [N]."""
    Q, F = push_generalized_force_s(robot, push, q, t)
    return soa.stack(Q, q[0]), jnp.stack(F)


class StepOut(NamedTuple):
    """What one step reports (recorded every ``record_every`` steps).

    t: (); q, qd: (9,); tau: (6,) [N m]; wrench: (2, 3) per-foot (F_x, F_z, M_y) about the foot reference
    point; zmp: () ZMP x of both feet [m]; zmp_feet: (2,); fz: (2,) vertical force per foot [N];
    f_push: (2,) [N]; sole_x: (2,) x of each sole's centre [m]; sole_angle: (2,) each sole's angle to the
    horizontal, toe up positive [rad]; cmd: the walking controller's reference and command.
    """

    t: jax.Array
    q: jax.Array
    qd: jax.Array
    tau: jax.Array
    wrench: jax.Array
    zmp: jax.Array
    zmp_feet: jax.Array
    fz: jax.Array
    f_push: jax.Array
    sole_x: jax.Array
    sole_angle: jax.Array
    cmd: WalkCommand


def pd_controller(params: Params, state: State):
    """Joint PD servo. Returns (tau (6,), implicit damping (6,))."""
    pd = params.pd
    tau = pd.kp * (pd.q_ref - state.q[3:])
    return tau, pd.kd


def scheduled_support(gp: gait.GaitParams, t, n_steps, p_ref=None):
    """Constrained leg by the gait's schedule (1.0 right, 0.0 left): the rear (left) foot before walking, the
    support foot of step k (right for even k) while walking; in the stop transition the last step's support
    (rear) foot until the reference ZMP ``p_ref`` passes the midpoint of the last two footprints, then the
    front foot (without ``p_ref``: the front foot from the end of the walk).

    Why the stop switches at the midpoint: the last step's double support keeps the load on its support (rear)
    foot (the GCIPM's DS ZMP sits there; see ``walk_controller``), and the stop quintic moves the reference ZMP
    from the rear to the front foot (0.28 -> 0.40 m in the first ~70 ms for 4 steps). The lever share moves the
    load with it, and at the midpoint both feet carry half, so the switch hands over a loaded, flat foot and the
    new unconstrained (rear) foot keeps pressing with the same force (the lever share is continuous across the
    switch: the shares of the two feet add up to the weight). For n_steps = 0 the walk ends at step 0's start,
    where the start transition has already put the reference ZMP on the front foot: the front foot at once."""
    t0 = gp.t_hold + gp.t_start
    n = jnp.asarray(n_steps, dtype=t.dtype)
    k = jnp.clip(jnp.floor((t - t0) / gp.T), -1.0, n)
    if p_ref is not None:
        stop_rear = (t >= t0 + n * gp.T) & (n > 0.5) & (p_ref < (n - 0.5) * gp.S)
        k = jnp.where(stop_rear, n - 1.0, k)
    return jnp.where(jnp.mod(k, 2.0) < 0.5, 1.0, 0.0).astype(t.dtype)


class WalkCommand(NamedTuple):
    """Reference and command of the walking controller at one step (for recording)."""

    base_ref: jax.Array  # (3,) x, z, pitch reference of the base (z includes the compensator's offset)
    a0: jax.Array  # (3,) commanded base acceleration
    support: jax.Array  # () constrained leg
    comp_u: jax.Array  # () compensator's base-height offset [m]
    comp_udd: jax.Array  # () compensator's desired extra base vertical acceleration [m/s^2]
    comp_mode: jax.Array  # () 0 idle, 1 acting, 2 returning
    d: jax.Array  # () ZMP of the support foot minus its sole centre [m] (what the compensator reads)
    ss: jax.Array  # () 1.0 in single support after the load transfer (where the compensator may act), else 0


def walk_controller(params: Params, state: State, feet, wrench, cs: comp_.CompState, d, ss, ref=None, blk=None):
    """The paper's impedance controller following the GCIPM walk, its base height offset by the compensator.

    The stop transition (after the last step) moves the load from the rear to the front foot like the start
    transition moves it forward: the last step's double support presses like a transition (w_t, the load stays
    on the support foot where the GCIPM's DS ZMP is), the lever share of the stop moves the load to the front
    foot, ``scheduled_support`` switches the support to the front foot at the midpoint, and the rear foot then
    presses with its lever share alone, down to 0 when standing over the front foot.
    Before (the cause of the stop's divergence): the last DS ramped 0.9 of the weight onto the front foot as for
    a next step and the support switched to it at the end of the walk, where the stop's lever share (reference
    ZMP still on the rear foot) made the new unconstrained rear foot press with the whole weight (137 N, against
    0.1 of it at the end of the ramp): the constrained front foot was unloaded (F_z = 0 within 20 ms), its
    support constraint of Eq. (7) no longer held, and the robot fell (4 steps: falling by t = 5.6 s).

    feet: ``kinematics.feet_s`` (or ``feet``) at the state; blk: ``dynamics.blocks_s`` (or ``blocks``) or None;
    wrench: (2, 3) the (filtered) measured foot wrenches; cs: the compensator's state for this step; d: ()
    the measured ZMP deviation and ss: () bool, the single-support gate (recorded only). Returns (tau (6,), support, WalkCommand)."""
    gp = params.gait
    robot = params.robot
    ref = gait.walk_reference(gp, state.t, params.walk_steps) if ref is None else ref
    p_ref = ref.base_x - ref.base_xdd * gp.Hz / gp.g  # point-mass ZMP of the base reference
    # Support switching at the schedule, confirmed by contact: the new support foot must carry f_confirm.
    sched = scheduled_support(gp, state.t, params.walk_steps, p_ref)
    fz_new = jnp.where(sched > 0.5, wrench[1, 1], wrench[0, 1])
    support = jnp.where(fz_new > params.imp.f_confirm, sched, state.support)
    zero = jnp.zeros_like(ref.base_x)
    base_ref = (jnp.stack([ref.base_x, ref.base_z + cs.u, ref.base_pitch]),
                jnp.stack([ref.base_xd, ref.base_zd + cs.ud, ref.base_pitchd]),
                jnp.stack([ref.base_xdd, ref.base_zdd + cs.udd, ref.base_pitchdd]))
    foot = lambda f, a, b: jnp.stack([getattr(f, a), getattr(f, b), zero])
    foot_ref = tuple(jnp.stack([foot(ref.left, a, b), foot(ref.right, a, b)])
                     for a, b in (("x", "z"), ("xd", "zd"), ("xdd", "zdd")))
    right = support > 0.5
    x_c = jnp.where(right, feet.x[1][0], feet.x[0][0])
    x_u = jnp.where(right, feet.x[0][0], feet.x[1][0])
    u_ds = (ref.phase.tau - gp.Ts) / jnp.maximum(gp.T - gp.Ts, 1e-6)
    in_ds = ref.phase.walking & (ref.phase.support == 0)
    # The last step's double support leads into the stop, not into another step: its landing foot presses
    # like in the transitions (max(w_t, lever share), = w_t there since the GCIPM's DS ZMP sits on the support
    # foot) instead of taking f_transfer of the weight by the end of DS. Pressing the rear foot with w_t in
    # the stop after the walking ramp was tried and fails too: the ramp rolls the rear (support) foot onto its
    # heel (0.2-0.3 rad toe up by the end of DS), and pressed again in the stop it slams flat (~300 N), which
    # unloads the front foot.
    last_ds = in_ds & (ref.phase.step_index >= params.walk_steps - 1.0)
    # In the stop, once the front foot is constrained, the rear foot presses with its lever share alone (no w_t
    # floor): the stop quintic's reference ZMP overshoots to ~3 cm behind the front toe (x - xdd/omega^2, the
    # base decelerating), and w_t = 30 N on the rear foot would put the front foot's ZMP ~2 cm beyond its toe
    # (measured: it tipped 0.17 rad). Standing at rest over the front foot the share is 0: the rear foot rests
    # on the ground, unloaded.
    stopping = state.t >= gp.t_hold + gp.t_start + params.walk_steps * gp.T
    stop_front = stopping & (support == scheduled_support(gp, state.t, params.walk_steps))
    w_press = controller.pressing_force(params.imp, robot.total_mass * robot.gravity, ref.phase.walking & ~last_ds,
                                        ref.phase.support == 0, u_ds, x_c, x_u, p_ref, ref.phase.tau,
                                        w_min=jnp.where(stop_front, 0.0, params.imp.w_t))
    tau, a0 = controller.impedance_control(robot, params.imp, state.q, state.qd, support, wrench, base_ref,
                                           foot_ref, w_press, force_press=in_ds.astype(w_press.dtype), blk=blk,
                                           feet=feet)
    return tau, support, WalkCommand(base_ref[0], a0, support, cs.u, cs.udd, cs.mode, d, ss.astype(a0.dtype))


def step(cfg: Config, params: Params, state: State):
    """One time step. Returns (new state, StepOut).

    A jitted function of the fields of ``cfg`` it depends on (dt, n_contacts, controller): JAX traces the
    step's Python once per such key and dtype and reuses the traced program in every rollout, sweep, tuning
    window and warm-start prefix (inlined into each by XLA), which saves seconds of tracing per program."""
    return _step_jit((cfg.dt, cfg.n_contacts, cfg.controller), params, state)


@functools.partial(jax.jit, static_argnums=0)
def _step_jit(key, params: Params, state: State):
    dt, n_contacts, controller = key
    return _step(Config(dt=dt, n_steps=1, record_every=1, n_contacts=n_contacts, controller=controller), params,
                 state)


def _step(cfg: Config, params: Params, state: State):
    robot = params.robot
    q, qd = state.q, state.qd
    # The hot path works on nested lists of scalars, staged where many consumers share them (jaxbiped.soa);
    # arrays are formed only for the state and the step's outputs.
    with jax.named_scope("kinematics"):
        legs = stage(kin_.leg_scalars(robot, q, qd))  # sines, cosines, joint positions: computed once
        blk = stage(dynamics.blocks_s(robot, q, qd, legs))  # M and b: for the controller and the dynamics
        feet_l = stage(kin_.feet_s(robot, q, qd, legs))
    with jax.named_scope("contact"):
        # 1. ground contact (the controller reads the measured foot wrenches)
        # the sole points from the feet's frames: per-point Jacobians are never formed (contact.sole_frame_s)
        pts, R = stage(contact.sole_frame_s(robot, q, legs, feet_l, cfg.n_contacts))
        cf = stage(contact.forces_s(params.ground, pts, state.anchor))
        W = stage(contact.foot_wrench_offsets_s(R, cf.f))  # [leg] (F_x, F_z, M_y) about the reference points
        Q_c = contact.wrench_generalized_forces_s(feet_l.J, W)  # [leg][6]
        wrench = soa.stack(W, q[0])  # (2, 3)
        x_zmp, x_feet, fz_tot, fz = contact.zmp(pts, cf.f)
    with jax.named_scope("compensator"):
        # 2. ZMP compensator: the support foot's own ZMP relative to its sole centre (the paper measures the
        # reaction force and moment at the support foot); it offsets the base-height reference below.
        support = state.support
        right = support > 0.5
        n_c = cfg.n_contacts
        sole_x = jnp.stack([sum(pts.p[leg][i][0] for i in range(n_c)) / n_c for leg in range(2)])  # (2,) sole
        # centres (the points are evenly spaced)
        x_c = jnp.where(right, sole_x[1], sole_x[0])
        fz_c = jnp.where(right, fz[1], fz[0])
        d = jnp.where(right, x_feet[1], x_feet[0]) - x_c
        valid = fz_c > params.comp.f_min
        d = jnp.where(valid, d, 0.0)
        x0 = q[0] + soa.rot(*legs[0]["cs"][0], robot.c_base[0], robot.c_base[1])[0]  # base CoM x
        # evaluated once per step, and staged: its ~250 selects fed ~9 kernels that each recomputed it
        ref = stage(gait.walk_reference(params.gait, state.t, params.walk_steps))
        phase = ref.phase
        ss = (phase.support > 0) & (phase.tau >= params.comp.t_enable)  # single support, load transferred
        cs = stage(comp_.comp_update(params.comp, state.comp, state.t, cfg.dt, d, valid, x_c, x0, fz_tot, x_zmp * fz_tot,
                               robot.m_base, enable=ss))
    with jax.named_scope("controller"):
        # 3. controller
        alpha = cfg.dt / (params.imp.tau_filter + cfg.dt)
        h_filt = state.h_filt + alpha * (wrench - state.h_filt)
        if cfg.controller == "pd":
            tau, kd = pd_controller(params, state)
            z = jnp.zeros_like(q[0])  # (shapes built from q's entries: also right for a batch-last step)
            cmd = WalkCommand(soa.stack([0.0] * 3, z), soa.stack([0.0] * 3, z), support, z, z, z, d, ss.astype(q.dtype))
        else:
            tau, support, cmd = walk_controller(params, state, feet_l, h_filt, cs, d, ss, ref, blk)
            kd = [0.0] * 6
        tau = jnp.clip(tau, -robot.torque_limit, robot.torque_limit)
    with jax.named_scope("push"):
        # 4. push
        Q_push, f_push = push_generalized_force_s(robot, params.push, q, state.t, legs[0]["cs"][0])
        f_push = jnp.stack(f_push)
    with jax.named_scope("dynamics"):
        # 5. dynamics and integration
        Q = [Q_push[i] + Q_c[0][i] + Q_c[1][i] for i in range(3)]
        Q += [Q_push[3 + 3 * leg + i] + Q_c[leg][3 + i] + tau[3 * leg + i] for leg in range(2) for i in range(3)]
        damping = soa.stack([0.0] * 3 + [robot.joint_damping[i] + kd[i] for i in range(6)], q[0])
        Q = jnp.stack(Q)
        Kc = stage(contact.damping_matrix_feet_s(feet_l.J, R, cf.C))
        q_new, qd_new, _ = integrator.semi_implicit_euler(robot, q, qd, Q, damping, cfg.dt, contact_damping=Kc,
                                                          blk=blk)
    heel, toe = [pts.p[leg][0] for leg in range(2)], [pts.p[leg][-1] for leg in range(2)]
    sole_angle = jnp.stack([jnp.arctan2(toe[leg][1] - heel[leg][1], toe[leg][0] - heel[leg][0]) for leg in range(2)])
    out = StepOut(state.t, q, qd, tau, wrench, x_zmp, x_feet, fz, f_push, sole_x, sole_angle, cmd)
    return State(state.t + cfg.dt, q_new, qd_new, soa.stack(cf.anchor, q[0]), support, h_filt, cs), out


def _rollout(cfg: Config, params: Params, state: State):
    def inner(s, _):
        return step(cfg, params, s)

    def outer(s, _):
        s, outs = jax.lax.scan(inner, s, None, length=cfg.record_every)
        return s, jax.tree_util.tree_map(lambda x: x[0], outs)

    return jax.lax.scan(outer, state, None, length=cfg.n_steps // cfg.record_every)


# XLA compile options of every jitted simulation program (per compilation, never the global XLA_FLAGS).
# The CPU backend's MLIR fusion emitters (XLA's default) compile the step ~30 % slower than the classic
# emitters and, for the sweep program (parameters as runtime data), run it no faster: measured on the default
# map (2 cores, float32) compile 8.0 -> 5.7 s, warm-start prefix 5.1 -> 3.4 s, simulation 5.8 -> 5.6 s; the
# benchmark's table has both settings. All accuracy tests pass either way; outcomes at the fall boundary can
# differ at round-off level as between chunk sizes (see the README). The option is a CPU code-generation
# choice, ignored by other backends. Set JAXBIPED_XLA_DEFAULTS=1 to compile with XLA's defaults instead.
XLA_OPTIONS = {"xla_cpu_use_fusion_emitters": False}


def compiler_options():
    """The XLA options the package compiles with (``XLA_OPTIONS``; {} if JAXBIPED_XLA_DEFAULTS is set)."""
    return {} if os.environ.get("JAXBIPED_XLA_DEFAULTS") else dict(XLA_OPTIONS)


def jit(fun, **kwargs):
    """``jax.jit`` with the package's compiler options (see ``XLA_OPTIONS``), for top-level programs only
    (JAX refuses compiler options on a jit nested in another)."""
    return jax.jit(fun, compiler_options=compiler_options() or None, **kwargs)


_rollout_jit = jax.jit(_rollout, static_argnums=0)  # also called inside users' jit/vmap: no options


def canonical(tree, dtype):
    """Cast every leaf to ``dtype`` and drop weak types, so that a leaf replaced by a Python float (weakly
    typed) or by a float64 array does not trigger a new compilation or mixed-precision arithmetic."""
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype=dtype), tree)


def rollout(cfg: Config, params: Params, state: State):
    """Simulate ``cfg.n_steps`` steps from ``state``, in the dtype of ``state.q``.

    Returns (final State, StepOut with a leading axis of n_steps // record_every samples, the first of each
    recording window). Jitted with ``cfg`` static: a new Config recompiles, new Params/State values do not."""
    dtype = jnp.asarray(state.q).dtype
    return _rollout_jit(cfg, canonical(params, dtype), canonical(state, dtype))


rollout._cache_size = _rollout_jit._cache_size
