"""One row per value of an axis of a finished sweep (``jaxbiped summary``; numpy and xarray only, no JAX): the
table that answers "which strategy makes it fall less, and at what cost". docs/metrics.md section 10.

Per value of ``axis`` (every other dim and the members pooled):

* success: the fraction of runs that neither fell nor diverged (``metrics.success``), with its n and Wilson
  95 % interval;
* against the reference value on the same pushes: the paired difference, the discordant pairs and the exact
  McNemar p (``compare.compare`` over the whole sweep), Holm-adjusted across the values compared;
* the cost, over the runs that succeeded: the mean and a 95 % interval of the mean (normal approximation,
  mean +- 1.96 s / sqrt(n)) of the base rise, the footstep change and the peak joint torque
  (``metrics.Metrics``: base_rise_max_m, footstep_max_m, tau_max_Nm), and the largest value.

With a ``jaxbiped boundary`` result on the same axis, the critical push over the gait cycle is added: the
mean and the lowest of the per-phase F50, with the lowest phase's interval.
"""
from __future__ import annotations

import json

import numpy as np

from jaxbiped.errors import SpecError
from jaxbiped.study import compare, stats

COST = (("base_rise_max_m", "base rise [mm]", 1e3), ("footstep_max_m", "footstep change [mm]", 1e3),
        ("tau_max_Nm", "peak torque [N m]", 1.0))


def _mean_ci(x):
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return None
    m = float(x.mean())
    h = 1.96 * float(x.std(ddof=1)) / np.sqrt(x.size) if x.size > 1 else float("nan")
    return dict(mean=m, lo=m - h, hi=m + h, max=float(x.max()), n=int(x.size))


def summarize(ds, axis="comp.variant", ref=None, boundary=None, alpha=0.05):
    """Rows (dicts, one per value of ``axis``, in the store's order). ref: the value every other is compared
    with on the same pushes (default the first); boundary: records of a ``jaxbiped boundary`` run (its
    boundary.json) or None."""
    dims = [d for d in ds["success"].dims if d != "member"]
    if axis not in dims:
        raise SpecError(f"--axis {axis!r} is not an axis of the sweep (axes: {', '.join(dims)})")
    for m, _, _ in COST:
        if m not in ds.data_vars:
            raise SpecError(f"the store has no {m!r} (written before that metric existed): run the sweep again")
    values = [str(v) for v in np.asarray(ds[axis].values)]
    ref = values[0] if ref is None else str(ref)
    if ref not in values:
        raise SpecError(f"--ref {ref!r} is not a value of {axis} (values: {', '.join(values)})")
    rows = []
    for v in values:
        sel = ds.sel({axis: ds[axis].values[values.index(v)]})
        ok = np.asarray(sel["success"].values) > 0.5
        div = np.asarray(sel["diverged"].values).astype(bool)
        n = int((~div).sum())
        k = int((ok & ~div).sum())
        _, lo, hi = stats.wilson(k, n)
        row = dict(value=v, n=n, success=k / max(n, 1), success_lo=float(lo), success_hi=float(hi),
                   n_diverged=int(div.sum()))
        for m, _, _ in COST:
            row[m] = _mean_ci(np.asarray(sel[m].values)[ok])
        if v != ref:
            c = compare.compare(ds, axis, ref, v, keep=(), alpha=alpha).overall
            row["vs_ref"] = dict(diff=c["diff"], ref_only=c["a_only"], only=c["b_only"], p=c["p"], n_pairs=c["n_pairs"])
        rows.append(row)
    tested = [r for r in rows if "vs_ref" in r]
    if tested:
        adj, _ = stats.holm(np.array([r["vs_ref"]["p"] for r in tested]), alpha)
        for r, p in zip(tested, adj):
            r["vs_ref"]["p_holm"] = float(p)
    if boundary is not None:
        _add_boundary(rows, boundary, axis)
    return dict(axis=axis, ref=ref, alpha=alpha, rows=rows)


def _add_boundary(rows, records, axis):
    by = {}
    for r in records:
        if axis not in r:
            raise SpecError(f"the boundary result has no axis {axis!r}")
        by.setdefault(str(r[axis]), []).append(r)
    for row in rows:
        recs = by.get(row["value"])
        if not recs:
            continue
        f = np.array([r["force_50_N"] for r in recs], float)
        i = int(np.nanargmin(f))
        row["boundary"] = dict(n_phases=len(recs), mean_F50=float(np.nanmean(f)), worst_F50=float(f[i]),
                               worst_lo=recs[i]["ci_low_N"], worst_hi=recs[i]["ci_high_N"],
                               worst_phase=recs[i].get("push.phase"))


def load_boundary(path):
    """The records of a boundary.json (``jaxbiped boundary``), or SpecError."""
    try:
        records = json.loads(open(path).read())
    except (OSError, ValueError) as e:
        raise SpecError(f"--boundary {path}: cannot read it ({e})")
    if not isinstance(records, list) or not all(isinstance(r, dict) and "force_50_N" in r for r in records):
        raise SpecError(f"--boundary {path}: not a boundary.json of jaxbiped boundary")
    return records


def table(s):
    """The summary as a Markdown table."""
    rows = s["rows"]
    has_b = any("boundary" in r for r in rows)
    head = ["variant"] + (["mean F50 [N]", "worst F50 [N]"] if has_b else []) + \
        ["success (n, 95 %)", f"vs {s['ref']} (paired)"] + [label for _, label, _ in COST]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["value"]]
        if has_b:
            b = r.get("boundary")
            cells += ([f"{b['mean_F50']:.1f}", f"{b['worst_F50']:.1f} [{b['worst_lo']:.1f}, {b['worst_hi']:.1f}]"]
                      if b else ["-", "-"])
        cells.append(f"{100 * r['success']:.1f} % [{100 * r['success_lo']:.1f}, {100 * r['success_hi']:.1f}] "
                     f"(n = {r['n']})")
        v = r.get("vs_ref")
        cells.append("" if v is None else f"{100 * v['diff']:+.1f} pts ({v['only']} / {v['ref_only']}), "
                                          f"p = {v['p']:.2g}, Holm {v['p_holm']:.2g}")
        for m, _, scale in COST:
            c = r[m]
            cells.append("-" if c is None else f"{scale * c['mean']:.3g} [{scale * c['lo']:.3g}, "
                                               f"{scale * c['hi']:.3g}], max {scale * c['max']:.3g}")
        lines.append("| " + " | ".join(cells) + " |")
    note = (f"success: runs that neither fell nor diverged, Wilson 95 % interval; paired: the difference in "
            f"points against {s['ref']} on the same pushes (pushes survived only by the row's variant / only by "
            f"{s['ref']}), exact McNemar p, Holm-adjusted over {len([r for r in rows if 'vs_ref' in r])} "
            f"comparisons; costs over the successful runs: mean [95 % interval of the mean], and the largest")
    if has_b:
        note += "; F50: the critical push per phase (mean over the phases; the lowest, with its interval)"
    return "\n".join(lines + ["", note])
