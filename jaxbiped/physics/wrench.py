"""The contact wrench a flat foot can get from the ground, and the nearest such wrench to a requested one
(docs/controller.md section 8). Entry by entry (``jaxbiped.physics.algebra``): any batch layout.

A wrench is w = (F_x, F_z, M_y) about the foot's reference point, on the sole below the ankle (the contact
model's convention: M_y = sum (r_z f_x - r_x f_z) over the sole points, so the foot's centre of pressure lies
at x_ref - M_y / F_z). A unilateral, frictional contact over the sole [x_ref - l_heel, x_ref + l_toe] gives it
iff (the contact wrench cone, Caron, Pham and Nakamura, ICRA 2015, restricted to the sagittal plane)

    F_z >= f_min,   |F_x| <= mu F_z,   -l_toe F_z <= M_y <= l_heel F_z,

five half-spaces a_i . w <= b_i (``cone_rows``). ``project`` returns the nearest wrench of that set in the
metric (w - w_d)^T diag(weights) (w - w_d): a quadratic program in 3 unknowns, solved exactly by enumerating
its possible active sets (at most 3 of the 5 constraints, 20 sets), each an equality-constrained least-squares
problem in closed form, and keeping the feasible candidate of lowest cost (each feasible candidate costs at
least the optimum, and the optimum is the candidate of its own active set). No data-dependent control flow;
differentiable wherever the active set does not change.
"""
from __future__ import annotations

import functools
import itertools

import jax.numpy as jnp

from jaxbiped.physics import algebra as alg


def sole_extent(robot):
    """(l_heel, l_toe) [m]: how far the sole reaches behind and ahead of the foot's reference point (below the
    ankle, ``robot.ankle_x`` forward of the sole's centre)."""
    return 0.5 * robot.sole_length + robot.ankle_x, 0.5 * robot.sole_length - robot.ankle_x


def cone_rows(mu, l_heel, l_toe, f_min):
    """The five half-spaces a . w <= b of the feasible wrenches: a list of ((a_Fx, a_Fz, a_My), b), scalars.
    mu: friction coefficient the controller allows; l_heel, l_toe: sole extent behind and ahead of the
    reference point [m]; f_min: smallest normal force [N]."""
    return [((0.0, -1.0, 0.0), -f_min),  # F_z >= f_min
            ((1.0, -mu, 0.0), 0.0),  # F_x <= mu F_z
            ((-1.0, -mu, 0.0), 0.0),  # -F_x <= mu F_z
            ((0.0, -l_heel, 1.0), 0.0),  # M_y <= l_heel F_z (centre of pressure behind the reference <= l_heel)
            ((0.0, -l_toe, -1.0), 0.0)]  # -M_y <= l_toe F_z (ahead <= l_toe)


def violation(w, rows):
    """The largest a . w - b over the rows (<= 0: feasible) [N or N m]."""
    return functools.reduce(jnp.maximum, [alg.dot(a, w) - b for a, b in rows])


# Every set of at most 3 of the 5 rows that can be active together, less those that are singular or never
# feasible for a sole's rows (``cone_rows``, ``pair_cone_rows``: the first three rows are the same in both):
# {F_z, both friction rows} and {F_z, both centre-of-pressure rows} (none of their rows has an M_y, resp. an
# F_x, component); both friction rows together, with or without a centre-of-pressure row (F_x = +-mu F_z
# gives F_z = 0 < f_min; at f_min = 0 that point is the cone's apex, which sets with the F_z row reach too).
# 20 sets. Two feet's rows with a height difference give the centre-of-pressure rows a small F_x component;
# {F_z, both centre-of-pressure rows} is then the cone's apex at the least normal force, far from any wrench a
# standing robot needs, and stays left out.
ACTIVE_SETS = [s for k in range(4) for s in itertools.combinations(range(5), k)
               if s not in ((0, 1, 2), (0, 3, 4)) and not {1, 2} <= set(s)]


def _det_small(M):
    """What ``_solve_small`` divides by for M (lists of scalars): for 2 x 2 M its determinant (floored away
    from 0 by ``_nz``), for 3 x 3 M the inverse of its determinant (``algebra.factor3``, floored), for 1 x 1
    M nothing (None)."""
    n = len(M)
    if n == 2:
        return _nz(M[0][0] * M[1][1] - M[0][1] * M[1][0])
    if n == 3:
        return alg.factor3(M, det_floor=1e-12).inv_det
    return None


