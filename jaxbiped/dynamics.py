"""Floating-base multibody dynamics of the planar biped.

Equation of motion, with the generalized force Q collecting joint torques and external forces::

    M(q) qdd + b(q, qd) = S^T tau + sum_k J_k(q)^T f_k

Formulation (chosen by measurement, see the README's performance section): per-body Jacobians in closed form,
M = sum_i m_i J_i^T J_i + I_i w_i w_i^T and b = sum_i J_i^T m_i (Jdot_i qd + g e_z) (a planar body has no
gyroscopic term). The two legs couple only through the base, so M has the block structure::

        [ A    B_L  B_R ]      A = M_bb (3x3, base), B = base-leg coupling (3x3),
    M = [ B_L' C_L  0   ]      C = leg block (3x3)
        [ B_R' 0    C_R ]

and forward dynamics is a Schur complement on the base with three 3x3 Cholesky solves, unrolled into
elementwise arithmetic (vectorizes over a batch; no LAPACK call per environment).

In the paper's notation (Eqs. (1)-(3)), for the constrained leg c and the unconstrained leg u:
H = C, G = B' (leg rows, base columns), Q = B, R = A, n = leg part of b, g = base part of b, and with the foot
wrench h = (F_x, F_z, M_y) at the foot's reference point: D = -J_leg^T, P = -J_base^T of that point.
The base acceleration a_0 is qdd[:3]: the base coordinates are its own position and angle.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from jaxbiped import kinematics as kin_
from jaxbiped.model import LEG_SLICES, N_Q, Robot


class Blocks(NamedTuple):
    """Mass-matrix blocks and bias, see the module docstring.

    A: (3, 3) base block; B: (2, 3, 3) base-leg couplings (base rows, leg columns); C: (2, 3, 3) leg blocks;
    b_base: (3,); b_leg: (2, 3) [N, N, N m] (generalized forces).
    """

    A: jnp.ndarray
    B: jnp.ndarray
    C: jnp.ndarray
    b_base: jnp.ndarray
    b_leg: jnp.ndarray


def _seg_angular_jacobian(seg, dtype):
    """(6,) angular Jacobian of segment ``seg`` over [x, z, pitch, hip, knee, ankle]."""
    return jnp.array([0, 0, 1, 1, seg >= 1, seg >= 2], dtype=dtype)


def blocks(robot: Robot, q, qd, kin: kin_.LegKin | None = None) -> Blocks:
    """Mass-matrix blocks and bias forces at (q, qd), each (9,) [m, m, rad] / per second."""
    if kin is None:
        kin = kin_.legs(robot, q, qd)
    dt = q.dtype
    g_vec = jnp.stack([jnp.zeros_like(robot.gravity), robot.gravity])
    M6 = jnp.zeros((2, 6, 6), dt)
    b6 = jnp.zeros((2, 6), dt)
    for s in range(3):
        p = kin_.segment_points(kin, s, robot.c_seg[s][None])  # (2, 1, 2)
        J = kin_.segment_point_jacobian(kin, s, p)[:, 0]  # (2, 2, 6)
        a = kin_.segment_point_vp_accel(kin, s, p)[:, 0]  # (2, 2)
        w = _seg_angular_jacobian(s, dt)
        m, I = robot.m_seg[s], robot.I_seg[s]
        M6 = M6 + m * jnp.einsum("lki,lkj->lij", J, J) + I * (w[:, None] * w[None, :])[None]
        b6 = b6 + m * jnp.einsum("lki,lk->li", J, a + g_vec[None])
    # Base body: CoM at c_base rotated by pitch; its Jacobian over [x, z, pitch].
    pb = kin_.rot(q[2], robot.c_base)
    Jb = jnp.concatenate([jnp.eye(2, dtype=dt), kin_.perp(pb)[:, None]], axis=1)  # (2, 3)
    ab = -(qd[2] ** 2) * pb
    wb = jnp.array([0.0, 0.0, 1.0], dt)
    A = robot.m_base * Jb.T @ Jb + robot.I_base * jnp.outer(wb, wb) + M6[0, :3, :3] + M6[1, :3, :3]
    b_base = robot.m_base * Jb.T @ (ab + g_vec) + b6[0, :3] + b6[1, :3]
    return Blocks(A, M6[:, :3, 3:], M6[:, 3:, 3:], b_base, b6[:, 3:])


def assemble(blk: Blocks):
    """Full M (9, 9) and b (9,) from the blocks."""
    M = jnp.zeros((N_Q, N_Q), blk.A.dtype).at[:3, :3].set(blk.A)
    b = jnp.zeros(N_Q, blk.A.dtype).at[:3].set(blk.b_base)
    for leg, sl in enumerate(LEG_SLICES):
        M = M.at[:3, sl].set(blk.B[leg]).at[sl, :3].set(blk.B[leg].T).at[sl, sl].set(blk.C[leg])
        b = b.at[sl].set(blk.b_leg[leg])
    return M, b


def mass_matrix(robot: Robot, q):
    """M(q), (9, 9) [kg, kg m, kg m^2]."""
    return assemble(blocks(robot, q, jnp.zeros_like(q)))[0]


def bias_forces(robot: Robot, q, qd):
    """b(q, qd) (9,): Coriolis, centrifugal and gravity, with M qdd + b = S^T tau + J^T f."""
    return assemble(blocks(robot, q, qd))[1]


# ---------------------------------------------------------------- 3x3 SPD solves, unrolled elementwise
def chol3(A):
    """Lower Cholesky factor of SPD (..., 3, 3), as a tuple of its 6 entries (l00, l10, l11, l20, l21, l22)."""
    l00 = jnp.sqrt(A[..., 0, 0])
    l10 = A[..., 1, 0] / l00
    l20 = A[..., 2, 0] / l00
    l11 = jnp.sqrt(A[..., 1, 1] - l10 * l10)
    l21 = (A[..., 2, 1] - l20 * l10) / l11
    l22 = jnp.sqrt(A[..., 2, 2] - l20 * l20 - l21 * l21)
    return l00, l10, l11, l20, l21, l22


def chol3_solve(L, y):
    """Solve (L L^T) x = y for y (..., 3) or (..., 3, k) (the 3 is axis -1 for vectors, -2 for matrices)."""
    l00, l10, l11, l20, l21, l22 = L
    vec = y.ndim == l00.ndim + 1
    if not vec:  # broadcast the factor over the right-hand sides' columns
        l00, l10, l11, l20, l21, l22 = (v[..., None] for v in L)
    y0, y1, y2 = (y[..., i] if vec else y[..., i, :] for i in range(3))
    z0 = y0 / l00
    z1 = (y1 - l10 * z0) / l11
    z2 = (y2 - l20 * z0 - l21 * z1) / l22
    x2 = z2 / l22
    x1 = (z1 - l21 * x2) / l11
    x0 = (z0 - l10 * x1 - l20 * x2) / l00
    return jnp.stack([x0, x1, x2], axis=-1 if vec else -2)


def solve_blocks(blk: Blocks, rhs, damping=None, leg_matrix=None):
    """Solve (M + diag(damping) + K) qdd = rhs with M given as blocks. rhs (9,), damping (9,) or None;
    leg_matrix: (2, 6, 6) or None, a symmetric PSD matrix per leg over [x, z, pitch, leg joints] (e.g. the
    implicit contact damping), which has M's block structure: it couples each leg only with the base.

    Schur complement on the base: S = A - sum_l B_l C_l^-1 B_l^T (3x3, SPD).
    """
    C = blk.C
    A = blk.A
    B = blk.B
    if damping is not None:
        A = A + jnp.diag(damping[:3])
        C = C + jnp.stack([jnp.diag(damping[s]) for s in LEG_SLICES])
    if leg_matrix is not None:
        A = A + leg_matrix[0, :3, :3] + leg_matrix[1, :3, :3]
        B = B + leg_matrix[:, :3, 3:]
        C = C + leg_matrix[:, 3:, 3:]
    blk = blk._replace(B=B)
    r_leg = jnp.stack([rhs[s] for s in LEG_SLICES])  # (2, 3)
    Lc = chol3(C)
    Bt = jnp.swapaxes(blk.B, -1, -2)  # (2, 3 leg, 3 base)
    CiBt = chol3_solve(Lc, Bt)  # (2, 3, 3)
    Cir = chol3_solve(Lc, r_leg)  # (2, 3)
    S = A - jnp.einsum("lij,ljk->ik", blk.B, CiBt)
    rb = rhs[:3] - jnp.einsum("lij,lj->i", blk.B, Cir)
    a_base = chol3_solve(chol3(S), rb)
    a_leg = Cir - jnp.einsum("lij,j->li", CiBt, a_base)
    return jnp.concatenate([a_base, a_leg[0], a_leg[1]])


def forward_dynamics(robot: Robot, q, qd, Q, damping=None, kin=None, leg_matrix=None):
    """qdd (9,) from the generalized force Q (9,) (S^T tau + J^T f), with optional extra diagonal
    ``damping`` (9,) and per-leg ``leg_matrix`` (2, 6, 6) on the left (used for implicit damping: pass
    dt * d and subtract d * qd from Q)."""
    blk = blocks(robot, q, qd, kin)
    rhs = Q - jnp.concatenate([blk.b_base, blk.b_leg[0], blk.b_leg[1]])
    return solve_blocks(blk, rhs, damping, leg_matrix)


class Partition(NamedTuple):
    """The paper's Eqs. (1)-(3) for constrained leg c and unconstrained leg u (all 3x3 or 3):

    H_c qdd_c + G_c a0 + D_c h_c + n_c = tau_c                  (1)
    H_u qdd_u + G_u a0 + D_u h_u + n_u = tau_u                  (2)
    Q_c qdd_c + Q_u qdd_u + R a0 + P_c h_c + P_u h_u + g = 0    (3)  (with the P_u h_u term, notes 6.4)
    """

    H_c: jnp.ndarray
    G_c: jnp.ndarray
    D_c: jnp.ndarray
    n_c: jnp.ndarray
    H_u: jnp.ndarray
    G_u: jnp.ndarray
    D_u: jnp.ndarray
    n_u: jnp.ndarray
    Q_c: jnp.ndarray
    Q_u: jnp.ndarray
    R: jnp.ndarray
    P_c: jnp.ndarray
    P_u: jnp.ndarray
    g: jnp.ndarray


def partition(robot: Robot, q, qd, support, blk: Blocks | None = None, feet=None) -> Partition:
    """Eqs. (1)-(3) for ``support`` (traced int or float: 0 left constrained, 1 right constrained)."""
    if blk is None:
        blk = blocks(robot, q, qd)
    if feet is None:
        feet = kin_.feet(robot, q, qd)
    c = jnp.asarray(support) > 0.5  # right leg constrained

    def pick(x):  # x has a leading leg axis: returns (x_c, x_u)
        return jnp.where(c, x[1], x[0]), jnp.where(c, x[0], x[1])

    H_c, H_u = pick(blk.C)
    Q_c, Q_u = pick(blk.B)
    n_c, n_u = pick(blk.b_leg)
    D = -jnp.swapaxes(feet.J[:, :, 3:], -1, -2)  # (2, 3 joints, 3 wrench)
    P = -jnp.swapaxes(feet.J[:, :, :3], -1, -2)  # (2, 3 base, 3 wrench)
    D_c, D_u = pick(D)
    P_c, P_u = pick(P)
    return Partition(H_c, Q_c.T, D_c, n_c, H_u, Q_u.T, D_u, n_u, Q_c, Q_u, blk.A, P_c, P_u, blk.b_base)
