"""Stability maps from saved sweep results (reads the Zarr store only; never simulates).

* ``success`` heatmap over two axes: per cell the success rate of the ensemble's members (and of any other
  axes), with the 50 % contour of the rate and a dot on every cell whose Wilson 95 % interval contains 50 %
  (the data cannot tell survival from fall there), small multiples over a third axis (e.g. compensator
  variant), single/double-support bands shaded when an axis is ``push.phase``; diverged runs drawn as hatched
  cells, never as survivors or falls;
* the same for the minimum ZMP margin;
* "largest survivable push vs phase": per variant, the largest push force at which the success fraction is
  still >= 50 %, at each phase.
"""
from __future__ import annotations

import textwrap

from pathlib import Path
from typing import NamedTuple

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxbiped.errors import SpecError  # noqa: E402
from jaxbiped.study import compare, stats  # noqa: E402
from jaxbiped.study.store import open_results  # noqa: E402

TS_RATIO = 0.8  # Ts / T of the default gait (params.default_gait; tested): the support bands of the figures
LABELS = {"push.force": "push force [N]", "push.phase": "push phase in the gait cycle",
          "push.start": "push start [s]", "push.duration": "push duration [s]", "comp.variant": "compensator",
          "comp.d0": "d0 [m]", "comp.amax": "amax [m/s^2]"}


def label(name):
    return LABELS.get(name, name)


def phase_bands(ax, gp_ratio, horizontal):
    """Shade the double-support parts of the cycle: phase in [Ts/2T, 1/2) and [1/2 + Ts/2T, 1)."""
    for a, b in ((gp_ratio / 2, 0.5), (0.5 + gp_ratio / 2, 1.0)):
        (ax.axvspan if horizontal else ax.axhspan)(a, b, color="k", alpha=0.08, lw=0)


def cell_edges(v):
    """Axis limits that show the outer cells of a pcolormesh with 'nearest' shading in full."""
    if len(v) < 2:
        return v[0] - 0.5, v[0] + 0.5
    return v[0] - 0.5 * (v[1] - v[0]), v[-1] + 0.5 * (v[-1] - v[-2])


def _dims(ds, x, y, facet):
    dims = [d for d in ds["success"].dims if d != "member"]
    if x is None or y is None:
        num = [d for d in dims if ds[d].dtype.kind in "fi"]
        if len(num) < 2:
            raise ValueError(f"need two numeric axes for a map, the sweep has {dims}")
        y = y or ("push.force" if "push.force" in num else num[0])
        x = x or ("push.phase" if "push.phase" in num and y != "push.phase" else [d for d in num if d != y][0])
    for name, d in (("--x", x), ("--y", y)):
        if d not in dims:
            raise ValueError(f"{name} {d!r} is not an axis of the sweep (axes: {', '.join(dims)})")
    if facet is None:
        rest = [d for d in dims if d not in (x, y)]
        facet = rest[0] if rest else None
    elif facet not in dims:
        raise ValueError(f"--facet {facet!r} is not an axis of the sweep (axes: {', '.join(dims)})")
    return x, y, facet


def reduce(ds, var, keep):
    """Mean of ``var`` over every dim not in ``keep`` (diverged runs excluded from the mean)."""
    da = ds[var].where(~ds["diverged"])
    other = [d for d in da.dims if d not in keep]
    return da.mean(other, skipna=True).transpose(*keep)


class _Map(NamedTuple):
    """What every figure of one store shares: the axes, the facets and the reduced variables."""
    x: str
    y: str
    facet: str | None
    facets: list
    xs: np.ndarray
    ys: np.ndarray
    div: object  # diverged fraction per cell (xarray)
    ambiguous: object  # per cell: its success rate's Wilson 95 % interval contains 0.5 (xarray)
    n_cell: tuple  # (fewest, most) valid runs in a cell
    n_runs: int
    ts_ratio: float
    out_dir: Path

    def cell(self, var, f):
        return var.sel({self.facet: f}).values if self.facet else var.values


