"""Figures of ``jaxbiped tune``: the objective over the iterations, and the held-out success maps (default vs
tuned gains). matplotlib, numpy and the saved results only."""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxbiped.plots import maps  # noqa: E402


def plot_objective(hist, summary, path):
    """``objective.png``: the objective and its weighted terms over the iterations, and each gain relative
    to its start. hist: ``history.json``'s per-iteration records; summary: dict(name, optimizer,
    learning_rate, weights {term: weight})."""
    it = [h["iteration"] for h in hist]
    fig, axs = plt.subplots(1, 2, figsize=(11, 4))
    ax = axs[0]
    ax.plot(it, [h["J"] for h in hist], "k-", lw=2, label="objective J")
    for k, w in summary["weights"].items():
        ax.plot(it, [w * h["terms"][k] for h in hist], "--", label=f"{k} term (weighted)")
    ax.set_xlabel("iteration")
    ax.set_ylabel("objective (training pushes)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax = axs[1]
    g0 = hist[0]["gains"]
    for k in g0:
        ax.plot(it, [h["gains"][k] / g0[k] for h in hist], label=f"{k} (start {g0[k]:.4g})")
    ax.set_xlabel("iteration")
    ax.set_ylabel("gain / start value")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.suptitle(f"jaxbiped tune {summary['name']}: {summary['optimizer']}, lr {summary['learning_rate']:g}")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_compare(ds_a, ds_b, path, labels=("default gains", "tuned gains"), train=None):
    """Side-by-side success maps (force x phase) of two held-out sweeps and their difference; train: (forces,
    phases) of the training pushes, marked."""
    keep = ("push.force", "push.phase")
    a = maps.reduce(ds_a, "success", keep)
    b = maps.reduce(ds_b, "success", keep)
    x = np.asarray(ds_a["push.phase"].values, float)
    y = np.asarray(ds_a["push.force"].values, float)
    fig, axs = plt.subplots(1, 3, figsize=(15, 4.2), constrained_layout=True)
    for ax, v, title in ((axs[0], a, labels[0]), (axs[1], b, labels[1])):
        m = ax.pcolormesh(x, y, np.asarray(v.values), vmin=0, vmax=1, cmap="RdYlGn", shading="nearest")
        ax.set_title(f"{title}: success {float(np.nanmean(v.values)):.2f}")
    fig.colorbar(m, ax=axs[:2], label="success (not fell, not diverged)")
    dm = axs[2].pcolormesh(x, y, np.asarray(b.values) - np.asarray(a.values), vmin=-1, vmax=1, cmap="coolwarm_r",
                           shading="nearest")
    axs[2].set_title("tuned - default")
    fig.colorbar(dm, ax=axs[2], label="success difference")
    for ax in axs:
        maps.phase_bands(ax, maps.TS_RATIO, True)
        ax.set_xlim(*maps.cell_edges(x))
        ax.set_ylim(*maps.cell_edges(y))
        ax.set_xlabel(maps.label("push.phase"))
        ax.set_ylabel(maps.label("push.force"))
        if train is not None:
            ax.plot(train[1], train[0], "k+", ms=6, alpha=0.6)
    fig.suptitle("held-out pushes (+: training pushes, other forces)")
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
