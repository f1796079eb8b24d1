"""``survival.png`` of an MFPT study (``jaxbiped mfpt``): per compensator setting, the Kaplan-Meier fraction of
walks still standing against the steps walked, with its 95 % band, and the exponential fit's curve (reads
mfpt.json's records; never simulates)."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def plot_survival(res, out_dir):
    """Write ``out_dir/survival.png``; returns its path."""
    mt = res["meta"]
    fig, ax = plt.subplots(figsize=(7, 4), constrained_layout=True)
    H = mt["horizon_steps"]
    for k, r in enumerate(res["settings"]):
        s = r["survival"]
        t = np.r_[s["steps"], H]
        S = np.r_[s["S"], s["S"][-1]]
        name = ", ".join(f"{v}" for key, v in r.items() if key.startswith("comp.")) or "walks"
        mf = "inf" if r["mfpt_steps"] is None else f"{r['mfpt_steps']:.0f}"
        line, = ax.step(t, S, where="post", lw=1.6, label=f"{name}: MFPT {mf} steps ({r['falls']}/{r['walks']} fell)")
        ax.fill_between(t, np.r_[s["lower"], s["lower"][-1]], np.r_[s["upper"], s["upper"][-1]], step="post",
                        color=line.get_color(), alpha=0.15, lw=0)
        if r["mfpt_steps"] is not None:
            x = np.linspace(0, H, 200)
            ax.plot(x, np.exp(-x / r["mfpt_steps"]), ls=":", lw=1, color=line.get_color())
    ax.set_xlim(0, H)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("steps walked")
    ax.set_ylabel("fraction of walks still standing")
    ax.set_title(f"survival under random pushes (Kaplan-Meier, 95 % band; dotted: exponential fit)\n"
                 f"push in a step with p = {mt['p_push_per_step']:.2f}, {mt['force_N'][0]:g}..{mt['force_N'][1]:g} N, "
                 f"{mt['duration_s'][0]:g}..{mt['duration_s'][1]:g} s; same push sequences for every setting",
                 fontsize=9)
    ax.legend(fontsize=8)
    path = Path(out_dir) / "survival.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
