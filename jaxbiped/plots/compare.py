"""The difference map of a paired comparison (``jaxbiped compare``): per cell, the paired difference of
success b - a, with the cells that are not significant after Holm's correction muted (reads a
``study.compare.Comparison``; never simulates)."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxbiped.plots.maps import TS_RATIO, cell_edges, label, phase_bands  # noqa: E402


def _safe(s):
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in str(s))


def plot_difference(c, out_dir, ts_ratio=TS_RATIO):
    """``compare_<axis>_<b>_vs_<a>.png`` in ``out_dir``: a heatmap over the comparison's last two cell dims (a
    line over one), diverging colours for b - a in points, the non-significant cells faded and the
    significant ones outlined. Returns the path."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"compare_{_safe(c.axis)}_{_safe(c.b)}_vs_{_safe(c.a)}.png"
    o = c.overall
    title = (f"{label(c.axis)}: {c.b} - {c.a}, paired (n = {o['n_pairs']}): {100 * o['diff']:+.1f} points, "
             f"McNemar p = {o['p']:.2g}\n{'faded' if len(c.cells) > 1 else 'open circles'}: not significant after "
             f"Holm at {c.alpha:g}"
             + ("; grey bands: double support" if "push.phase" in c.cells else ""))
    diff = 100.0 * c.diff
    lim = max(float(np.nanmax(np.abs(diff))) if np.isfinite(diff).any() else 0.0, 1.0)
    if len(c.cells) == 0:
        raise ValueError("the comparison has no axis left to draw a map over (only the overall result)")
    if len(c.cells) == 1:
        fig, ax = plt.subplots(figsize=(7, 3.6), constrained_layout=True)
        x = np.asarray(c.coords[c.cells[0]], float)
        ax.axhline(0.0, color="k", lw=0.8)
        ax.plot(x, diff, color="0.5", lw=1)
        ax.plot(x[c.significant], diff[c.significant], "o", color="C3", label="significant (Holm)")
        ax.plot(x[~c.significant], diff[~c.significant], "o", mfc="none", color="0.6", label="not significant")
        if c.cells[0] == "push.phase":
            phase_bands(ax, ts_ratio, True)
        ax.set_xlabel(label(c.cells[0]))
        ax.set_ylabel(f"success {c.b} - {c.a} [points]")
        ax.legend(fontsize=8)
    else:
        ydim, xdim = c.cells[-2], c.cells[-1]
        if len(c.cells) > 2:
            raise ValueError(f"a difference map needs at most two cell axes, got {list(c.cells)} (choose --x and --y)")
        xs, ys = np.asarray(c.coords[xdim], float), np.asarray(c.coords[ydim], float)
        fig, ax = plt.subplots(figsize=(6.4, 4.2), constrained_layout=True)
        im = ax.pcolormesh(xs, ys, diff, cmap="RdBu", vmin=-lim, vmax=lim, shading="nearest")
        mute = np.where(c.significant, np.nan, 0.0)  # white veil
        ax.pcolormesh(xs, ys, mute, cmap="Greys", vmin=0.0, vmax=1.0, alpha=0.55, shading="nearest")
        if c.significant.any() and len(xs) > 1 and len(ys) > 1:
            ax.contour(xs, ys, c.significant.astype(float), levels=[0.5], colors="k", linewidths=1.0)
        if xdim == "push.phase":
            phase_bands(ax, ts_ratio, True)
        ax.set_xlim(*cell_edges(xs))
        ax.set_ylim(*cell_edges(ys))
        ax.set_xlabel(label(xdim))
        ax.set_ylabel(label(ydim))
        fig.colorbar(im, ax=ax, label=f"success {c.b} - {c.a} [points]")
    ax.set_title(title, fontsize=9)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
