"""The contact wrench cone and the projection onto it (jaxbiped.physics.wrench): the cone holds every wrench
the contact model's sole points can produce, a feasible wrench is returned as it is, an infeasible one goes to
the nearest point of the cone (against a brute-force grid), and its gradient matches central differences."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize

from jaxbiped.physics import contact, wrench

MU, L_HEEL, L_TOE, F_MIN = 0.6, 0.10, 0.10, 5.0
ROWS = wrench.cone_rows(MU, L_HEEL, L_TOE, F_MIN)


def _project(w, weights=(1.0, 1.0, 100.0)):
    p, k = wrench.project([jnp.asarray(x) for x in w], ROWS, weights)
    return np.array([float(x) for x in p]), float(k)


def test_cone_holds_every_wrench_of_the_sole_points():
    """Point forces on the sole (unilateral, inside friction) summed by the contact model's own wrench
    function (about the reference point on the sole below the ankle) always satisfy the five rows, and the
    centre of pressure x_ref - M_y / F_z is the contact model's ZMP."""
    rng = np.random.default_rng(0)
    xs = np.linspace(-L_HEEL, L_TOE, 4)
    rows0 = wrench.cone_rows(MU, L_HEEL, L_TOE, 0.0)
    for _ in range(200):
        fz = rng.uniform(0.0, 50.0, 4) * (rng.random(4) < 0.7)
        fx = rng.uniform(-MU, MU, 4) * fz
        R = [[(x, 0.0) for x in xs]] * 2
        f = [[(a, b) for a, b in zip(fx, fz)]] * 2
        Fx, Fz, My = contact.foot_wrench_offsets_s(R, f)[0]
        assert float(wrench.violation([Fx, Fz, My], rows0)) <= 1e-9
        if Fz > 1e-6:  # the reference point at x = 0: the centre of pressure is the contact model's ZMP
            pts = contact.ContactPoints(p=[[(x, 0.0) for x in xs]] * 2, v=None, J=None)
            _, x_feet, _, _ = contact.zmp(pts, f)
            assert -float(My) / float(Fz) == pytest.approx(float(x_feet[0]), abs=1e-12)


def test_feasible_wrench_is_returned_unchanged():
    for w in ([0.0, 100.0, 0.0], [50.0, 100.0, -9.0], [-59.0, 100.0, 9.9], [0.0, F_MIN, 0.0]):
        p, k = _project(w)
        np.testing.assert_array_equal(p, w)
        assert k == 0.0


@pytest.mark.parametrize("w", [[0.0, -20.0, 0.0], [80.0, 100.0, 0.0], [0.0, 100.0, -19.0], [-30.0, 10.0, 8.0],
                               [5.0, -4.0, -19.0], [100.0, 50.0, 20.0]])
def test_infeasible_wrench_goes_to_the_nearest_point_of_the_cone(w):
    weights = np.array([1.0, 1.0, 100.0])
    p, k = _project(w, tuple(weights))
    assert float(wrench.violation(list(p), ROWS)) <= 1e-7 and k >= 1
    cost = float(np.sum(weights * (p - w) ** 2))
    # brute force: every feasible point of a fine grid around w costs at least as much
    g = np.stack(np.meshgrid(np.linspace(-100, 100, 161), np.linspace(0, 150, 151), np.linspace(-20, 20, 161),
                             indexing="ij"), -1).reshape(-1, 3)
    feas = np.ones(len(g), bool)
    for a, b in ROWS:
        feas &= g @ np.array(a) <= b + 1e-12
    gc = np.sum(weights * (g[feas] - w) ** 2, -1)
    assert cost <= gc.min() + 1e-9
    # and no feasible point of a fine grid next to it is nearer (convex: local optimality is global)
    d = np.stack(np.meshgrid(*[np.linspace(-r, r, 41) for r in (2.0, 2.0, 0.2)], indexing="ij"), -1).reshape(-1, 3)
    loc = p + d
    ok = np.ones(len(loc), bool)
    for a, b in ROWS:
        ok &= loc @ np.array(a) <= b + 1e-12
    assert ok.sum() > 100 and cost <= np.sum(weights * (loc[ok] - w) ** 2, -1).min() + 1e-9


