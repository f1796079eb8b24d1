"""Statistics of a robustness study, numpy only (docs/metrics.md section 7): a success rate with its Wilson
score interval, the exact McNemar test of a paired comparison, Holm's correction across cells, and the mean
first-passage time (MFPT) of walks under random pushes with right-censoring.

Every function takes counts or per-run arrays and works on any number of cells at once (numpy broadcasting).
"""
from __future__ import annotations

import math

import numpy as np

Z95 = 1.959963984540054  # the standard normal's 97.5 % quantile


def wilson(k, n, z=Z95):
    """(centre, lower, upper) of the Wilson score interval for k successes in n trials (arrays broadcast):
    centre (k + z^2/2) / (n + z^2), half-width z sqrt(k (n - k) / n + z^2 / 4) / (n + z^2). n = 0 gives the
    uninformative (0.5, 0, 1)."""
    k, n = np.asarray(k, float), np.asarray(n, float)
    z2 = z * z
    safe = np.where(n > 0, n, 1.0)
    centre = (k + 0.5 * z2) / (safe + z2)
    half = z * np.sqrt(np.maximum(k * (safe - k) / safe, 0.0) + 0.25 * z2) / (safe + z2)
    empty = n <= 0
    return (np.where(empty, 0.5, centre), np.where(empty, 0.0, np.maximum(centre - half, 0.0)),
            np.where(empty, 1.0, np.minimum(centre + half, 1.0)))


def cell_counts(success, diverged, axis=-1):
    """Per cell: (successes k, runs n that did not diverge) over ``axis`` (the ensemble's members) of the
    per-run bool arrays; a diverged run is neither a success nor a failure, so it leaves n."""
    valid = ~np.asarray(diverged, bool)
    return np.sum(np.asarray(success, bool) & valid, axis=axis), np.sum(valid, axis=axis)


def _binom_cdf_half(k, n):
    """P(X <= k) for X ~ Binomial(n, 1/2), exact (integers; k, n >= 0)."""
    return math.fsum(math.comb(n, i) for i in range(k + 1)) / 2.0**n if n < 1000 else \
        float(np.exp(np.logaddexp.reduce([_log_comb(n, i) for i in range(k + 1)]) - n * math.log(2.0)))


def _log_comb(n, i):
    return math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1)


def mcnemar(a_ok, b_ok, axis=-1):
    """Exact McNemar test of paired outcomes (bool arrays, the same runs under variants A and B, pairs along
    ``axis``): (b, c, p) with b = pairs where A succeeds and B fails, c = the reverse, and the two-sided
    p = min(1, 2 BinomCDF(min(b, c); b + c, 1/2)); no discordant pair gives p = 1."""
    a_ok, b_ok = np.asarray(a_ok, bool), np.asarray(b_ok, bool)
    b = np.sum(a_ok & ~b_ok, axis=axis)
    c = np.sum(~a_ok & b_ok, axis=axis)
    p = np.vectorize(lambda bb, cc: 1.0 if bb + cc == 0 else min(1.0, 2.0 * _binom_cdf_half(int(min(bb, cc)),
                                                                                              int(bb + cc))),
                     otypes=[float])(b, c)
    return b, c, p


def holm(p, alpha=0.05):
    """Holm's step-down correction of the p-values ``p`` (any shape, one family): (adjusted p-values, reject
    at level alpha). Sorted p_(1) <= ... <= p_(K), the adjusted p_(i) = max over j <= i of min(1, (K - j + 1)
    p_(j)); a hypothesis is rejected iff its adjusted p <= alpha (the same as rejecting while
    p_(i) <= alpha / (K - i + 1) and stopping at the first failure)."""
    p = np.asarray(p, float)
    flat = p.ravel()
    order = np.argsort(flat, kind="stable")
    K = flat.size
    adj_sorted = np.maximum.accumulate(np.minimum(1.0, (K - np.arange(K)) * flat[order]))
    adj = np.empty(K)
    adj[order] = adj_sorted
    adj = adj.reshape(p.shape)
    return adj, adj <= alpha


def _chi2_even_cdf(x, dof):
    """P(chi^2(dof) <= x) for even dof = 2D: P(Poisson(x / 2) >= D), the Poisson terms summed in log space
    (exact for any D: a direct sum underflows once x / 2 > ~700)."""
    D = dof // 2
    lam = 0.5 * x
    if lam <= 0.0:
        return 0.0
    i = np.arange(D, dtype=float)
    log_terms = -lam + i * math.log(lam) - np.array([math.lgamma(k + 1.0) for k in i])
    below = float(np.exp(np.logaddexp.reduce(log_terms)))  # P(Poisson(lam) < D)
    return max(0.0, 1.0 - below)


def chi2_even_quantile(q, dof):
    """The q-quantile of chi^2(dof) for even dof >= 2, by bisection on the exact CDF."""
    lo, hi = 0.0, max(10.0, 4.0 * dof)
    while _chi2_even_cdf(hi, dof) < q:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _chi2_even_cdf(mid, dof) < q else (lo, mid)
    return 0.5 * (lo + hi)


def mfpt(steps, fell, level=0.95):
    """Mean first-passage time [steps] of walks under random pushes (Byl & Tedrake, IJRR 2009), each walk
    right-censored at its horizon. steps: (N,) steps walked until the fall or the horizon; fell: (N,) bool.
    Returns dict(mfpt, lower, upper, falls, exposure) from the exponential MLE: rate D / sum(steps), the
    interval from 2 rate sum(steps) ~ chi^2(2D) (docs/metrics.md section 7). No fall: mfpt = inf and lower = sum(steps) / 3 at 95 % (the
    rule of three), upper = inf."""
    steps, fell = np.asarray(steps, float), np.asarray(fell, bool)
    exposure, D = float(np.sum(steps)), int(np.sum(fell))
    a = 1.0 - level
    if D == 0:
        return dict(mfpt=math.inf, lower=-exposure / math.log(a), upper=math.inf, falls=0, exposure=exposure)
    lam_lo = chi2_even_quantile(0.5 * a, 2 * D) / (2.0 * exposure)
    lam_hi = chi2_even_quantile(1.0 - 0.5 * a, 2 * D) / (2.0 * exposure)
    return dict(mfpt=exposure / D, lower=1.0 / lam_hi, upper=1.0 / lam_lo, falls=D, exposure=exposure)


def kaplan_meier(times, fell):
    """Kaplan-Meier survival curve of right-censored times: times (N,) until the fall or the censoring, fell
    (N,) bool. Returns (t, S, lower, upper): the distinct fall times and the survival just after each (S(t) =
    prod over fall times t_j <= t of 1 - d_j / n_j, n_j at risk), with Greenwood's 95 % band on the log-log
    scale (inside [0, 1]); t starts at 0 with S = 1."""
    times, fell = np.asarray(times, float), np.asarray(fell, bool)
    t_f = np.unique(times[fell])
    S, var_sum, out = 1.0, 0.0, [(0.0, 1.0, 1.0, 1.0)]
    for t in t_f:
        n = int(np.sum(times >= t))
        d = int(np.sum((times == t) & fell))
        S *= 1.0 - d / n
        var_sum += d / (n * (n - d)) if n > d else math.inf
        if 0.0 < S < 1.0 and math.isfinite(var_sum):
            se = math.sqrt(var_sum) / abs(math.log(S))
            lo, hi = S ** math.exp(Z95 * se), S ** math.exp(-Z95 * se)
        else:
            lo, hi = (0.0, 1.0) if S <= 0.0 else (S, S)
        out.append((float(t), S, lo, hi))
    return tuple(np.array(c) for c in zip(*out))
