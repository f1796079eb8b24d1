"""Paired comparison of two values of one axis of a finished sweep (``jaxbiped compare``; numpy and xarray
only, no JAX). docs/metrics.md section 7 has the statistics.

The runs of value ``a`` and value ``b`` of ``axis`` at the same cell and member met the same push (the
ensemble's draws are shared across the axis: ``[ensemble] paired``), so each such pair is one paired
observation. Per cell (the grid over the kept dims, every other dim and the members pooled as pairs):

* the paired difference of success, rate(b) - rate(a), over the pairs where neither run diverged;
* the discordant pairs: ``a_only`` (a survives, b falls) and ``b_only`` (the reverse);
* the exact McNemar p-value on them, and Holm's correction across the cells that have a discordant pair (a
  cell without one carries no evidence either way and is not a test).

And the same over every pair of the sweep (``overall``).
"""
from __future__ import annotations

import json
from typing import NamedTuple

import numpy as np

from jaxbiped.errors import SpecError
from jaxbiped.study import stats


class Comparison(NamedTuple):
    """The paired comparison of ``b`` against ``a`` along ``axis``; per-cell arrays have the shape of
    ``cells`` (the kept dims, in order), with coordinates ``coords``."""

    axis: str
    a: str
    b: str
    cells: tuple  # kept dim names
    coords: dict  # {dim: (size,) values}
    n_pairs: np.ndarray  # pairs where neither run diverged
    rate_a: np.ndarray
    rate_b: np.ndarray
    diff: np.ndarray  # rate_b - rate_a (NaN where n_pairs = 0)
    a_only: np.ndarray  # pairs where a succeeds and b fails
    b_only: np.ndarray
    p: np.ndarray  # exact McNemar, per cell
    p_holm: np.ndarray  # Holm-adjusted across the tested cells (NaN where not tested)
    significant: np.ndarray  # p_holm <= alpha
    alpha: float
    overall: dict  # n_pairs, rate_a, rate_b, diff, a_only, b_only, p


def _value(ds, axis, v, name):
    vals = [str(x) for x in np.asarray(ds[axis].values)]
    if v in vals:
        return ds[axis].values[vals.index(v)]
    try:  # a numeric axis given as text: the value it names
        f = float(v)
        num = np.asarray(ds[axis].values, float)
        hit = np.nonzero(np.isclose(num, f, rtol=1e-9, atol=1e-12))[0]
        if hit.size:
            return ds[axis].values[hit[0]]
    except ValueError:
        pass
    raise SpecError(f"--{name} {v!r} is not a value of {axis} (values: {', '.join(vals)})")


def check_paired(ds, axis):
    """SpecError unless the runs along ``axis`` met the same draws: the axis is one of the store's paired
    axes, or the sweep has no draws at all (then every run at a cell is the same push)."""
    jitter = [v for v in ds.data_vars if str(v).startswith("jitter_")]
    paired = json.loads(ds.attrs.get("paired_axes", "[]"))
    if jitter and axis not in paired:
        why = ("its own values are jittered" if f"jitter_{axis}" in ds.data_vars else
               "add it to [ensemble] paired to share them")
        raise SpecError(f"--axis {axis!r}: the ensemble's draws differ along it (paired axes: "
                        f"{', '.join(paired) or 'none'}), so its runs are not paired ({why})")


def compare(ds, axis, a, b, keep=None, alpha=0.05):
    """The paired comparison (``Comparison``) of value ``b`` against ``a`` of ``axis`` in the sweep dataset
    ``ds``. keep: the dims that define a cell (default every dim but ``axis`` and ``member``)."""
    dims = [d for d in ds["success"].dims if d != "member"]
    if axis not in dims:
        raise SpecError(f"--axis {axis!r} is not an axis of the sweep (axes: {', '.join(dims)})")
    va, vb = _value(ds, axis, a, "a"), _value(ds, axis, b, "b")
    if str(va) == str(vb):
        raise SpecError(f"--a and --b are the same value {a!r}")
    check_paired(ds, axis)
    rest = [d for d in dims if d != axis]
    keep = tuple(rest if keep is None else keep)
    for d in keep:
        if d not in rest:
            raise SpecError(f"{d!r} is not an axis to keep (axes other than {axis}: {', '.join(rest) or 'none'})")
    pooled = [d for d in ds["success"].dims if d not in keep and d != axis]
    A, B = ds.sel({axis: va}), ds.sel({axis: vb})

    def per_cell(da):  # (cells..., pooled) bool
        x = da.transpose(*keep, *pooled).values
        return x.reshape(x.shape[:len(keep)] + (-1,))

    both = ~(per_cell(A["diverged"]).astype(bool) | per_cell(B["diverged"]).astype(bool))
    sa = (per_cell(A["success"]) > 0.5) & both
    sb = (per_cell(B["success"]) > 0.5) & both
    n = both.sum(-1)
    a_only, b_only = (sa & ~sb).sum(-1), (~sa & sb).sum(-1)
    safe = np.maximum(n, 1)
    ra, rb = np.where(n > 0, sa.sum(-1) / safe, np.nan), np.where(n > 0, sb.sum(-1) / safe, np.nan)
    _, _, p = stats.mcnemar(sa, sb, axis=-1)
    p = np.asarray(p, float)
    tested = (a_only + b_only) > 0
    p_holm = np.full(p.shape, np.nan)
    if tested.any():
        p_holm[tested] = stats.holm(p[tested], alpha)[0]
    sig = np.where(tested, np.nan_to_num(p_holm, nan=1.0) <= alpha, False)
    N = int(both.sum())
    ao, bo, po = stats.mcnemar(sa.ravel(), sb.ravel())
    overall = dict(n_pairs=N, rate_a=float(sa.sum() / max(N, 1)), rate_b=float(sb.sum() / max(N, 1)),
                   diff=float((sb.sum() - sa.sum()) / max(N, 1)), a_only=int(ao), b_only=int(bo), p=float(po))
    coords = {d: np.asarray(ds[d].values) for d in keep}
    return Comparison(axis, str(va), str(vb), keep, coords, n, ra, rb, rb - ra, a_only, b_only, p, p_holm, sig,
                      alpha, overall)


