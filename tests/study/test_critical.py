"""The critical push's bisection and its implicit gradient (docs/metrics.md section 11) on a synthetic
evaluator whose boundary F*(z) is known in closed form, and the ensemble's F50 as its members' upper median.
The same on the simulator, against central differences of the bisection: tests/study/test_tune_f50.py."""
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np

from jaxbiped import metrics, pipeline
from jaxbiped.study.tune import critical as cr
from jaxbiped.study.tune import f50
from jaxbiped.study.tune.spec import CriticalObjective, PushSet


def _f_star(z, r):
    """The synthetic runs' critical forces [N]: (n_runs,) for z (2,) and per-run offsets r (n_runs,)."""
    return 50.0 + 10.0 * jnp.sin(z[0]) + 3.0 * z[1] ** 2 + r


def _margin(z, f, r):
    """A margin that is smooth and crosses zero at F* but is not linear in F or z."""
    return jnp.tanh((_f_star(z, r) - f) / 5.0) * (1.0 + 0.1 * z[0] ** 2)


def test_bisection_finds_each_runs_boundary_and_the_ift_its_gradient():
    r = jnp.asarray([-4.0, -1.0, 0.5, 2.0, 3.0, 7.0])
    z = jnp.asarray([0.3, -0.7])
    margins = jax.jit(lambda Z, f, p, s: jax.vmap(_margin)(Z, f, r))
    crit = cr.bisect(margins, jnp.tile(z, (6, 1)), None, None, 20.0, 100.0, 1e-4)
    exact = np.asarray(_f_star(z, r))
    assert np.all(crit.bracket == 0)
    np.testing.assert_allclose(crit.force, exact, atol=1e-4)
    assert crit.walks == 6 * (2 + cr.n_probes(20.0, 100.0, 1e-4))
    assert np.all(crit.margin_lo > 0.0)
    # the implicit gradient at the last surviving force against the closed form dF*/dz
    for i in range(6):
        g, dg_df, gv = cr.implicit_gradient(lambda zz, f: _margin(zz, f, r[i]), z, jnp.asarray(crit.lo[i]))
        want = np.array([10.0 * np.cos(0.3), 6.0 * -0.7])
        np.testing.assert_allclose(np.asarray(g), want, rtol=1e-4)
        assert float(dg_df) < 0.0 and 0.0 <= float(gv) < 1e-4
    # exact at the root itself
    g, _, _ = cr.implicit_gradient(lambda zz, f: _margin(zz, f, 0.0), z, _f_star(z, 0.0))
    np.testing.assert_allclose(np.asarray(g), [10.0 * np.cos(0.3), -4.2], rtol=1e-12)


def test_out_of_range_runs_are_flagged_and_f50_is_the_upper_median():
    r = jnp.asarray([-40.0, 0.0, 60.0])
    margins = lambda Z, f, p, s: jax.vmap(_margin)(Z, f, r)  # noqa: E731
    crit = cr.bisect(margins, jnp.zeros((3, 2)), None, None, 20.0, 100.0, 0.1)
    np.testing.assert_array_equal(crit.bracket, [-1, 0, 1])
    np.testing.assert_allclose(crit.force, [20.0, 50.0, 100.0], atol=0.05)
    # upper median: with 4 members the 3rd smallest (half of them have fallen at it), with 3 the middle one
    f, idx = cr.f50(np.array([40.0, 10.0, 30.0, 20.0, 7.0, 5.0, 6.0, 9.0]), 4)
    np.testing.assert_array_equal(f, [30.0, 7.0])
    np.testing.assert_array_equal(idx, [2, 4])
    f, idx = cr.f50(np.array([3.0, 1.0, 2.0]), 3)
    assert f[0] == 2.0 and idx[0] == 2
    # the member phases: jittered within the cell around each phase, seeded
    ph = cr.member_phases([0.1, 0.5], 4, 0, 0.05)
    assert ph.shape == (2, 4) and np.all(np.abs(ph - np.array([[0.1], [0.5]])) <= 0.025)
    np.testing.assert_array_equal(ph, cr.member_phases([0.1, 0.5], 4, 0, 0.05))
    assert not np.array_equal(ph, cr.member_phases([0.1, 0.5], 4, 1, 0.05))


def test_the_fall_margin_is_negative_exactly_where_the_fall_test_says_fell():
    """``metrics.fall_margin`` against ``metrics.fall_test`` on states drawn around each threshold: base height,
    pitch and a loaded or unloaded sole's tilt."""
    params = pipeline.default_params()
    hz = float(params.gait.Hz)
    rng = np.random.default_rng(0)
    w = float(metrics.weight(params.robot))
    for _ in range(400):
        q = np.zeros(9)
        q[1] = hz + rng.uniform(-1.3, 1.3) * metrics.FALL_DZ
        q[2] = rng.uniform(-1.3, 1.3) * metrics.FALL_PITCH
        a = rng.uniform(-1.3, 1.3, 2) * metrics.FALL_TILT
        fz = np.where(rng.uniform(size=2) < 0.5, 0.0, 0.5 * w)
        out = SimpleNamespace(q=jnp.asarray(q), qd=jnp.zeros(9), fz=jnp.asarray(fz), sole_angle=jnp.asarray(a),
                              sole_cos=jnp.asarray(np.cos(a)))
        fell, diverged = metrics.fall_test(params, out)
        m = float(metrics.fall_margin(params, out))
        assert not bool(diverged) and bool(fell) == (m < 0.0), (q[1:3], a, fz, m)


def test_objective_aggregates_and_the_paired_held_out_comparison():
    """The mean and the soft minimum of per-phase F50s; the paired comparison's mean gain, bootstrap interval,
    exact sign-flip p and worst phase on known differences."""
    ps = PushSet((0.1,), 2, 0, 0.03)
    ob = CriticalObjective(ps, ps)
    f = np.array([[40.0, 50.0, 60.0]])
    assert f50.aggregate(f, ob)[0] == 50.0
    soft = CriticalObjective(ps, ps, aggregate="softmin", softmin_scale=5.0)
    s = f50.aggregate(f, soft)[0]
    assert 40.0 < s < 50.0
    np.testing.assert_allclose(s, -5.0 * np.log(np.mean(np.exp(-f / 5.0))), rtol=1e-12)
    r = f50.paired([10.0, 20.0, 30.0, 40.0], [12.0, 21.0, 33.0, 39.5])
    assert r["mean_gain_N"] == 1.375 and r["worst_phase_gain_N"] == -0.5
    assert r["ci_N"][0] <= 1.375 <= r["ci_N"][1]
    # sign flips of (2, 1, 3, -0.5): |sum| >= 5.5 for (+, +, +, +-) and their mirror images, 4 of the 16
    assert r["p"] == 4 / 16
    assert f50.paired(np.zeros(8), np.ones(8))["p"] == 2 / 256