MAPS = ("stability_map", "margin_map", "survivable_push")  # what plot_maps draws


def plot_maps(path, out_dir=None, x=None, y=None, facet=None, ts_ratio=TS_RATIO, only=MAPS, pool=None):
    """Write ``stability_map.{png,pdf}``, ``margin_map.png`` and ``survivable_push.png`` next to the store
    (or in ``out_dir``); only: the subset of ``MAPS`` to draw. ts_ratio: Ts/T of the gait, for the support
    bands. pool: a process pool (``concurrent.futures``, spawn context) that draws the margin map and the
    survivable push while this process draws the stability map (drawing is single-threaded). Returns the
    written paths."""
    if pool is not None and "stability_map" in only and len(only) > 1:
        rest = pool.submit(plot_maps, path, out_dir, x, y, facet, ts_ratio, tuple(m for m in only
                                                                                 if m != "stability_map"))
        try:
            written = plot_maps(path, out_dir, x, y, facet, ts_ratio, ("stability_map",))
        finally:
            more = rest.result()
        return written + more
    ds = open_results(path)
    x, y, facet = _dims(ds, x, y, facet)
    out_dir = Path(out_dir) if out_dir is not None else Path(path).parent
    out_dir.mkdir(parents=True, exist_ok=True)
    keep = (facet, y, x) if facet else (y, x)
    other = [d for d in ds["diverged"].dims if d not in keep]
    div = ds["diverged"].astype(float).mean(other).transpose(*keep)
    valid = ~ds["diverged"].astype(bool)
    k = ((ds["success"] > 0.5) & valid).sum(other).transpose(*keep)
    n = valid.sum(other).transpose(*keep)
    _, lo, hi = stats.wilson(k.values, n.values)
    ambiguous = k.copy(data=(lo <= 0.5) & (0.5 <= hi) & (n.values > 0))
    m = _Map(x, y, facet, list(ds[facet].values) if facet else [None], ds[x].values.astype(float),
             ds[y].values.astype(float), div, ambiguous, (int(n.values.min()), int(n.values.max())),
             int(np.prod(ds["success"].shape)), ts_ratio, out_dir)
    succ = reduce(ds, "success", keep)
    marg = reduce(ds, "min_margin_m", keep)
    n_txt = f"n = {m.n_cell[0]}" if m.n_cell[0] == m.n_cell[1] else f"n = {m.n_cell[0]}-{m.n_cell[1]}"
    written = []
    if "stability_map" in only:
        written += _heatmap(m, succ, "stability_map", f"success rate per cell ({n_txt}; black: 50% contour; dot: "
                            "95% Wilson interval contains 50%)", "RdYlGn", 0.0, 1.0, "success rate", contour50=True,
                            pdf=True, dots=True)
    if "margin_map" in only:
        v = marg.values
        lim = float(np.nanmax(np.abs(v[np.isfinite(v)]))) if np.isfinite(v).any() else 0.1
        written += _heatmap(m, marg * 100.0, "margin_map", "min ZMP margin in single support [cm]", "RdBu",
                            -lim * 100, lim * 100, "min ZMP margin [cm]")
    if "survivable_push" in only:
        written.append(_survivable(m, succ))
    return written