def table(c: Comparison, all_cells=False):
    """The comparison as text: one row per cell with a discordant pair (every cell with ``all_cells``), then
    the overall line."""
    o = c.overall
    head = [f"paired comparison along {c.axis}: b = {c.b} against a = {c.a}; per cell: pairs n, success of a "
            f"and b, the difference b - a, the discordant pairs, exact McNemar p and Holm-adjusted p across the "
            f"{int(np.sum((c.a_only + c.b_only) > 0))} cells with a discordant pair (* = significant at "
            f"{c.alpha:g})"]
    cols = list(c.cells) + ["n", f"{c.a} %", f"{c.b} %", "b-a pts", "a only", "b only", "p", "p Holm", ""]
    rows = []
    for idx in np.ndindex(c.n_pairs.shape):
        if not all_cells and c.a_only[idx] + c.b_only[idx] == 0:
            continue
        rows.append([f"{c.coords[d][i]:.3g}" if np.asarray(c.coords[d]).dtype.kind in "fi" else str(c.coords[d][i])
                     for d, i in zip(c.cells, idx)]
                    + [str(int(c.n_pairs[idx])), f"{100 * c.rate_a[idx]:.1f}", f"{100 * c.rate_b[idx]:.1f}",
                       f"{100 * c.diff[idx]:+.1f}", str(int(c.a_only[idx])), str(int(c.b_only[idx])),
                       f"{c.p[idx]:.3g}", "-" if np.isnan(c.p_holm[idx]) else f"{c.p_holm[idx]:.3g}",
                       "*" if c.significant[idx] else ""])
    widths = [max(len(x) for x in [h] + [r[j] for r in rows]) for j, h in enumerate(cols)]
    fmt = lambda r: "  ".join(x.rjust(w) for x, w in zip(r, widths)).rstrip()  # noqa: E731
    n_cells = int(np.prod(c.n_pairs.shape))
    lines = head + [fmt(cols)] + [fmt(r) for r in rows]
    if not all_cells:
        lines.append(f"({n_cells - len(rows)} of {n_cells} cells have no discordant pair and are not listed)")
    lines.append(f"overall (n = {o['n_pairs']} pairs): {c.a} {100 * o['rate_a']:.1f}%, {c.b} {100 * o['rate_b']:.1f}%"
                 f", {100 * o['diff']:+.1f} points; {o['b_only']} pushes survived only with {c.b}, {o['a_only']} "
                 f"only with {c.a}; exact McNemar p = {o['p']:.3g}; {int(np.sum(c.significant))} of {n_cells} "
                 f"cells significant after Holm")
    return "\n".join(lines)


def to_json(c: Comparison):
    """The comparison as JSON-ready records (one per cell) and the overall result."""
    cells = []
    for idx in np.ndindex(c.n_pairs.shape):
        rec = {d: (float(c.coords[d][i]) if np.asarray(c.coords[d]).dtype.kind in "fi" else str(c.coords[d][i]))
               for d, i in zip(c.cells, idx)}
        nan = lambda x: None if not np.isfinite(x) else float(x)  # noqa: E731
        rec.update(n_pairs=int(c.n_pairs[idx]), rate_a=nan(c.rate_a[idx]), rate_b=nan(c.rate_b[idx]),
                   diff=nan(c.diff[idx]), a_only=int(c.a_only[idx]), b_only=int(c.b_only[idx]),
                   p=float(c.p[idx]), p_holm=nan(c.p_holm[idx]), significant=bool(c.significant[idx]))
        cells.append(rec)
    return dict(axis=c.axis, a=c.a, b=c.b, alpha=c.alpha, overall=c.overall, cells=cells)