def test_projection_gradient_matches_central_differences():
    weights = (1.0, 1.0, 100.0)

    def f(w):
        p, _ = wrench.project([w[0], w[1], w[2]], ROWS, weights)
        return jnp.stack(p)

    for w0 in (jnp.array([80.0, 100.0, 3.0]), jnp.array([10.0, 60.0, -9.0]), jnp.array([20.0, 40.0, 6.0])):  # one active constraint each
        J = np.asarray(jax.jacfwd(f)(w0))
        Jr = np.asarray(jax.jacrev(f)(w0))
        h = 1e-5
        fd = np.stack([(np.asarray(f(w0 + h * e)) - np.asarray(f(w0 - h * e))) / (2 * h) for e in np.eye(3)], 1)
        np.testing.assert_allclose(J, fd, atol=1e-6)
        np.testing.assert_allclose(Jr, fd, atol=1e-6)
        assert np.all(np.isfinite(J))


def test_batched_and_jitted():
    ws = jnp.array([[0.0, -20.0, 0.0], [80.0, 100.0, 0.0], [0.0, 100.0, 0.0]])
    p, k = jax.jit(lambda w: wrench.project([w[:, 0], w[:, 1], w[:, 2]], ROWS, (1.0, 1.0, 100.0)))(ws)
    for i in range(3):
        np.testing.assert_allclose([float(x[i]) for x in p], _project(np.asarray(ws[i]))[0], rtol=1e-12, atol=1e-12)
    assert [float(x) for x in k] == [1.0, 1.0, 0.0]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_full_metric_projection_is_the_nearest_point(seed):
    """With a full symmetric positive definite metric (the controller's, Lam G^-1 Lam^T as its inverse), the
    projection is feasible and no feasible point of a fine grid is nearer in that metric; its gradient
    matches central differences."""
    rng = np.random.default_rng(seed)
    L = rng.normal(0.0, 1.0, (3, 3)) + 3.0 * np.eye(3)
    Minv = L @ np.diag([1 / 14.0, 1 / 14.0, 2.0]) @ L.T
    M = np.linalg.inv(Minv)
    w = np.array([rng.uniform(-60, 60), rng.uniform(-30, 80), rng.uniform(-15, 15)])

    def f(x):
        p, _ = wrench.project([x[0], x[1], x[2]], ROWS, metric_inv=[[float(v) for v in r] for r in Minv])
        return jnp.stack(p)

    p = np.asarray(f(jnp.asarray(w)))
    assert float(wrench.violation(list(p), ROWS)) <= 1e-7
    cost = (p - w) @ M @ (p - w)
    g = np.stack(np.meshgrid(np.linspace(-100, 100, 121), np.linspace(0, 150, 121), np.linspace(-20, 20, 121),
                             indexing="ij"), -1).reshape(-1, 3)
    feas = np.ones(len(g), bool)
    for a, b in ROWS:
        feas &= g @ np.array(a) <= b + 1e-12
    d = g[feas] - w
    assert cost <= np.einsum("ni,ij,nj->n", d, M, d).min() + 1e-9
    h = 1e-5
    J = np.asarray(jax.jacfwd(f)(jnp.asarray(w)))
    fd = np.stack([(np.asarray(f(jnp.asarray(w + h * e))) - np.asarray(f(jnp.asarray(w - h * e)))) / (2 * h)
                   for e in np.eye(3)], 1)
    np.testing.assert_allclose(J, fd, atol=1e-5)


@pytest.mark.parametrize("seed", [0, 1])
def test_distribution_gives_both_feet_feasible_wrenches_adding_up_to_the_total(seed):
    """``distribute``: for totals in the pair's cone, both feet's wrenches are in their soles' cones, foot u's
    share of the normal force is in [lo, hi], and they add up to the total about foot c's point (exactly);
    for totals outside it, each foot still gets a wrench of its sole (clipped moments)."""
    rng = np.random.default_rng(seed)
    l_heel, l_toe, mu = 0.08, 0.12, 0.6
    for r_x in (0.15, -0.12, 0.0):
        lo, hi = 0.2, 0.85
        pair = wrench.pair_cone_rows(mu, l_heel, l_toe, 0.0, r_x, lo, hi)
        fz = rng.uniform(20.0, 200.0, 400)
        fx = rng.uniform(-0.8, 0.8, 400) * fz
        p = rng.uniform(-0.25, 0.35, 400)  # centre of pressure about c
        w = [jnp.asarray(fx), jnp.asarray(fz), jnp.asarray(-p * fz)]
        w_c, w_u = wrench.distribute(w, r_x, l_heel, l_toe, lo, hi)
        total = np.asarray(w_c) + np.asarray(wrench.transport(w_u, [r_x, 0.0]))
        inside = np.asarray(wrench.violation(w, pair)) <= 0.0
        assert inside.sum() > 50 and (~inside).sum() > 50
        np.testing.assert_allclose(total[:, inside], np.asarray(w)[:, inside], atol=1e-9, rtol=1e-12)
        share = np.asarray(w_u[1]) / np.asarray(w[1])
        assert np.all(share >= lo - 1e-12) and np.all(share <= hi + 1e-12)
        for f, rows in ((w_c, wrench.cone_rows(mu, l_heel, l_toe, 0.0)), (w_u, wrench.cone_rows(mu, l_heel, l_toe, 0.0))):
            v = np.asarray(wrench.violation(f, rows))
            friction_ok = np.abs(fx) <= mu * fz
            assert np.all(v[friction_ok] <= 1e-9)
        # outside the cone: the shortfall is in the moment only
        np.testing.assert_allclose(total[:2], np.asarray(w)[:2], rtol=1e-12, atol=1e-9)


