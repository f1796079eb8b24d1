"""The critical push: for each point of a sweep file's axes (push phase, compensator variant, ...), the value
of the searched parameter (``[boundary] name``, usually ``push.force``) at which the ensemble's success rate
crosses 50 %, by batched bisection (``jaxbiped boundary``; docs/metrics.md section 8).

Every probe is the point's whole ensemble (its seeded draws, paired across the paired axes as in a sweep).
All points advance together: an iteration is one pass of the sweep's compiled evaluator over every point's
members, so the search compiles once per static configuration, like a sweep.

* Iterations 0 and 1 probe the bracket's ends lo and hi. A point whose rate at lo is already below 50 % is
  reported ``below`` (F50 < lo), one whose rate at hi is still at least 50 % ``above``; neither is searched.
* Each further iteration probes the middle of every point's bracket [l, h]: a rate >= 50 % there moves l up,
  else h down; after ceil(log2((hi - lo) / tolerance)) of them h - l <= tolerance, and F50 = (l + h) / 2.
* The interval comes from the probes' binomial uncertainty: ci_low is the largest probed value whose Wilson
  95 % interval lies wholly above 50 %, ci_high the smallest whose interval lies wholly below (lo and hi of
  the range when none is). If success falls monotonically with the force, F50 lies in it. A point whose
  probes contradict monotonicity (a confident survival above a confident fall) is flagged ``monotone =
  false``: bisection then finds one of several crossings (an isolated pocket).

The search assumes one crossing per point; the walk counts against a grid of the same resolution are in the
run's summary. Each probe's result is journaled as it finishes (``Journal``): an interrupted search, run
again on the same folder, replays the finished probes and simulates only the rest.
"""
from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import jax
import numpy as np

from jaxbiped import engine
from jaxbiped.errors import SpecError
from jaxbiped.study import stats
from jaxbiped.study.runner import Evaluator, check
from jaxbiped.study.spec import Spec, point_table, resolved_defaults


def n_iterations(lo, hi, tolerance):
    """Bisection steps after the two bracket probes until the bracket is at most ``tolerance`` wide."""
    return max(int(math.ceil(math.log2((hi - lo) / tolerance) - 1e-12)), 0)


def update_bracket(lo, hi, value, rate):
    """One bisection step per point: (lo, hi) after probing ``value`` with success ``rate`` (arrays)."""
    ok = rate >= 0.5
    return np.where(ok, value, lo), np.where(ok, hi, value)


def interval(values, k, n, lo, hi):
    """(ci_low, ci_high, monotone) of each point from its probes: values, k, n (points, probes) -> the largest
    probed value confidently survived (Wilson 95 % interval above 0.5; ``lo`` if none) and the smallest
    confidently fallen (interval below 0.5; ``hi`` if none)."""
    _, wl, wh = stats.wilson(k, n)
    surv = np.where(wl > 0.5, values, -np.inf).max(-1)
    fall = np.where(wh < 0.5, values, np.inf).min(-1)
    monotone = ~(surv > fall)
    ci_lo = np.where(np.isfinite(surv), surv, lo)
    ci_hi = np.where(np.isfinite(fall), fall, hi)
    return np.minimum(ci_lo, ci_hi), np.maximum(ci_lo, ci_hi), monotone


def search(spec: Spec, probe, progress=True):
    """The bisection of ``spec.boundary`` over the spec's points. probe(values) -> (k, n) per point: the
    success count and non-diverged runs of each point's ensemble at the searched value ``values`` (points,).
    Returns a dict of (points,) arrays: force_50, ci_low, ci_high, bracket ("ok" | "below" | "above"),
    monotone, n_runs, and probes (points, iterations, 3) of (value, k, n)."""
    b = spec.boundary
    n_pts = spec.n_runs // spec.ensemble_n
    lo, hi = np.full(n_pts, b.lo), np.full(n_pts, b.hi)
    hist = []

    def run(v, what):
        t0 = time.time()
        k, n = probe(v)
        hist.append(np.stack([v, k, n], -1))
        if progress:
            print(f"{what}: {n_pts} points x {spec.ensemble_n} members in {time.time() - t0:.1f} s",
                  file=sys.stderr)
        return np.where(n > 0, k / np.maximum(n, 1), 0.0)

    r_lo = run(lo.copy(), f"bracket low {b.lo:g}")
    r_hi = run(hi.copy(), f"bracket high {b.hi:g}")
    bracket = np.where(r_lo < 0.5, "below", np.where(r_hi >= 0.5, "above", "ok"))
    search_pts = bracket == "ok"
    for it in range(n_iterations(b.lo, b.hi, b.tolerance)):
        mid = 0.5 * (lo + hi)
        rate = run(mid, f"bisection {it + 1}")
        new_lo, new_hi = update_bracket(lo, hi, mid, rate)
        lo, hi = np.where(search_pts, new_lo, lo), np.where(search_pts, new_hi, hi)
    probes = np.stack(hist, 1)  # (points, probes, 3)
    ci_lo, ci_hi, monotone = interval(probes[..., 0], probes[..., 1], probes[..., 2], b.lo, b.hi)
    f50 = np.where(bracket == "ok", 0.5 * (lo + hi), np.where(bracket == "below", b.lo, b.hi))
    return dict(force_50=f50, ci_low=np.where(bracket == "below", -np.inf, ci_lo),
                ci_high=np.where(bracket == "above", np.inf, ci_hi), bracket=bracket, monotone=monotone,
                n_runs=probes[..., 2].sum(-1).astype(int), probes=probes)


