"""Floating-base multibody dynamics of the planar biped.

Equation of motion, with the generalized force Q collecting joint torques and external forces::

    M(q) qdd + b(q, qd) = S^T tau + sum_k J_k(q)^T f_k

Formulation (chosen by measurement, see docs/performance.md): per-body Jacobians in closed form,
M = sum_i m_i J_i^T J_i + I_i w_i w_i^T and b = sum_i J_i^T m_i (Jdot_i qd + g e_z) (a planar body has no
gyroscopic term). The two legs couple only through the base, so M has the block structure::

        [ A    B_L  B_R ]      A = M_bb (3x3, base), B = base-leg coupling (3x3),
    M = [ B_L' C_L  0   ]      C = leg block (3x3)
        [ B_R' 0    C_R ]

and forward dynamics is a Schur complement on the base with three 3x3 Cholesky solves. Everything is written
entry by entry on scalars (``jaxbiped.physics.algebra``): under ``vmap`` each operation is one (batch,) vector operation,
structural zeros cost nothing, and the levels of the solve are staged so that XLA computes each entry once
(measured, forward dynamics alone at batch 4096 float32: 11.5k -> 2.6k HLO flops per env and 1.0 -> 2.1 M
env-steps/s against the earlier (batch, 2, 3, 3)-array version). ``blocks``/``solve_blocks`` accept arrays or
the nested lists of ``blocks_s``; the mass matrix and bias are computed once per step and shared with the
controller.

In the paper's notation (Eqs. (1)-(3)), for the constrained leg c and the unconstrained leg u:
H = C, G = B' (leg rows, base columns), Q = B, R = A, n = leg part of b, g = base part of b, and with the foot
wrench h = (F_x, F_z, M_y) at the foot's reference point: D = -J_leg^T, P = -J_base^T of that point.
The base acceleration a_0 is qdd[:3]: the base coordinates are its own position and angle.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from jaxbiped.physics import kinematics as kin_
from jaxbiped.physics import algebra as alg
from jaxbiped.physics.algebra import dot as _dot, mul as _mul, stage
from jaxbiped.physics.elementary import inv_sqrt
from jaxbiped.params import LEG_SLICES, N_Q, Robot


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


def blocks_s(robot: Robot, q, qd, legs=None) -> Blocks:
    """Mass-matrix blocks and bias forces at (q, qd), each (9,) [m, m, rad] / per second.

    M = sum_i m_i J_i^T J_i + I_i w_i w_i^T, b = sum_i J_i^T m_i (Jdot_i qd + g e_z) over the base and the
    6 segments (a planar body has no gyroscopic term), entry by entry (``jaxbiped.physics.algebra``). ``legs``: the
    output of ``kinematics.leg_scalars`` at (q, qd) if already computed."""
    g = robot.gravity
    legs = kin_.leg_scalars(robot, q, qd) if legs is None else legs
    A = [[0.0] * 3 for _ in range(3)]
    bb = [0.0] * 3
    Bs, Cs, bls = [], [], []
    pts = []
    for leg in legs:
        for s in range(3):
            off = alg.rot(*leg["cs"][s + 1], robot.c_seg[s, 0], robot.c_seg[s, 1])
            js = leg["joints"][s + 1]
            J = kin_.point_jacobian_scalars(leg, s, (js[0] + off[0], js[1] + off[1]))  # rows (Jx, Jz) of 6
            pts.append((J, kin_.point_vp_accel_scalars(leg, s, off)))
    pts = stage(pts)  # each segment's Jacobian and acceleration entries feed many of the sums' entries
    for li, leg in enumerate(legs):
        M6 = [[0.0] * 6 for _ in range(6)]
        b6 = [0.0] * 6
        for s in range(3):
            J, (ax, az) = pts[3 * li + s]
            m, inertia = robot.m_seg[s], robot.I_seg[s]
            w = [0, 0, 1, 1, int(s >= 1), int(s >= 2)]  # angular Jacobian of the segment
            mJ = alg.scaled(m, J)
            M6 = alg.sym_add(M6, alg.gram(mJ, J, alg.outer(w, w, inertia)))  # m J^T J + I w w^T
            b6 = alg.vadd(b6, alg.matvec_t(mJ, [ax, az + g]))  # J^T m (Jdot qd + g e_z)
        A = alg.sym_add(A, [row[:3] for row in M6[:3]])
        bb = alg.vadd(bb, b6[:3])
        Bs.append([[M6[i][3 + j] for j in range(3)] for i in range(3)])
        Cs.append([[M6[3 + i][3 + j] for j in range(3)] for i in range(3)])
        bls.append(b6[3:])
    # base body: CoM at c_base rotated by pitch; its Jacobian over [x, z, pitch]
    cb, sb = legs[0]["cs"][0]
    pb = alg.rot(cb, sb, robot.c_base[0], robot.c_base[1])
    Jb = [[1.0, 0.0, pb[1]], [0.0, 1.0, -pb[0]]]
    w2 = qd[2] * qd[2]
    mb = robot.m_base
    A = alg.sym_add(A, alg.scaled(mb, alg.gram(Jb, Jb)))  # m_b J_b^T J_b
    bb = alg.vadd(bb, [_mul(mb, x) for x in alg.matvec_t(Jb, [-w2 * pb[0], -w2 * pb[1] + g])])
    A[2][2] = A[2][2] + robot.I_base  # the base's pitch inertia
    return Blocks(A, Bs, Cs, bb, bls)


def blocks(robot: Robot, q, qd, legs=None) -> Blocks:
    """``blocks_s`` as arrays (shapes in ``Blocks``)."""
    return alg.stack_fields(blocks_s(robot, q, qd, legs), q[0])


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


# ---------------------------------------------------------------- 3x3 SPD solves, entry by entry
def chol3(A):
    """Cholesky factor of a 3x3 SPD matrix given as nested lists of scalars: (l10, l20, l21) and the
    reciprocals of the diagonal (1/l00, 1/l11, 1/l22) (three reciprocal square roots, ``elementary.inv_sqrt``,
    then only multiplications)."""
    i00 = inv_sqrt(A[0][0])
    l10, l20 = A[1][0] * i00, A[2][0] * i00
    i11 = inv_sqrt(A[1][1] - l10 * l10)
    l21 = (A[2][1] - l20 * l10) * i11
    i22 = inv_sqrt(A[2][2] - l20 * l20 - l21 * l21)
    return (i00, l10, i11, l20, l21, i22)


def chol3_forward(L, y):
    """z = L^-1 y for the factor L of ``chol3`` (3 scalars)."""
    i00, l10, i11, l20, l21, i22 = L
    z0 = y[0] * i00
    z1 = (y[1] - l10 * z0) * i11
    return [z0, z1, (y[2] - l20 * z0 - l21 * z1) * i22]


def chol3_back(L, z):
    """x = L^-T z for the factor L of ``chol3`` (3 scalars)."""
    i00, l10, i11, l20, l21, i22 = L
    x2 = z[2] * i22
    x1 = (z[1] - l21 * x2) * i11
    return [(z[0] - l10 * x1 - l20 * x2) * i00, x1, x2]


def chol3_solve(L, y):
    """x = A^-1 y for A = L L^T, L the factor of ``chol3`` (3 scalars)."""
    return chol3_back(L, chol3_forward(L, y))


def solve_blocks(blk: Blocks, rhs, damping=None, leg_matrix=None):
    """Solve (M + diag(damping) + K) qdd = rhs with M given as blocks (arrays or nested lists of scalars, see
    ``blocks_s``). rhs (9,), damping (9,) or None (arrays or lists);
    leg_matrix: (2, 6, 6) or None, a symmetric PSD matrix per leg over [x, z, pitch, leg joints] (e.g. the
    implicit contact damping), which has M's block structure: it couples each leg only with the base.

    Schur complement on the base: S = A - sum_l B_l C_l^-1 B_l^T (3x3, SPD), entry by entry on scalars with
    the per-leg factors staged (see ``stage``)."""
    A = [[blk.A[i][j] for j in range(3)] for i in range(3)]
    B = [[[blk.B[leg][i][j] for j in range(3)] for i in range(3)] for leg in range(2)]
    C = [[[blk.C[leg][i][j] for j in range(3)] for i in range(3)] for leg in range(2)]
    if damping is not None:
        for i in range(3):
            A[i][i] = A[i][i] + damping[i]
            for leg, sl in enumerate(LEG_SLICES):
                C[leg][i][i] = C[leg][i][i] + damping[sl.start + i]
    if leg_matrix is not None:
        for i in range(3):
            for j in range(3):
                A[i][j] = A[i][j] + leg_matrix[0][i][j] + leg_matrix[1][i][j]
                for leg in range(2):
                    B[leg][i][j] = B[leg][i][j] + leg_matrix[leg][i][3 + j]
                    C[leg][i][j] = C[leg][i][j] + leg_matrix[leg][3 + i][3 + j]
    # Staged at each level: every staged entry feeds several of the next level's (see jaxbiped.physics.algebra).
    A, B, C, rhs = stage((A, B, C, [rhs[i] for i in range(N_Q)]))
    Lc = stage([chol3(C[leg]) for leg in range(2)])
    # C_l^-1 B_l^T (columns per base coordinate) and C_l^-1 r_l, the forward substitutions staged (each
    # feeds all three entries of its solve)
    ys = [[[B[leg][j][i] for i in range(3)] for j in range(3)] + [[rhs[sl.start + i] for i in range(3)]]
          for leg, sl in enumerate(LEG_SLICES)]
    zs = stage([[chol3_forward(Lc[leg], y) for y in ys[leg]] for leg in range(2)])
    CiBt, Cir = stage(([[chol3_back(Lc[leg], z) for z in zs[leg][:3]] for leg in range(2)],
                       [chol3_back(Lc[leg], zs[leg][3]) for leg in range(2)]))
    S = [[A[i][j] - sum(_dot(B[leg][i], CiBt[leg][j]) for leg in range(2)) for j in range(3)] for i in range(3)]
    rb = [rhs[i] - sum(_dot(B[leg][i], Cir[leg]) for leg in range(2)) for i in range(3)]
    S, rb = stage((S, rb))
    Ls = stage(chol3(S))
    a_base = stage(chol3_back(Ls, stage(chol3_forward(Ls, rb))))
    out = list(a_base)
    for leg in range(2):
        out += [Cir[leg][i] - _dot([CiBt[leg][j][i] for j in range(3)], a_base) for i in range(3)]
    return jnp.stack(out)


def forward_dynamics(robot: Robot, q, qd, Q, damping=None, legs=None, leg_matrix=None, blk=None):
    """qdd (9,) from the generalized force Q (9,) (S^T tau + J^T f), with optional extra diagonal
    ``damping`` (9,) and per-leg ``leg_matrix`` (2, 6, 6) on the left (used for implicit damping: pass
    dt * d and subtract d * qd from Q); ``blk``: the blocks at (q, qd) if already computed."""
    blk = stage(blocks_s(robot, q, qd, legs)) if blk is None else blk
    b = [blk.b_base[i] for i in range(3)] + [blk.b_leg[leg][i] for leg in range(2) for i in range(3)]
    rhs = [Q[i] - b[i] for i in range(N_Q)]
    return solve_blocks(blk, rhs, damping, leg_matrix)


class Partition(NamedTuple):
    """The paper's Eqs. (1)-(3) for constrained leg c and unconstrained leg u (all 3x3 or 3):

    H_c qdd_c + G_c a0 + D_c h_c + n_c = tau_c                  (1)
    H_u qdd_u + G_u a0 + D_u h_u + n_u = tau_u                  (2)
    Q_c qdd_c + Q_u qdd_u + R a0 + P_c h_c + P_u h_u + g = 0    (3)  (with the P_u h_u term, docs/controller.md section 1)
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


