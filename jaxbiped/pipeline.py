"""The simulation step and the rollout.

One pure step reads top to bottom like the physics:
controller torques -> contact forces from the ground model -> external push -> forward dynamics -> integrator.
``rollout`` is a ``lax.scan`` of that step with decimated recording; a sweep is ``vmap`` of ``rollout``.

Static versus traced: ``Config`` is a frozen, hashable dataclass passed as a static argument (changing it
recompiles). ``Params`` and ``State`` are pytrees whose every leaf is an array (vmappable, differentiable).
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxbiped import contact, integrator
from jaxbiped import kinematics as kin_
from jaxbiped.model import Ground, Robot, _f, _pytree_dataclass, default_ground, default_robot


@dataclasses.dataclass(frozen=True)
class Config:
    """Static configuration (hashable; a new value recompiles).

    dt: time step [s]; n_steps: steps per rollout; record_every: record one sample every this many steps;
    n_contacts: contact points per sole (heel to toe); controller: "pd" (joint PD servo about q_ref).
    """

    dt: float = 1e-3
    n_steps: int = 1000
    record_every: int = 10
    n_contacts: int = 4
    controller: str = "pd"

    def __post_init__(self):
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
    """Everything traced: robot, ground, push, controller gains."""

    robot: Robot
    ground: Ground
    push: Push
    pd: PDGains


def default_params() -> Params:
    from jaxbiped.model import standing_pose

    robot = default_robot()
    q0 = standing_pose(robot)
    return Params(robot, default_ground(), no_push(), PDGains(_f([300.0] * 6), _f([5.0] * 6), q0[3:]))


@_pytree_dataclass
class State:
    """Simulation state.

    t: () time [s]; q: (9,) generalized coordinates, layout in ``jaxbiped.model``; qd: (9,);
    anchor: (2, n_contacts, 2) tangential-spring anchors of the sole points in W [m].
    """

    t: jax.Array
    q: jax.Array
    qd: jax.Array
    anchor: jax.Array


def initial_state(cfg: Config, params: Params, q0, qd0=None) -> State:
    """State at t = 0 with the anchors at the sole points (no initial tangential spring force)."""
    q0 = jnp.asarray(q0, dtype=jnp.result_type(float))
    qd0 = jnp.zeros_like(q0) if qd0 is None else jnp.asarray(qd0, q0.dtype)
    kin = kin_.legs(params.robot, q0, qd0)
    pts = contact.sole_points(params.robot, q0, qd0, kin, cfg.n_contacts)
    return State(jnp.zeros((), q0.dtype), q0, qd0, pts.p)


def push_profile(push: Push, t):
    """Time profile in [0, 1] of the push: C1 ramps of length ``ramp`` centred on start and start + duration."""
    up, _ = contact._smoothstep((t - push.start) / push.ramp + 0.5)
    down, _ = contact._smoothstep((t - push.start - push.duration) / push.ramp + 0.5)
    return up - down


def push_generalized_force(robot: Robot, push: Push, q, t):
    """(9,) generalized force of the push, J_point^T F, and the force (2,) in W [N]."""
    F = push.force * push_profile(push, t) * jnp.stack([jnp.cos(push.angle), jnp.sin(push.angle)])
    r = kin_.rot(q[2], push.point)
    tau_pitch = F @ kin_.perp(r)
    Q = jnp.zeros(9, q.dtype).at[0].set(F[0]).at[1].set(F[1]).at[2].set(tau_pitch)
    return Q, F


class StepOut(NamedTuple):
    """What one step reports (recorded every ``record_every`` steps).

    t: (); q, qd: (9,); tau: (6,) [N m]; wrench: (2, 3) per-foot (F_x, F_z, M_y) about the foot reference
    point; zmp: () ZMP x of both feet [m]; zmp_feet: (2,); fz: (2,) vertical force per foot [N];
    f_push: (2,) [N].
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


def pd_controller(params: Params, state: State):
    """Joint PD servo. Returns (tau (6,), implicit damping (6,))."""
    pd = params.pd
    tau = pd.kp * (pd.q_ref - state.q[3:])
    return tau, pd.kd


def step(cfg: Config, params: Params, state: State):
    """One time step. Returns (new state, StepOut)."""
    robot = params.robot
    q, qd = state.q, state.qd
    kin = kin_.legs(robot, q, qd)
    # 1. controller
    if cfg.controller == "pd":
        tau, kd = pd_controller(params, state)
    else:
        raise ValueError(f"unknown controller {cfg.controller!r}")
    tau = jnp.clip(tau, -robot.torque_limit, robot.torque_limit)
    # 2. ground contact
    pts = contact.sole_points(robot, q, qd, kin, cfg.n_contacts)
    cf = contact.forces(params.ground, pts, state.anchor)
    Q_c = contact.generalized_forces(pts, cf.f)  # (2, 6)
    # 3. push
    Q_push, f_push = push_generalized_force(robot, params.push, q, state.t)
    # 4. dynamics and integration
    Q = Q_push.at[:3].add(Q_c[0, :3] + Q_c[1, :3])
    Q = Q.at[3:6].add(Q_c[0, 3:] + tau[:3]).at[6:9].add(Q_c[1, 3:] + tau[3:])
    damping = jnp.concatenate([jnp.zeros(3, q.dtype), robot.joint_damping + kd])
    q_new, qd_new, _ = integrator.semi_implicit_euler(robot, q, qd, Q, damping, cfg.dt, kin=kin)
    # 5. outputs
    p_ref = q[None, :2] + kin_.segment_points(kin, 2, kin_.foot_ref_local(robot))[:, 0]
    wrench = contact.foot_wrench(pts, cf.f, p_ref)
    x_zmp, x_feet, _, fz = contact.zmp(pts, cf.f)
    out = StepOut(state.t, q, qd, tau, wrench, x_zmp, x_feet, fz, f_push)
    return State(state.t + cfg.dt, q_new, qd_new, cf.anchor), out


def _rollout(cfg: Config, params: Params, state: State):
    def inner(s, _):
        return step(cfg, params, s)

    def outer(s, _):
        s, outs = jax.lax.scan(inner, s, None, length=cfg.record_every)
        return s, jax.tree_util.tree_map(lambda x: x[0], outs)

    return jax.lax.scan(outer, state, None, length=cfg.n_steps // cfg.record_every)


_rollout_jit = jax.jit(_rollout, static_argnums=0)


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