def _evaluator_probe(spec, ev, cols):
    """probe(values) for ``search``: every point's members at its value, through the sweep's evaluator."""
    path, m = spec.boundary.path, spec.ensemble_n

    def probe(values):
        cols[path] = np.repeat(values, m)
        res = {}
        ev.run(cols, [slice(i, min(i + spec.chunk_size, spec.n_runs)) for i in range(0, spec.n_runs, spec.chunk_size)],
               lambda k, part: res.__setitem__(k, part))
        fell, div = (np.concatenate([res[k][key] for k in sorted(res)]).reshape(-1, m) for key in ("fell", "diverged"))
        k, n = stats.cell_counts(~fell & ~div, div, axis=-1)
        return k.astype(float), n.astype(float)

    return probe


class Journal:
    """The probes of a search, kept in ``path`` (npz: the spec's text and every probe's values, k, n) as each
    finishes, so that an interrupted search loses at most the probe in flight: run again on the same folder,
    the search replays the journal's probes (bisection is deterministic given them) and simulates only the
    rest. A journal of another spec is set aside (renamed ``*.old.npz``)."""

    def __init__(self, path, text, probe, progress=True):
        self.path, self.text, self.probe = Path(path), text, probe
        self.done = []
        if self.path.exists():
            try:
                z = np.load(self.path, allow_pickle=False)
                same = str(z["text"]) == text
                entries = [tuple(np.asarray(z[f"p{i}_{k}"]) for k in "vkn") for i in range(int(z["count"]))]
            except (OSError, KeyError, ValueError):
                same, entries = False, []
            if same:
                self.done = entries
                if progress and entries:
                    print(f"resuming: {len(entries)} probes from {self.path}", file=sys.stderr)
            else:
                self.path.replace(self.path.with_suffix(".old.npz"))
        self.i = 0

    def __call__(self, values):
        i, self.i = self.i, self.i + 1
        if i < len(self.done) and np.array_equal(self.done[i][0], values):
            return self.done[i][1], self.done[i][2]
        self.done = self.done[:i]
        k, n = self.probe(values)
        self.done.append((np.asarray(values, float), np.asarray(k, float), np.asarray(n, float)))
        arrays = {f"p{j}_{key}": a for j, e in enumerate(self.done) for key, a in zip("vkn", e)}
        tmp = self.path.with_suffix(".tmp.npz")
        np.savez(tmp, text=np.asarray(self.text), count=np.asarray(len(self.done)), **arrays)
        tmp.replace(self.path)  # atomic: a kill mid-write leaves the previous journal
        return k, n


def lip_bound(params, duration):
    """The linear-inverted-pendulum estimate of the largest push [N] of ``duration`` [s] that the ankle alone
    absorbs, from standing with the divergent component of motion over the sole centre (docs/metrics.md
    section 8): F_max = (m g l / z_c) e^{w T} / (e^{w T} - 1), w = sqrt(g / z_c), with m the total mass, z_c
    the gait's CoM height, l the half sole length and T the push duration. Also returns the impulse scale
    m w l [N s] that normalizes J = F T."""
    r, g = params.robot, float(params.robot.gravity)
    m, zc, half = float(r.total_mass), float(params.gait.Hz), 0.5 * float(r.sole_length)
    w = math.sqrt(g / zc)
    c = math.exp(w * duration)
    return m * g * half / zc * c / (c - 1.0), m * w * half


