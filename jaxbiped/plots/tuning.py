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
    return _save(fig, path, f"jaxbiped tune {summary['name']}: {summary['optimizer']}, lr {summary['learning_rate']:g}")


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


def plot_f50(doc, path):
    """``f50.png`` of a critical-push tuning (``evaluation.json``'s document): the held-out F50 against push
    phase with the default and the tuned gains (the band: the members' critical forces, lowest to highest),
    and the training objective against the walks simulated."""
    h = doc["heldout"]
    ph = np.asarray(h["phases"])
    fig, axs = plt.subplots(1, 2, figsize=(11, 4))
    ax = axs[0]
    for key, label, c in (("default", "default gains", "tab:blue"), ("tuned", "tuned gains", "tab:red")):
        f = np.asarray(h[f"{key}_f50_N"])
        m = np.asarray(h[f"{key}_members_N"])
        for sel, style, side in _directions(h):
            ax.fill_between(ph[sel], m[sel].min(1), m[sel].max(1), color=c, alpha=0.15, lw=0)
            ax.plot(ph[sel], f[sel], style, color=c, label=f"{label}{side}: mean {f[sel].mean():.1f} N")
    ax.set_xlabel("push phase in the gait cycle (held-out phases)")
    ax.set_ylabel("critical push F50 [N] (band: the members')")
    ax.set_title(f"held-out: gain {h['mean_gain_N']:+.2f} N [{h['ci_N'][0]:+.2f}, {h['ci_N'][1]:+.2f}], "
                 f"p = {h['p']:.2g}, worst phase {h['worst_phase_gain_N']:+.2f} N", fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax = axs[1]
    tr = doc["train"]
    ax.plot(tr["history_walks"], tr["history_J_N"], ".-", color="k", label="objective at the iterate")
    ax.plot(tr["history_walks"], np.maximum.accumulate(tr["history_J_N"]), "-", color="tab:red", alpha=0.6,
            label="best so far")
    ax.set_xlabel("walks simulated")
    ax.set_ylabel(f"training objective ({doc['objective']['aggregate']} F50) [N]")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path, f"jaxbiped tune {doc['spec']}: {doc['method']}, {doc['walks']} walks")


def plot_f50_methods(docs, path):
    """Critical-push tunings side by side (``evaluation.json`` documents of the same spec, e.g. the gradient
    method and CMA-ES): the held-out F50 against phase, the defaults and each method's tuned gains, and each
    method's best training objective against the walks simulated."""
    fig, axs = plt.subplots(1, 2, figsize=(11, 4))
    h0 = docs[0]["heldout"]
    ph = np.asarray(h0["phases"])
    for sel, style, side in _directions(h0):
        f = np.asarray(h0["default_f50_N"])[sel]
        axs[0].plot(ph[sel], f, style, color="k", label=f"default gains{side}: {f.mean():.1f} N")
    for d, c in zip(docs, ("tab:red", "tab:green", "tab:purple")):
        h = d["heldout"]
        for j, (sel, style, side) in enumerate(_directions(h)):
            f = np.asarray(h["tuned_f50_N"])[sel]
            tail = f" ({h['mean_gain_N']:+.1f} [{h['ci_N'][0]:+.1f}, {h['ci_N'][1]:+.1f}] in all)" if j == 0 else ""
            axs[0].plot(ph[sel], f, style, color=c,
                        label=f"{d['method']}, {d['walks']} walks{side}: {f.mean():.1f} N{tail}")
        tr = d["train"]
        axs[1].plot(tr["history_walks"], np.maximum.accumulate(tr["history_J_N"]), "-", color=c,
                    label=f"{d['method']}: best so far")
        axs[1].plot(tr["history_walks"], tr["history_J_N"], ".", color=c, alpha=0.4)
    axs[0].set_xlabel("push phase in the gait cycle (held-out phases and members)")
    axs[0].set_ylabel("critical push F50 [N]")
    axs[0].legend(fontsize=7)
    axs[1].set_xlabel("walks simulated")
    axs[1].set_ylabel(f"training objective ({docs[0]['objective']['aggregate']} F50) [N]")
    axs[1].legend(fontsize=8)
    for ax in axs:
        ax.grid(alpha=0.3)
    return _save(fig, path, f"jaxbiped tune {docs[0]['spec']}: the methods on the same training runs")


def _directions(h):
    """[(mask, line style, label suffix)] per push direction of a held-out record (one entry, no suffix, when
    it has a single direction)."""
    ang = np.asarray(h.get("angles", np.zeros(len(h["phases"]))), float)
    dirs = np.unique(ang.round(6))
    if dirs.size == 1:
        return [(np.ones(ang.size, bool), "o-", "")]
    name = {0.0: " (from behind)", round(np.pi, 6): " (from the front)"}
    return [(ang.round(6) == a, ("o-", "s--", "^:")[i % 3], name.get(a, f" (angle {a:.2f} rad)"))
            for i, a in enumerate(dirs)]


def _save(fig, path, title):
    """Title, lay out, write and close a figure; returns its path."""
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