def test_pair_cone_is_what_two_sole_cones_can_give():
    """The pair's cone against brute force: a total whose centre of pressure lies just inside the reach
    (lo r_x - l_heel .. hi r_x + l_toe) has a split, one just outside has none (grid over shares and
    moments)."""
    l_heel, l_toe, r_x, lo, hi = 0.08, 0.12, 0.15, 0.25, 0.8
    rows_pair = wrench.pair_cone_rows(0.6, l_heel, l_toe, 0.0, r_x, lo, hi)
    fz = 100.0

    def splittable(p):
        for a in np.linspace(lo, hi, 111):
            # CoP of the pair = (1-a) p_c + a (r_x + p_u) with p_c in [-l_heel, l_toe], p_u too
            reach_lo = (1 - a) * -l_heel + a * (r_x - l_heel)
            reach_hi = (1 - a) * l_toe + a * (r_x + l_toe)
            if reach_lo - 1e-12 <= p <= reach_hi + 1e-12:
                return True
        return False

    for p in (lo * r_x - l_heel + 1e-3, hi * r_x + l_toe - 1e-3, lo * r_x - l_heel - 1e-3, hi * r_x + l_toe + 1e-3):
        inside = float(wrench.violation([0.0, fz, -p * fz], rows_pair)) <= 0.0
        assert inside == splittable(p)


@pytest.mark.parametrize("f_min", [5.0, 0.0])
def test_projection_satisfies_the_optimality_conditions(f_min):
    """The KKT conditions, which certify the nearest point of a convex set, on 2000 random wrenches and full
    metrics (float64), on a sole's cone and on two feet's cones with a height difference: the projection is
    feasible, the rows active there hold multipliers lam >= 0 with M (w - w_d) + A_act^T lam = 0, and the
    reported count is the number of active rows."""
    rng = np.random.default_rng(7)
    n = 2000
    L = rng.normal(0.0, 0.6, (n, 3, 3)) + 3.0 * np.eye(3)  # metrics of condition number up to ~10^3
    Minv = np.einsum("nij,j,nkj->nik", L, [1 / 14.0, 1 / 14.0, 2.0], L)
    W = np.stack([rng.uniform(-80, 80, n), rng.uniform(-40, 120, n), rng.uniform(-20, 20, n)], 1)
    mi = [[jnp.asarray(Minv[:, i, j]) for j in range(3)] for i in range(3)]
    for rows in (wrench.cone_rows(MU, L_HEEL, L_TOE, f_min),
                 wrench.pair_cone_rows(MU, L_HEEL, L_TOE, f_min, 0.15, 0.2, 0.85, r_z=0.004),
                 wrench.pair_cone_rows(MU, L_HEEL, L_TOE, f_min, -0.12, 0.2, 0.85, r_z=-0.003, back=0.3)):
        A = np.array([[float(x) for x in a] for a, _ in rows])
        b = np.array([float(x) for _, x in rows])
        p, k = jax.jit(lambda w, mi: wrench.project(w, rows, metric_inv=mi))(list(W.T), mi)
        P, k = np.stack([np.asarray(x) for x in p], 1), np.asarray(k)
        assert np.mean(k > 0) > 0.3  # most of them are outside the cone
        v = P @ A.T - b  # (n, 5)
        assert np.all(v.max(1) <= 1e-11 * (1.0 + np.abs(W).sum(1)))
        for i in range(n):
            act = np.abs(v[i]) <= 1e-7 * (1.0 + np.abs(W[i]).sum())
            g = np.linalg.solve(Minv[i], P[i] - W[i])  # M (w - w_d)
            if not act.any():
                assert k[i] == 0 and np.abs(g).max() <= 1e-9
                continue
            lam, res = scipy.optimize.nnls(A[act].T, -g)  # lam >= 0 with A_act^T lam = -g, if one exists
            assert res <= 1e-7 * (1.0 + np.abs(g).max()), (i, v[i], lam)
            assert k[i] == act.sum() or (act.sum() > 3 and k[i] == 3), (i, k[i], v[i])