def partition_s(blk: Blocks, feet, support) -> Partition:
    """Eqs. (1)-(3) for ``support`` (traced: 0 left constrained, 1 right constrained) from the blocks and the
    feet (``kinematics.FootState``), arrays or nested lists; entries as nested lists of scalars."""
    c = jnp.asarray(support) > 0.5  # right leg constrained

    def pick(x):  # x has a leading leg axis: returns (x_c, x_u)
        x0, x1 = alg.unstack(x[0]), alg.unstack(x[1])
        return alg.where(c, x1, x0), alg.where(c, x0, x1)

    H_c, H_u = pick(blk.C)
    Q_c, Q_u = pick(blk.B)
    n_c, n_u = pick(blk.b_leg)
    D = [[[-feet.J[leg][j][3 + i] for j in range(3)] for i in range(3)] for leg in range(2)]  # -J_leg^T
    P = [[[-feet.J[leg][j][i] for j in range(3)] for i in range(3)] for leg in range(2)]  # -J_base^T
    D_c, D_u = pick(D)
    P_c, P_u = pick(P)
    R = alg.unstack(blk.A)
    return Partition(H_c, alg.transpose(Q_c), D_c, n_c, H_u, alg.transpose(Q_u), D_u, n_u, Q_c, Q_u, R, P_c, P_u,
                     alg.unstack(blk.b_base))


