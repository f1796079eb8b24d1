"""``boundary.png``: the critical push F50 against push phase (or the search's first numeric axis), one line
per value of the other axes (e.g. compensator variant), with its 95 % band, double support shaded, the
impulse normalized by the robot's scale on a second axis, and the linear-inverted-pendulum bounds (the ankle
alone, 1 step, as many steps as it takes) as reference lines (reads boundary.json and boundary_meta.json; never simulates)."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxbiped.plots.maps import TS_RATIO, label, phase_bands  # noqa: E402

RESULT_KEYS = ("force_50_N", "ci_low_N", "ci_high_N", "n_runs", "bracket", "monotone", "probes")


def _group(recs, x, axes):
    groups = {}
    for r in recs:
        groups.setdefault(tuple((a, r[a]) for a in axes if a != x), []).append(r)
    return groups


def _curves(ax, groups, x, meta, legend):
    """F50 with its band per group on ``ax``; returns (lowest, highest) value drawn."""
    nan = lambda v: np.nan if v is None else v  # noqa: E731
    vals = []
    for k, (key, rs) in enumerate(groups.items()):
        rs = sorted(rs, key=lambda r: r[x])
        xs = np.array([r[x] for r in rs])
        f = np.array([nan(r["force_50_N"]) for r in rs])
        lo = np.nan_to_num(np.array([nan(r["ci_low_N"]) for r in rs], float), nan=meta["range"][0],
                           neginf=meta["range"][0])
        hi = np.nan_to_num(np.array([nan(r["ci_high_N"]) for r in rs], float), nan=meta["range"][1],
                           posinf=meta["range"][1])
        name = ", ".join(f"{v}" for _, v in key) or "F50"
        line, = ax.plot(xs, f, marker="os^vD*"[k % 6], ms=4, lw=1.5, ls=["-", "--", ":", "-."][k % 4],
                        label=name if legend else None)
        ax.fill_between(xs, lo, hi, color=line.get_color(), alpha=0.15, lw=0)
        vals += list(lo) + list(hi)
        out = [r for r in rs if r["bracket"] != "ok"]
        if out:
            ax.plot([r[x] for r in out], [nan(r["force_50_N"]) for r in out], ls="none", marker="x",
                    color=line.get_color())
    if x == "push.phase":
        phase_bands(ax, meta.get("ts_ratio", TS_RATIO), True)
    return min(vals), max(vals)


def plot_boundary(recs, meta, out_dir):
    """Write ``out_dir/boundary.png`` from the records and metadata of ``study.boundary.run_boundary``: F50
    and its band per group against the first numeric axis (push.phase), zoomed on the data; for a force
    search, above it a full-scale strip with the LIP bounds (the ankle alone, 1 step, as many steps as it
    takes), and the normalized impulse J / (m w l) on the right axis."""
    axes = [k for k in recs[0] if k not in RESULT_KEYS]
    num = [a for a in axes if isinstance(recs[0][a], float)]
    if not num:
        raise ValueError("boundary.png needs a numeric axis (e.g. push.phase) to draw F50 against")
    x = "push.phase" if "push.phase" in num else num[0]
    groups = _group(recs, x, axes)
    force = meta["searched"] == "push.force"
    if force:
        fig, (top, ax) = plt.subplots(2, 1, figsize=(7.5, 6.0), sharex=True, constrained_layout=True,
                                      gridspec_kw=dict(height_ratios=[1, 2.4]))
    else:
        fig, ax = plt.subplots(figsize=(7.5, 4.2), constrained_layout=True)
    lo, hi = _curves(ax, groups, x, meta, legend=True)
    pad = 0.05 * max(hi - lo, 1e-6)
    ax.set_ylim(lo - pad, hi + pad)
    ax.set_xlabel(label(x))
    values = sorted({r[x] for r in recs})
    if len(values) <= 4:  # a few settings (e.g. the double-support law): ticks at them only
        ax.set_xticks(values)
        ax.set_xlim(values[0] - 0.25 * (values[-1] - values[0] or 1.0), values[-1] + 0.25 * (values[-1] - values[0] or 1.0))
    ax.set_ylabel(f"critical {label(meta['searched'])} (50 % success)")
    title = (f"critical push by bisection ({meta['members']} members per probe, tolerance {meta['tolerance']:g}; "
             f"band: 95 % interval)\n{meta['walks']} walks; a grid of the same resolution: "
             f"{meta['grid_walks_same_resolution']}{'; shaded: double support' if x == 'push.phase' else ''}; "
             "x: outside the range")
    if force:
        _curves(top, groups, x, meta, legend=False)
        lip = meta["lip_bound_N"]
        steps = meta.get("lip_step_bounds_N", {})  # the N-step bounds (absent in older boundary_meta.json)
        text = f"LIP bounds, {meta['push_duration_s']:g} s push from standing: the ankle alone {lip:.1f} N (dotted)"
        top.axhline(lip, color="k", ls=":", lw=1)
        for n, f in steps.items():
            top.axhline(f, color="k", ls="--" if n == "1" else "-.", lw=0.8)
        if steps:
            text += (f";\nwith {meta['lip_swing_s']:g} s steps of {100 * meta['lip_reach_m']:g} cm reach: one step "
                     f"{steps['1']:.1f} N (dashed), as many as it takes {steps['inf']:.1f} N (dash-dot)")
        stand = meta.get("lip_standing_N")  # the standing bound (absent in older boundary_meta.json)
        if stand is not None:
            top.axhline(stand, color="tab:gray", ls="-", lw=0.8)
            top.axhline(meta["lip_standing_push_height_N"], color="tab:gray", ls=":", lw=0.8)
            text += (f";\nstanding on both feet: {stand:.1f} N (grey), {meta['lip_standing_push_height_N']:.1f} N "
                     "at the push's height (grey dotted)")
        top.text(0.01, 0.97, text, transform=top.transAxes, va="top", fontsize=7)
        top.set_ylim(0.0, 1.45 * max([lip, hi, meta.get("lip_standing_N") or 0.0] + list(steps.values())))
        top.set_ylabel("full scale [N]", fontsize=8)
        top.set_title(title, fontsize=9)
        scale = meta["impulse_scale_Ns"] / meta["push_duration_s"]  # N per unit of J / (m w l)
        for a in (top, ax):
            sec = a.secondary_yaxis("right", functions=(lambda F: F / scale, lambda J: J * scale))
            sec.set_ylabel("J / (m \u03c9 \u2113)", fontsize=8)
    else:
        ax.set_title(title, fontsize=9)
    if len(groups) > 1:
        handles, labels = ax.get_legend_handles_labels()
        # below the axes: the curves and their bands fill the panels
        fig.legend(handles, labels, fontsize=8, ncol=min(len(groups), 4), loc="outside lower center",
                   title=", ".join(a for a in axes if a != x), title_fontsize=8)
    path = Path(out_dir) / "boundary.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