def _records(spec, cols, res):
    """The boundary.json records: every axis value under its dotted name (from the point table ``cols``), then
    the result."""
    m = spec.ensemble_n
    recs = []
    for i in range(spec.n_runs // m):
        rec = {a.path: (str(cols[a.path][i * m]) if a.si is None else float(cols[a.path][i * m])) for a in spec.axes}
        f = lambda x: None if not np.isfinite(x) else float(x)  # noqa: E731
        rec.update(force_50_N=f(res["force_50"][i]), ci_low_N=f(res["ci_low"][i]), ci_high_N=f(res["ci_high"][i]),
                   n_runs=int(res["n_runs"][i]), bracket=str(res["bracket"][i]), monotone=bool(res["monotone"][i]),
                   probes=[[float(v), int(k), int(n)] for v, k, n in res["probes"][i]])
        recs.append(rec)
    return recs


def run_boundary(spec: Spec, out_dir, progress=True, n_devices=None):
    """Search the boundary of ``spec`` and write ``out_dir/boundary.json`` (a list of records) and
    ``out_dir/boundary_meta.json`` (walk counts, times, the grid of the same resolution, the LIP bound).
    Returns (records, meta)."""
    if spec.boundary is None:
        raise SpecError("the spec has no [boundary] table (name, range, tolerance): nothing to search")
    if spec.mode != "grid":
        raise SpecError("jaxbiped boundary needs sweep.mode = 'grid'")
    try:
        engine.require_x64(spec.dtype)
    except ValueError as e:
        raise SpecError(f"sweep.dtype = 'float64': {e}")
    b = spec.boundary
    if spec.warm_start and not b.path.startswith(("push.", "comp.")):
        raise SpecError(f"sweep.warm_start needs the searched parameter to be push.* or comp.*; {b.path!r} is not")
    t0 = time.time()
    cols = point_table(spec)
    all_p = None
    for v in (b.lo, b.hi):  # every run's parameters at both ends of the bracket are valid
        cols[b.path] = np.full(spec.n_runs, v)
        all_p = check(spec, cols)
    ev = Evaluator(spec, cols, all_p, n_devices, progress=progress)
    out = Path(out_dir)
    journal = Journal(out / "boundary_probes.npz", spec.text + repr(sorted(spec.defaults.items())),
                      _evaluator_probe(spec, ev, cols), progress)
    res = search(spec, journal, progress)
    wall = time.time() - t0
    recs = _records(spec, cols, res)
    base = resolved_defaults(spec)
    duration = float(base.push.duration)
    lip, imp = lip_bound(base, duration)
    n_grid_values = int(math.floor((b.hi - b.lo) / b.tolerance)) + 1
    meta = dict(name=spec.name, searched=b.path, range=[b.lo, b.hi], tolerance=b.tolerance,
                points=spec.n_runs // spec.ensemble_n, members=spec.ensemble_n,
                iterations=int(res["probes"].shape[1]), walks=int(res["n_runs"].sum()),
                grid_walks_same_resolution=int(n_grid_values * spec.n_runs), wall_s=wall,
                compile_s=ev.compile_s, push_duration_s=duration, lip_bound_N=lip, impulse_scale_Ns=imp,
                ts_ratio=float(base.gait.Ts) / float(base.gait.T), dtype=spec.dtype, jax_version=jax.__version__)
    (out / "boundary.json").write_text(json.dumps(recs, indent=1) + "\n")
    (out / "boundary_meta.json").write_text(json.dumps(meta, indent=1) + "\n")
    return recs, meta


def summary(recs, meta):
    """The text the CLI prints: one line per point, then the cost against the grid."""
    axes = [k for k in recs[0] if k not in ("force_50_N", "ci_low_N", "ci_high_N", "n_runs", "bracket", "monotone",
                                             "probes")] if recs else []
    fmt = lambda x: "none" if x is None else f"{x:6.2f}"  # noqa: E731
    lines = [f"critical {meta['searched']} (50 % success) by bisection to {meta['tolerance']:g}, "
             f"{meta['members']} members per probe, 95 % interval from the probes' Wilson intervals:"]
    for r in recs:
        where = ", ".join(f"{a} = {r[a]:.4g}" if isinstance(r[a], float) else f"{a} = {r[a]}" for a in axes)
        extra = "" if r["bracket"] == "ok" else f" ({r['bracket']} the range)"
        extra += "" if r["monotone"] else " (non-monotone probes)"
        lines.append(f"  {where}: F50 = {fmt(r['force_50_N'])} [{fmt(r['ci_low_N'])}, {fmt(r['ci_high_N'])}] "
                     f"(n = {r['n_runs']}){extra}")
    lines.append(f"{meta['walks']} walks in {meta['wall_s']:.1f} s (compile {meta['compile_s']:.1f} s); a grid of "
                 f"the same resolution ({meta['tolerance']:g} steps over {meta['range'][0]:g}..{meta['range'][1]:g})"
                 f" would be {meta['grid_walks_same_resolution']} walks; LIP ankle-only bound for a "
                 f"{meta['push_duration_s']:g} s push from standing: {meta['lip_bound_N']:.1f} N")
    return "\n".join(lines)

