"""The study's statistics against the check values of their derivations (docs/metrics.md section 7) and
against direct computation."""
import math

import numpy as np
import pytest

from jaxbiped.study import stats


def test_wilson_check_values():
    c, lo, hi = stats.wilson(64, 64)
    assert float(lo) == pytest.approx(0.943, abs=5e-4) and float(hi) == 1.0
    c, lo, hi = stats.wilson(32, 64)
    assert (float(lo), float(hi)) == pytest.approx((0.381, 0.619), abs=5e-4) and float(c) == pytest.approx(0.5)
    c, lo, hi = stats.wilson(np.array([0, 3, 10]), np.array([0, 10, 10]))  # broadcast; n = 0 uninformative
    assert (float(c[0]), float(lo[0]), float(hi[0])) == (0.5, 0.0, 1.0)
    assert float(lo[1]) < 0.3 < float(hi[1]) and float(lo[2]) > 0.6


def test_mcnemar_exact():
    a = np.array([True] * 6 + [False] * 4)
    b = np.array([False] * 5 + [True] * 5)  # A wins 5 pairs, B wins 4... of the 10 pairs: b = 5, c = 4
    bb, cc, p = stats.mcnemar(a, b)
    assert (int(bb), int(cc)) == (5, 4)
    assert float(p) == pytest.approx(min(1.0, 2 * sum(math.comb(9, i) for i in range(5)) / 2**9))
    _, _, p = stats.mcnemar(np.ones(8, bool), np.zeros(8, bool))  # 8 discordant pairs, all one way
    assert float(p) == pytest.approx(2 * 0.5**8)
    _, _, p = stats.mcnemar(np.ones(5, bool), np.ones(5, bool))  # no discordant pair
    assert float(p) == 1.0
    cells = stats.mcnemar(np.ones((3, 8), bool), np.zeros((3, 8), bool))[2]  # per cell, pairs on the last axis
    assert cells.shape == (3,) and np.allclose(cells, 2 * 0.5**8)
    big = stats.mcnemar(np.r_[np.ones(700, bool), np.zeros(600, bool)], np.r_[np.zeros(700, bool), np.ones(600, bool)])[2]
    assert 0.0 < float(big) < 0.01  # 700 vs 600 discordant pairs (the log-space path)


def test_holm_step_down():
    p = np.array([0.01, 0.04, 0.03, 0.005])
    adj, rej = stats.holm(p, alpha=0.05)
    # sorted 0.005, 0.01, 0.03, 0.04 -> 4 x 0.005 = 0.02, 3 x 0.01 = 0.03, 2 x 0.03 = 0.06, max(0.06, 0.04) = 0.06
    np.testing.assert_allclose(adj, [0.03, 0.06, 0.06, 0.02])
    assert rej.tolist() == [True, False, False, True]
    adj, _ = stats.holm(np.array([[0.5, 0.9]]))
    assert adj.shape == (1, 2) and adj.max() <= 1.0


def test_chi2_quantiles_and_mfpt():
    assert stats.chi2_even_quantile(0.95, 2) == pytest.approx(5.9915, abs=1e-4)
    assert stats.chi2_even_quantile(0.025, 10) == pytest.approx(3.2470, abs=1e-4)
    assert stats.chi2_even_quantile(0.975, 10) == pytest.approx(20.4832, abs=1e-4)
    r = stats.mfpt([10, 20, 30, 40], [True, False, True, False])
    assert r["mfpt"] == pytest.approx(50.0) and r["falls"] == 2 and r["exposure"] == 100.0
    # 2 lambda T ~ chi^2(4): lambda in [chi2(0.025; 4), chi2(0.975; 4)] / 200
    assert r["upper"] == pytest.approx(200 / stats.chi2_even_quantile(0.025, 4))
    assert r["lower"] == pytest.approx(200 / stats.chi2_even_quantile(0.975, 4)) and r["lower"] < 50 < r["upper"]
    none = stats.mfpt([100] * 6, [False] * 6)
    assert none["mfpt"] == math.inf and none["lower"] == pytest.approx(600 / 3, rel=0.002)  # the rule of three


def test_sweep_summary_has_intervals_and_paired_tests():
    """The sweep summary (``plots.maps.summary_of``) on a synthetic result: rates with n and Wilson intervals,
    each variant against ``none`` on the same pushes, diverged runs left out of both."""
    import xarray as xr

    from jaxbiped.plots import maps

    none = np.array([1, 1, 0, 0, 1, 0, 1, 0], float)
    quintic = np.array([1, 1, 1, 1, 1, 0, 1, 1], float)  # 3 pushes survive only with quintic (one of them diverges)
    div = np.zeros((2, 8), bool)
    div[1, 7] = True  # one diverged run: out of quintic's rate and out of the pair
    ds = xr.Dataset({"success": (("comp.variant", "push.force"), np.stack([none, quintic])),
                     "diverged": (("comp.variant", "push.force"), div),
                     "min_margin_m": (("comp.variant", "push.force"), np.full((2, 8), 0.02))},
                    coords={"comp.variant": ["none", "quintic"], "push.force": np.arange(8.0)})
    text = maps.summary_of(ds)
    _, lo, hi = stats.wilson(6, 7)
    assert f"quintic: success  85.7% [{100 * float(lo):.1f}, {100 * float(hi):.1f}] (n = 7)" in text, text
    assert "none: success  50.0%" in text and "(n = 8)" in text
    p = stats.mcnemar(none[:7] > 0.5, quintic[:7] > 0.5)[2]
    assert f"quintic vs none (paired, n = 7): +28.6 points; 2 pushes survived only with quintic, 0 only with none; " \
           f"exact McNemar p = {float(p):.3g}" in text, text


def test_chi2_quantiles_for_many_falls():
    """Thousands of falls (a long MFPT study): the quantiles stay exact (the Poisson sum in log space); the
    median of chi^2(k) is close to k (1 - 2/(9k))^3 (Wilson-Hilferty)."""
    k = 6000
    assert stats.chi2_even_quantile(0.5, k) == pytest.approx(k * (1 - 2 / (9 * k)) ** 3, abs=0.05)
    r = stats.mfpt(np.full(3000, 10.0), np.ones(3000, bool))
    assert r["lower"] < 10.0 < r["upper"] and r["upper"] / r["lower"] < 1.2
