"""``boundary.png``: the critical push F50 against push phase (or the search's first numeric axis), one line
per value of the other axes (e.g. compensator variant), with its 95 % band, double support shaded, the
impulse normalized by the robot's scale on a second axis, and the linear-inverted-pendulum ankle-only bound
as a reference line (reads boundary.json and boundary_meta.json; never simulates)."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxbiped.plots.maps import TS_RATIO, label, phase_bands  # noqa: E402

RESULT_KEYS = ("force_50_N", "ci_low_N", "ci_high_N", "n_runs", "bracket", "monotone", "probes")


def plot_boundary(recs, meta, out_dir):
    """Write ``out_dir/boundary.png`` from the records and metadata of ``study.boundary.run_boundary``."""
    axes = [k for k in recs[0] if k not in RESULT_KEYS]
    num = [a for a in axes if isinstance(recs[0][a], float)]
    if not num:
        raise ValueError("boundary.png needs a numeric axis (e.g. push.phase) to draw F50 against")
    x = "push.phase" if "push.phase" in num else num[0]
    groups = {}
    for r in recs:
        key = tuple((a, r[a]) for a in axes if a != x)
        groups.setdefault(key, []).append(r)
    fig, ax = plt.subplots(figsize=(7.5, 4.2), constrained_layout=True)
    lo_all, hi_all = [], []
    for k, (key, rs) in enumerate(groups.items()):
        rs = sorted(rs, key=lambda r: r[x])
        xs = np.array([r[x] for r in rs])
        nan = lambda v: np.nan if v is None else v  # noqa: E731
        f = np.array([nan(r["force_50_N"]) for r in rs])
        lo = np.array([nan(r["ci_low_N"]) for r in rs])
        hi = np.array([nan(r["ci_high_N"]) for r in rs])
        name = ", ".join(f"{v}" for _, v in key) or "F50"
        line, = ax.plot(xs, f, marker="os^vD*"[k % 6], ms=4, lw=1.5, ls=["-", "--", ":", "-."][k % 4], label=name)
        ax.fill_between(xs, np.nan_to_num(lo, nan=meta["range"][0]), np.nan_to_num(hi, nan=meta["range"][1]),
                        color=line.get_color(), alpha=0.15, lw=0)
        lo_all += list(lo[np.isfinite(lo)])
        hi_all += list(hi[np.isfinite(hi)])
        out = [r for r in rs if r["bracket"] != "ok"]
        if out:
            ax.plot([r[x] for r in out], [nan(r["force_50_N"]) for r in out], ls="none", marker="x",
                    color=line.get_color())
    if x == "push.phase":
        phase_bands(ax, meta.get("ts_ratio", TS_RATIO), True)
    force = meta["searched"] == "push.force"
    top = max(hi_all, default=meta["range"][1])
    if force:
        lip = meta["lip_bound_N"]
        ax.axhline(lip, color="k", ls=":", lw=1)
        ax.text(ax.get_xlim()[0], lip, f"  LIP ankle-only bound from standing, {meta['push_duration_s']:g} s push: "
                f"{lip:.1f} N", va="bottom", fontsize=8)
        top = max(top, lip)
        scale = meta["impulse_scale_Ns"] / meta["push_duration_s"]  # N per unit of J / (m w l)
        sec = ax.secondary_yaxis("right", functions=(lambda F: F / scale, lambda J: J * scale))
        sec.set_ylabel("impulse J / (m \u03c9 \u2113)")
    ax.set_ylim(0.0, top * 1.08)
    ax.set_xlabel(label(x))
    ax.set_ylabel(f"critical {label(meta['searched'])} (50 % success)")
    title = (f"critical push by bisection ({meta['members']} members per probe, tolerance {meta['tolerance']:g}; "
             f"band: 95 % interval)\n{meta['walks']} walks; a grid of the same resolution: "
             f"{meta['grid_walks_same_resolution']}; shaded: double support; x: outside the range")
    ax.set_title(title, fontsize=9)
    if len(groups) > 1:
        ax.legend(fontsize=8, title=", ".join(a for a in axes if a != x))
    path = Path(out_dir) / "boundary.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