def _solve_small(M, r, det):
    """M x = r for a symmetric positive definite 1 x 1, 2 x 2 or 3 x 3 M (lists of scalars), in closed form,
    with det = ``_det_small(M)``; a singular M (dependent constraints, e.g. mu = 0) gives a huge, finite x,
    which the feasibility test then rejects (no inf or NaN, whose gradients would leak through the
    selection)."""
    n = len(r)
    if n == 1:
        return [r[0] / _nz(M[0][0])]
    if n == 2:
        return [(M[1][1] * r[0] - M[0][1] * r[1]) / det, (M[0][0] * r[1] - M[1][0] * r[0]) / det]
    return alg.solve3(alg.Factor3(alg.factor3(M).cof, det), r)


def _nz(x, eps=1e-12):
    return jnp.where(jnp.abs(x) < eps, eps, x)


def project(w_d, rows, weights=(1.0, 1.0, 1.0), tol=None, metric_inv=None):
    """The wrench of the set {a . w <= b} nearest to w_d = (F_x, F_z, M_y) in the metric
    (w - w_d)^T M (w - w_d), M = diag(weights) (weights > 0: how much each component may give way; e.g.
    weighting M_y by 1 / l^2 measures a moment in the force it takes at the sole's end), or any symmetric
    positive definite M given by its inverse ``metric_inv`` (3 x 3 scalars; the controller's metric is the
    base accelerations' one mapped to wrenches, docs/controller.md section 9). Returns (w, active) with w the
    projection (3 scalars; w_d itself when feasible) and active the number of constraints active at it (0: w_d
    was feasible). Exact: every candidate active set is solved (``ACTIVE_SETS``) and the feasible one of least
    cost kept; tol [N] is the slack a candidate may violate a constraint by (round-off; default 64 machine
    epsilons of the dtype times 1 + |w_d|_1, so a candidate on a constraint passes in float32 too).

    With the active set S held as equalities, w = w_d - M^-1 A_S^T lam with (A_S M^-1 A_S^T) lam = r_S,
    r = A w_d - b, and cost lam . r_S. Every row's value at that w is r_j - sum_{i in S} G_ji lam_i with the
    rows' Gram matrix G = A M^-1 A^T, so G, r and M^-1 A^T are formed once for all sets and w only for the
    chosen one (docs/controller.md section 8). The levels are staged (``algebra.stage``): the rows and the
    metric; G, r and M^-1 A^T; the sets' determinants; their multipliers; their costs; the chosen set; its
    multipliers. Each is then computed once instead of once per value of the next level that uses it
    (docs/performance.md section 5)."""
    if metric_inv is None:
        metric_inv = [[1.0 / weights[i] if i == j else 0.0 for j in range(3)] for i in range(3)]
    if tol is None:
        eps = jnp.finfo(jnp.result_type(*[jnp.asarray(x) for x in w_d])).eps
        tol = 64.0 * eps * (1.0 + jnp.abs(w_d[0]) + jnp.abs(w_d[1]) + jnp.abs(w_d[2]))
    rows, metric_inv = alg.stage((rows, metric_inv))
    A = [a for a, _ in rows]
    n = len(rows)
    MiA = [alg.matvec(metric_inv, a) for a in A]  # M^-1 a_i, 3 scalars per row
    upper = {(i, j): alg.dot(A[i], MiA[j]) for i in range(n) for j in range(i, n)}
    r = [alg.dot(A[i], w_d) - rows[i][1] for i in range(n)]
    MiA, upper, r, tol = alg.stage((MiA, upper, r, tol))
    G = [[upper[min(i, j), max(i, j)] for j in range(n)] for i in range(n)]
    sets = ACTIVE_SETS[1:]
    Ms = [[[G[i][j] for j in S] for i in S] for S in sets]
    dets = alg.stage([_det_small(M) for M in Ms])
    lams = alg.stage([_solve_small(M, [r[i] for i in S], d) for S, M, d in zip(sets, Ms, dets)])
    costs = []
    for S, lam in zip(sets, lams):
        # the other rows' values there (the active rows' are 0 by construction: testing their round-off
        # against tol rejected the optimum where the multipliers are large)
        slack = [r[j] - alg.dot([G[j][i] for i in S], lam) for j in range(n) if j not in S]
        ok = functools.reduce(jnp.maximum, slack) <= tol
        costs.append(jnp.where(ok, alg.dot(lam, [r[i] for i in S]), jnp.inf))
    costs = alg.stage(costs)
    # the first set of least cost (0: the empty set, w_d itself, feasible iff every r_i <= tol), then its
    # multipliers (0 for the rows not in it)
    best = best_k = jnp.zeros_like(r[0])  # (strongly typed, so that they are staged)
    best_cost = jnp.where(functools.reduce(jnp.maximum, r) <= tol, 0.0, jnp.inf)
    for m, (S, cost) in enumerate(zip(sets, costs)):
        better = cost < best_cost
        best = jnp.where(better, float(m + 1), best)
        best_cost = jnp.where(better, cost, best_cost)
        best_k = jnp.where(better, float(len(S)), best_k)
    best, best_k = alg.stage((best, best_k))
    best_lam = [0.0] * n
    for m, (S, lam) in enumerate(zip(sets, lams)):
        for i, j in enumerate(S):
            best_lam[j] = jnp.where(best == float(m + 1), lam[i], best_lam[j])
    best_lam = alg.stage(best_lam)
    w = [w_d[k] - alg.dot([MiA[i][k] for i in range(n)], best_lam) for k in range(3)]
    return w, best_k