def _heatmap(m: _Map, var, fname, title, cmap, vmin, vmax, cbar, contour50=False, pdf=False, dots=False):
    """One map per facet of ``var`` (y, x), diverged cells hatched, double support shaded; ``dots``: a dot on
    every cell whose success interval contains 50 %."""
    n = len(m.facets)
    cols = n if n <= 4 else (n + 1) // 2  # more than 4 facets: two rows
    rows = (n + cols - 1) // cols
    fig, axs = plt.subplots(rows, cols, figsize=(3.6 * cols + 1.2, 3.8 * rows), sharey=True, sharex=True,
                            squeeze=False, constrained_layout=True)
    for ax in axs.ravel()[n:]:
        ax.set_visible(False)
    im = None
    for k, f in enumerate(m.facets):
        ax = axs[k // cols, k % cols]
        v, dv = m.cell(var, f), m.cell(m.div, f)
        im = ax.pcolormesh(m.xs, m.ys, v, cmap=cmap, vmin=vmin, vmax=vmax, shading="nearest")
        if contour50 and np.nanmin(v) < 0.5 < np.nanmax(v) and len(m.xs) > 1 and len(m.ys) > 1:
            ax.contour(m.xs, m.ys, v, levels=[0.5], colors="k", linewidths=1.5)
        if (dv > 0).any():
            ax.contourf(m.xs, m.ys, dv > 0, levels=[0.5, 1.5], hatches=["xxx"], colors="none")
        if dots:
            iy, ix = np.nonzero(m.cell(m.ambiguous, f))
            ax.plot(m.xs[ix], m.ys[iy], ls="none", marker="o", ms=2.6, color="k", mec="w", mew=0.4)
        if m.x == "push.phase":
            phase_bands(ax, m.ts_ratio, True)
        if m.y == "push.phase":
            phase_bands(ax, m.ts_ratio, False)
        ax.set_xlim(*cell_edges(m.xs))
        ax.set_ylim(*cell_edges(m.ys))
        if k // cols == rows - 1 or k + cols >= n:
            ax.set_xlabel(label(m.x))
        if k % cols == 0:
            ax.set_ylabel(label(m.y))
        ax.set_title(f"{label(m.facet)} = {f}" if m.facet else "", fontsize=10)
    fig.colorbar(im, ax=axs.ravel().tolist(), label=cbar, shrink=0.9)
    # wrapped to the figure's width (about 9 characters per inch at this size): narrow maps keep the whole title
    width = int(9 * fig.get_size_inches()[0])
    fig.suptitle(textwrap.fill(f"{title}  ({m.n_runs} walks; shaded: double support; hatched: diverged)", width),
                 fontsize=10)
    return _save(fig, [m.out_dir / f"{fname}.{ext}" for ext in (("png", "pdf") if pdf else ("png",))])


def _save(fig, paths):
    """Save ``fig`` to each path and close it. The constrained layout is computed once (a draw without
    rendering) and then frozen, so that each format is drawn once, not laid out and drawn again."""
    fig.draw_without_rendering()
    fig.set_layout_engine("none")
    for p in paths:
        fig.savefig(p, dpi=110)
    plt.close(fig)
    return list(paths)


def _survivable(m: _Map, succ):
    """``survivable_push.png``: per facet, the largest y with success >= 50 % at it and at every smaller y,
    against x."""
    fig, ax = plt.subplots(figsize=(7, 3.8), constrained_layout=True)
    for k, f in enumerate(m.facets):
        ok = m.cell(succ, f) >= 0.5  # (y, x)
        best = np.full(len(m.xs), np.nan)
        for j in range(len(m.xs)):
            # the largest y below which every value survives (a push that survives but whose smaller pushes
            # fall is not "survivable" in a robust sense)
            col = ok[:, j]
            n = np.argmin(col) if not col.all() else len(col)
            best[j] = m.ys[n - 1] if n > 0 else np.nan
        ax.plot(m.xs, best, marker="os^vD*"[k % 6], ls=["-", "--", ":", "-."][k % 4], ms=4 + (len(m.facets) - k),
                mfc="none", lw=1.5, label=str(f) if f is not None else None)
    if m.x == "push.phase":
        phase_bands(ax, m.ts_ratio, True)
    ax.set_xlabel(label(m.x))
    ax.set_ylabel(f"largest survivable {label(m.y)}")
    ax.set_title(f"largest {label(m.y)} with success >= 50% (and at all smaller values)", fontsize=10)
    if m.facet:
        ax.legend(title=label(m.facet), fontsize=8)
    p, = _save(fig, [m.out_dir / "survivable_push.png"])
    return p


def summary(path):
    """The CLI's summary of a finished sweep (``summary_of`` its dataset)."""
    return summary_of(open_results(path))


def _setting_effects(ds, comp_dims):
    """Per compensator-setting axis (comp.d0, comp.order, ...): each value's success rate pooled over every
    other axis, with its n and Wilson interval, and each value against the axis's first value on the same
    pushes (paired, exact McNemar; ``study.compare``)."""
    lines = []
    for d in comp_dims:
        vals = [str(v) for v in ds[d].values]
        paired = True
        try:
            compare.check_paired(ds, d)
        except SpecError:
            paired = False
        lines.append(f"  by {d} (pooled over the other axes{'' if paired else '; not paired'}):")
        for v in vals:
            sub = ds.sel({d: ds[d].values[vals.index(v)]})
            k, n = stats.cell_counts(np.asarray(sub["success"].values) > 0.5, sub["diverged"].values, axis=None)
            _, lo, hi = stats.wilson(k, n)
            line = f"    {d} = {v}: success {100 * k / max(n, 1):5.1f}% [{100 * float(lo):.1f}, {100 * float(hi):.1f}] (n = {n})"
            if paired and v != vals[0]:
                o = compare.compare(ds, d, vals[0], v, keep=()).overall
                line += (f"; vs {vals[0]}: {100 * o['diff']:+.1f} points ({o['b_only']} / {o['a_only']} "
                         f"discordant), p = {o['p']:.3g}")
            lines.append(line)
    return lines


def summary_of(ds, reference="none"):
    """Per compensator variant: the success rate among the runs that did not diverge, with its n and Wilson
    95 % interval, the survivors' mean minimum margin and the diverged count; and, where the sweep has the
    ``reference`` variant, each other variant against it on the same pushes (paired): the difference of
    success, the discordant pairs and the exact McNemar p-value (runs where either diverged left out).
    Without a variant axis: per compensator-setting axis, each value's pooled rate and its paired comparison
    with the axis's first value."""
    dims = [d for d in ds["success"].dims if d != "member"]
    facet = "comp.variant" if "comp.variant" in dims else None
    lines = [f"{int(np.prod(ds['success'].shape))} walks; axes: "
             + ", ".join(f"{d} ({ds.sizes[d]})" for d in ds['success'].dims)]
    groups = list(ds[facet].values) if facet else [None]
    for g in groups:
        sub = ds.sel({facet: g}) if facet else ds
        ok = ~np.asarray(sub["diverged"].values, bool)
        succ = np.asarray(sub["success"].values) > 0.5
        k, n = int(np.sum(succ & ok)), int(np.sum(ok))
        _, lo, hi = stats.wilson(k, n)
        mm = float(sub["min_margin_m"].where(sub["success"] > 0).mean())
        lines.append(f"  {g if g is not None else 'all'}: success {100 * k / max(n, 1):5.1f}% "
                     f"[{100 * float(lo):.1f}, {100 * float(hi):.1f}] (n = {n}), mean min margin of survivors "
                     f"{100 * mm:5.2f} cm, diverged {int(np.sum(~ok))}")
    if facet is None:
        lines += _setting_effects(ds, [d for d in dims if d.startswith("comp.")])
    if facet and reference in groups and len(groups) > 1:
        try:
            compare.check_paired(ds, facet)
        except SpecError as e:
            lines.append(f"  (no paired comparison: {e})")
            return "\n".join(lines)
        for g in groups:
            if g == reference:
                continue
            o = compare.compare(ds, facet, reference, g, keep=()).overall
            lines.append(f"  {g} vs {reference} (paired, n = {o['n_pairs']}): {100 * o['diff']:+.1f} points; "
                         f"{o['b_only']} pushes survived only with {g}, {o['a_only']} only with {reference}; "
                         f"exact McNemar p = {o['p']:.3g}")
    return "\n".join(lines)
