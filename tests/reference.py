"""Array twins of the package's hot-path functions, kept only as test references: per-point contact sums
(the hot path goes through the feet's frames), the literal Eq. (7) with the measured wrench, full 9-column
Jacobians, the partition of Eqs. (1)-(3) as arrays."""
import jax.numpy as jnp

from jaxbiped.params import LEG_SLICES, N_Q, Robot
from jaxbiped.physics import algebra as alg
from jaxbiped.physics import dynamics
from jaxbiped.physics import kinematics as kin_
from jaxbiped.physics.contact import ContactPoints
from jaxbiped.physics.dynamics import Blocks, Partition, blocks_s, partition_s

def _point_jacobian_rows(pts: ContactPoints, leg, i):
    """(Jx, Jz) of sole point i as lists of 6 scalars; the x and z columns are the identity."""
    J = pts.J[leg][i]
    return [1.0, 0.0] + [J[0][k] for k in range(2, 6)], [0.0, 1.0] + [J[1][k] for k in range(2, 6)]


def damping_matrix_s(pts: ContactPoints, C):
    """Per leg: sum_i J_i^T C_i J_i over the leg's sole points, in the leg's local coordinates
    [x, z, pitch, hip, knee, ankle], as nested lists [leg][6][6] of scalars (pts, C: arrays or nested lists).
    The contact force's velocity dependence is f(v) ~ f - C (v' - v), so adding dt * this matrix to the mass
    matrix integrates the contact damping implicitly (linearized backward Euler), which is stable for any
    damping (the explicit damper is unstable once c dt exceeds twice the foot's small effective mass).

    The C J products of each point are staged (``alg.stage``): every one feeds 6 entries of the sum."""
    n = len(pts.J[0])
    out = []
    for leg in range(2):
        rows = []
        for i in range(n):
            Jx, Jz = _point_jacobian_rows(pts, leg, i)
            cxx, cxz, czz = C[leg][i][0][0], C[leg][i][0][1], C[leg][i][1][1]
            ux = [alg.add(alg.mul(cxx, a), alg.mul(cxz, b)) for a, b in zip(Jx, Jz)]  # rows of C J
            uz = [alg.add(alg.mul(cxz, a), alg.mul(czz, b)) for a, b in zip(Jx, Jz)]
            rows.append((Jx, Jz, ux, uz))
        rows = alg.stage(rows)
        K = [[0.0] * 6 for _ in range(6)]
        for Jx, Jz, ux, uz in rows:
            for j in range(6):
                for k in range(j, 6):
                    K[j][k] = alg.add(K[j][k], alg.add(alg.mul(Jx[j], ux[k]), alg.mul(Jz[j], uz[k])))
        out.append([[K[min(j, k)][max(j, k)] for k in range(6)] for j in range(6)])
    return out


def generalized_forces_s(pts: ContactPoints, f):
    """Local generalized forces sum_i J_i^T f_i of each leg, as lists [leg][6] of scalars."""
    out = []
    for leg in range(2):
        Q = [0.0] * 6
        for i in range(len(pts.J[0])):
            Jx, Jz = _point_jacobian_rows(pts, leg, i)
            fx, fz = f[leg][i][0], f[leg][i][1]
            Q = [alg.add(Q[k], alg.add(alg.mul(Jx[k], fx), alg.mul(Jz[k], fz))) for k in range(6)]
        out.append(Q)
    return out


def support_torque_measured(part: dynamics.Partition, a0, qdd_u, h_c, h_u):
    """Eq. (7) literally: the constrained-leg torque (3,) given the MEASURED wrench h_c, via Eq. (3) solved
    for qdd_c and then Eq. (1). Exact for the model, but not used in the loop: Q_c's ankle column carries only
    the foot's inertia, so the commanded ankle acceleration is huge and the foot-ground loop diverges at
    dt = 1 ms on the compliant ground (measured: the support force grows 67 N -> 2 kN in 4 ms)."""
    rhs = alg.vadd(alg.matvec(part.Q_u, qdd_u), alg.matvec(part.R, a0), alg.matvec(part.P_c, h_c),
                   alg.matvec(part.P_u, h_u), part.g)
    qdd_c = alg.solve3(part.Q_c, [-r for r in rhs])
    return jnp.stack(alg.vadd(alg.matvec(part.H_c, qdd_c), alg.matvec(part.G_c, a0), alg.matvec(part.D_c, h_c),
                              part.n_c))


def solve3(A, b):
    """Solve a general 3x3 system A x = b (arrays or nested lists) by Cramer's rule (A well conditioned away
    from singular poses). Returns (3,)."""
    return jnp.stack(alg.solve3(A, b))


def leg_jacobian_to_full(J_local, leg: int):
    """Embed a local leg Jacobian (..., 6) into the 9 columns of q."""
    J = jnp.zeros(J_local.shape[:-1] + (N_Q,), J_local.dtype)
    J = J.at[..., :3].set(J_local[..., :3])
    return J.at[..., LEG_SLICES[leg]].set(J_local[..., 3:])


def partition(robot: Robot, q, qd, support, blk: Blocks | None = None, feet=None) -> Partition:
    """Eqs. (1)-(3) for ``support`` (traced int or float: 0 left constrained, 1 right constrained), as arrays
    (3x3 or 3)."""
    if blk is None:
        blk = blocks_s(robot, q, qd)
    if feet is None:
        feet = kin_.feet_s(robot, q, qd)
    return alg.stack_fields(partition_s(blk, feet, support), q[0])