def transport(w, r):
    """The wrench w = (F_x, F_z, M_y) about a point moved to a point r = (r_x, r_z) [m] behind it (w about
    p + r expressed about p): the same forces, M_y + r_z F_x - r_x F_z (the contact model's convention)."""
    return [w[0], w[1], w[2] + r[1] * w[0] - r[0] * w[1]]


def distribute(w, r_x, l_heel, l_toe, lo, hi, r_z=0.0):
    """Share a total ground wrench w = (F_x, F_z, M_y) about foot c's reference point between foot c and a
    foot u whose reference point is r_x [m] ahead of it (behind for r_x < 0) and r_z [m] above it, both flat
    with the same sole [-l_heel, l_toe] about its reference point (docs/controller.md section 11).

    The lever rule: foot u takes the share alpha of both forces that puts the two feet's forces' centre of
    pressure at w's, alpha = p / r_x with p = -M_y / F_z, clipped to [lo, hi] (0 <= lo <= hi <= 1); whatever
    moment the clipped lever leaves goes to foot c's ankle up to its sole's end, the rest to foot u's. Both
    feet's forces keep w's friction ratio. Where w lies in ``pair_cone_rows(mu, l_heel, l_toe, f_min, r_x, lo,
    hi)`` both wrenches are in their sole's cone (with normal forces of at least lo and 1 - hi of F_z) and add
    up to w (``transport``); otherwise the moment each foot gets is clipped at its sole's end and the sum falls
    short. Returns (w_c, w_u), each 3 scalars about its own foot's reference point."""
    fx, fz, my = w
    safe_fz = jnp.where(fz > 1e-6, fz, 1e-6)
    side = jnp.abs(r_x) > 1e-4  # feet side by side: no lever
    safe_r = jnp.where(side, r_x, 1e-4)
    alpha = jnp.clip(jnp.where(side, -my / safe_fz / safe_r, 0.5), lo, hi)
    fu = [alpha * fx, alpha * fz]
    fc = [fx - fu[0], fz - fu[1]]
    # the moment left for the ankles once u's forces act at its reference point (a pure moment is the same
    # about either foot's point)
    m_res = my - r_z * fu[0] + r_x * fu[1]
    m_c = jnp.clip(m_res, -l_toe * fc[1], l_heel * fc[1])
    m_u = jnp.clip(m_res - m_c, -l_toe * fu[1], l_heel * fu[1])
    return [fc[0], fc[1], m_c], [fu[0], fu[1], m_u]


def pair_cone_rows(mu, l_heel, l_toe, f_min, r_x, lo, hi, r_z=0.0, back=1.0):
    """The wrenches about foot c's reference point that two flat feet, foot u's reference point r_x [m] ahead
    and r_z [m] above, can give together when foot u takes a share in [lo, hi] of the forces
    (``distribute``): friction mu, a normal force of at least f_min [N], and the moment the ankles must carry
    once the forces act at the feet's reference points, M_y + alpha (r_x F_z - r_z F_x), within the two soles'
    reach [-l_toe F_z, l_heel F_z] for some share alpha. With r_z = 0 the centre of pressure lies between
    lo r_x - l_heel and hi r_x + l_toe (for r_x >= 0; the other way round for r_x < 0); the feet's height
    difference (millimetres on the ground) is taken as too small to change the sign of r_x F_z - r_z F_x.
    back in [0, 1] scales the sole length the reach may use at its end away from foot u (foot c's heel for
    r_x >= 0): 0 keeps the centre of pressure ahead of the lever's end there (the load transfer,
    docs/controller.md section 11). The five rows of ``cone_rows``, with the reach widened."""
    ahead = r_x >= 0.0
    a_lo = jnp.where(ahead, lo, hi)  # the share at the heel-side end of the reach
    a_hi = jnp.where(ahead, hi, lo)
    l_heel = jnp.where(ahead, back * l_heel, l_heel)
    l_toe = jnp.where(ahead, l_toe, back * l_toe)
    rows = cone_rows(mu, l_heel, l_toe, f_min)
    return rows[:3] + [((-a_lo * r_z, a_lo * r_x - l_heel, 1.0), 0.0),
                       ((a_hi * r_z, -l_toe - a_hi * r_x, -1.0), 0.0)]
