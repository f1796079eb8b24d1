"""Stability maps from saved sweep results (reads the Zarr store only; never simulates).

* ``success`` heatmap over two axes (mean over the ensemble and any other axes), with the 50% contour, small
  multiples over a third axis (e.g. compensator variant), single/double-support bands shaded when an axis is
  ``push.phase``; diverged runs drawn as hatched cells, never as survivors or falls;
* the same for the minimum ZMP margin;
* "largest survivable push vs phase": per variant, the largest push force at which the success fraction is
  still >= 50 %, at each phase.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

LABELS = {"push.force": "push force [N]", "push.phase": "push phase in the gait cycle",
          "push.start": "push start [s]", "push.duration": "push duration [s]", "comp.variant": "compensator",
          "comp.d0": "d0 [m]", "comp.amax": "amax [m/s^2]"}


def _label(name):
    return LABELS.get(name, name)


def _phase_bands(ax, gp_ratio, horizontal):
    """Shade the double-support parts of the cycle: phase in [Ts/2T, 1/2) and [1/2 + Ts/2T, 1)."""
    for a, b in ((gp_ratio / 2, 0.5), (0.5 + gp_ratio / 2, 1.0)):
        (ax.axvspan if horizontal else ax.axhspan)(a, b, color="k", alpha=0.08, lw=0)


def _edges(v):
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


def plot_maps(path, out_dir=None, x=None, y=None, facet=None, ts_ratio=0.8):
    """Write ``stability_map.{png,pdf}``, ``margin_map.png`` and ``survivable_push.png`` next to the store
    (or in ``out_dir``). ts_ratio: Ts/T of the gait, for the support bands. Returns the written paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxbiped import sweep

    ds = sweep.open_results(path)
    x, y, facet = _dims(ds, x, y, facet)
    out_dir = Path(out_dir) if out_dir is not None else Path(path).parent
    out_dir.mkdir(parents=True, exist_ok=True)
    facets = list(ds[facet].values) if facet else [None]
    keep = (facet, y, x) if facet else (y, x)
    succ = reduce(ds, "success", keep)
    marg = reduce(ds, "min_margin_m", keep)
    div = ds["diverged"].astype(float).mean([d for d in ds["diverged"].dims if d not in keep]).transpose(*keep)
    n_runs = int(np.prod(ds["success"].shape))
    xs, ys = ds[x].values.astype(float), ds[y].values.astype(float)
    written = []

    def heat(var, fname, title, cmap, vmin, vmax, cbar, contour50):
        fig, axs = plt.subplots(1, len(facets), figsize=(3.6 * len(facets) + 1.2, 3.8), sharey=True,
                                squeeze=False, constrained_layout=True)
        im = None
        for k, f in enumerate(facets):
            ax = axs[0, k]
            v = var.sel({facet: f}).values if facet else var.values
            dv = div.sel({facet: f}).values if facet else div.values
            im = ax.pcolormesh(xs, ys, v, cmap=cmap, vmin=vmin, vmax=vmax, shading="nearest")
            if contour50 and np.nanmin(v) < 0.5 < np.nanmax(v) and len(xs) > 1 and len(ys) > 1:
                ax.contour(xs, ys, v, levels=[0.5], colors="k", linewidths=1.5)
            if (dv > 0).any():
                ax.contourf(xs, ys, dv > 0, levels=[0.5, 1.5], hatches=["xxx"], colors="none")
            if x == "push.phase":
                _phase_bands(ax, ts_ratio, True)
            if y == "push.phase":
                _phase_bands(ax, ts_ratio, False)
            ax.set_xlim(*_edges(xs))
            ax.set_ylim(*_edges(ys))
            ax.set_xlabel(_label(x))
            if k == 0:
                ax.set_ylabel(_label(y))
            ax.set_title(f"{_label(facet)} = {f}" if facet else "", fontsize=10)
        fig.colorbar(im, ax=axs[0, :].tolist(), label=cbar, shrink=0.9)
        fig.suptitle(f"{title}  ({n_runs} walks; shaded: double support; hatched: diverged)", fontsize=10)
        for ext in ("png", "pdf") if fname == "stability_map" else ("png",):
            p = out_dir / f"{fname}.{ext}"
            fig.savefig(p, dpi=110)
            written.append(p)
        plt.close(fig)

    heat(succ, "stability_map", "success fraction (black: 50% contour)", "RdYlGn", 0.0, 1.0, "success fraction",
         True)
    m = marg.values
    lim = float(np.nanmax(np.abs(m[np.isfinite(m)]))) if np.isfinite(m).any() else 0.1
    heat(marg * 100.0, "margin_map", "min ZMP margin in single support [cm]", "RdBu", -lim * 100, lim * 100,
         "min ZMP margin [cm]", False)

    # largest survivable push vs the other axis (x), per facet
    fig, ax = plt.subplots(figsize=(7, 3.8), constrained_layout=True)
    for f in facets:
        v = succ.sel({facet: f}).values if facet else succ.values  # (y, x)
        ok = v >= 0.5
        best = np.full(len(xs), np.nan)
        for j in range(len(xs)):
            # the largest y below which every value survives (a push that survives but whose smaller pushes
            # fall is not "survivable" in a robust sense)
            col = ok[:, j]
            k = np.argmin(col) if not col.all() else len(col)
            best[j] = ys[k - 1] if k > 0 else np.nan
        k = facets.index(f)
        ax.plot(xs, best, marker="os^vD*"[k % 6], ls=["-", "--", ":", "-."][k % 4], ms=4 + (len(facets) - k),
                mfc="none", lw=1.5, label=str(f) if f is not None else None)
    if x == "push.phase":
        _phase_bands(ax, ts_ratio, True)
    ax.set_xlabel(_label(x))
    ax.set_ylabel(f"largest survivable {_label(y)}")
    ax.set_title(f"largest {_label(y)} with success >= 50% (and at all smaller values)", fontsize=10)
    if facet:
        ax.legend(title=_label(facet), fontsize=8)
    p = out_dir / "survivable_push.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    written.append(p)
    return written


def summary(path):
    """Per-facet numbers for the CLI: success fraction, mean min margin, diverged count."""
    from jaxbiped import sweep

    ds = sweep.open_results(path)
    dims = [d for d in ds["success"].dims if d != "member"]
    facet = "comp.variant" if "comp.variant" in dims else None
    lines = [f"{int(np.prod(ds['success'].shape))} walks; axes: "
             + ", ".join(f"{d} ({ds.sizes[d]})" for d in ds['success'].dims)]
    groups = list(ds[facet].values) if facet else [None]
    for g in groups:
        sub = ds.sel({facet: g}) if facet else ds
        s = float(sub["success"].where(~sub["diverged"]).mean())
        mm = float(sub["min_margin_m"].where(sub["success"] > 0).mean())
        nd = int(sub["diverged"].sum())
        lines.append(f"  {g if g is not None else 'all'}: success {100 * s:5.1f}%, mean min margin of survivors "
                     f"{100 * mm:5.2f} cm, diverged {nd}")
    return "\n".join(lines)
