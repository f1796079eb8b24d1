"""Time integration: semi-implicit (symplectic) Euler with implicit joint damping.

    (M + dt D) qdd = Q - b - D qd          D = diag(damping) >= 0 (passive + servo derivative gains)
    qd' = qd + dt qdd,   q' = q + dt qd'

Damping is implicit because the foot's small inertia makes an explicit damping term unstable at dt = 1 ms for
gains of a few N m s/rad (perf-notes); MuJoCo's Euler integrator treats joint damping the same way.
Contact forces are explicit; the default ground is stable at dt = 1 ms (see ``jaxbiped.model.default_ground``).
"""
from __future__ import annotations

import jax.numpy as jnp

from jaxbiped import dynamics


def semi_implicit_euler(robot, q, qd, Q, damping, dt, kin=None):
    """One step. Q: (9,) generalized force without damping; damping: (9,) diagonal D [N m s/rad or N s/m].

    Returns (q', qd', qdd)."""
    qdd = dynamics.forward_dynamics(robot, q, qd, Q - damping * qd, dt * damping, kin=kin)
    qd_new = qd + dt * qdd
    return q + dt * qd_new, qd_new, qdd


def energy(robot, q, qd):
    """Kinetic and potential energy (T, V) [J] (V = 0 at z = 0)."""
    blk = dynamics.blocks(robot, q, jnp.zeros_like(qd))
    M, _ = dynamics.assemble(blk)
    from jaxbiped import kinematics

    T = 0.5 * qd @ M @ qd
    V = robot.total_mass * robot.gravity * kinematics.com(robot, q)[1]
    return T, V
