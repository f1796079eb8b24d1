"""Time integration: semi-implicit (symplectic) Euler with implicit joint and contact damping.

    (M + dt D + dt K_c) qdd = Q - b - D qd      D = diag(damping) >= 0 (passive + servo derivative gains)
    qd' = qd + dt qdd,   q' = q + dt qd'         K_c = sum_i J_i^T C_i J_i, the contact dampers (C_i = -df_i/dv_i)

Q contains the contact forces evaluated explicitly at (q, qd), dampers included; the dt K_c term on the left
is the linearized backward-Euler correction of their velocity dependence. Damping is implicit because the
foot's small inertia makes an explicit damper unstable at dt = 1 ms (docs/physics.md section 7): for the joints at a few
N m s/rad, for the ground at the damping that keeps the whole robot from bouncing on the stiff ground
(ζ ~ 0.5 needs ~3e3 N s/m under a 14 kg robot, while c dt < 2 m_foot allows only 800 N s/m explicitly).
MuJoCo's Euler integrator treats joint damping the same way. The contact springs stay explicit.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxbiped.physics import algebra as alg
from jaxbiped.physics import dynamics, kinematics


def semi_implicit_euler(robot, q, qd, Q, damping, dt, contact_damping=None, blk=None):
    """One step. Q: (9,) generalized force without the joint damping; damping: (9,) diagonal D [N m s/rad or
    N s/m]; contact_damping: (2, 6, 6) (or nested lists) or None, K_c per leg (``contact.damping_matrix_feet_s``) [N s/m]; blk: the mass-matrix blocks at (q, qd) if already computed.

    Returns (q', qd', qdd)."""
    # contact_damping may be nested lists of scalars (jaxbiped.physics.algebra): scale leaf by leaf
    Kc = None if contact_damping is None else jax.tree_util.tree_map(lambda x: dt * x, contact_damping)
    qdd = dynamics.forward_dynamics(robot, q, qd, Q - damping * qd, dt * damping, leg_matrix=Kc,
                                    blk=blk)
    qd_new = qd + dt * qdd
    return q + dt * qd_new, qd_new, qdd


def advance(robot, q, qd, Q_push, Q_contact, tau, kd, contact_damping, dt, blk=None):
    """One step of the equation of motion under all generalized forces: the push (9 entries, the joints'
    structural 0.0), the contact (per leg 6 local entries [x, z, pitch, hip, knee, ankle]) and the joint torques
    tau (6,) [N m]; the joints' passive damping plus the controller's kd (6 entries) and the contact dampers
    (``contact.damping``) integrated implicitly (``semi_implicit_euler``). Returns (q', qd')."""
    Q = [Q_push[i] + Q_contact[0][i] + Q_contact[1][i] for i in range(3)]
    Q += [Q_push[3 + 3 * leg + i] + Q_contact[leg][3 + i] + tau[3 * leg + i] for leg in range(2) for i in range(3)]
    damping = alg.stack([0.0] * 3 + [robot.joint_damping[i] + kd[i] for i in range(6)], q[0])
    q_new, qd_new, _ = semi_implicit_euler(robot, q, qd, jnp.stack(Q), damping, dt, contact_damping=contact_damping,
                                           blk=blk)
    return q_new, qd_new


def energy(robot, q, qd):
    """Kinetic and potential energy (T, V) [J] (V = 0 at z = 0)."""
    blk = dynamics.blocks(robot, q, jnp.zeros_like(qd))
    M, _ = dynamics.assemble(blk)
    T = 0.5 * qd @ M @ qd
    V = robot.total_mass * robot.gravity * kinematics.com(robot, q)[1]
    return T, V
