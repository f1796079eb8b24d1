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

from jaxbiped import engine, pipeline
from jaxbiped.physics import kinematics, wrench
from jaxbiped.errors import SpecError
from jaxbiped.study import stats
from jaxbiped.study.runner import Evaluator, check
from jaxbiped.study.paths import set_path
from jaxbiped.study.spec import Spec, build_params, point_table, resolved_defaults


def n_iterations(lo, hi, tolerance):
    """Bisection steps after the two bracket probes until the bracket is at most ``tolerance`` wide."""
    return max(int(math.ceil(math.log2((hi - lo) / tolerance) - 1e-12)), 0)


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


class Bisection:
    """The search of every point, each on its own: a point's next probe is asked for as soon as its last one
    is decided, so that a point never waits for the others (``search_lanes`` keeps the compiled batch full).

    A probe is (point, j, value): j = 0 and 1 are the bracket's ends, j >= 2 the bisection's midpoints. What
    the search follows is each probe's decision, whether its success rate is at least 50 % (``decide``); its
    result, k successes of n non-diverged runs, goes to ``done``, which decides it too if it was not yet.
    A decision can come before the probe's last run ends (most of its runs have fallen already: see
    ``certain_fall``), so a point may have a probe's last runs and its next probe in flight at once. A
    point's probes depend only on its own decisions, so they are the same in any order of completion. With
    a ``Journal``, a probe it already holds is answered from it at once and never reaches ``take``."""

    def __init__(self, n_points, lo, hi, tolerance, journal=None):
        self.lo, self.hi, self.n_it, self.journal = float(lo), float(hi), n_iterations(lo, hi, tolerance), journal
        self.l, self.h = np.full(n_points, self.lo), np.full(n_points, self.hi)
        self.bracket = np.full(n_points, "", dtype=object)
        self.hist = [dict() for _ in range(n_points)]  # j -> (value, k, n) of the finished probes
        self.ok = [dict() for _ in range(n_points)]  # j -> decision (rate >= 50 %)
        self.queue, self.in_flight = [], 0
        for p in range(n_points):
            self._ask(p, 0, self.lo)
            self._ask(p, 1, self.hi)

    def _ask(self, p, j, v):
        hit = self.journal.get(p, j, v) if self.journal is not None else None
        if hit is None:
            self.queue.append((p, j, v))
            self.in_flight += 1
        else:
            self.hist[p][j] = (float(v), float(hit[0]), float(hit[1]))
            self.decide(p, j, v, _ok(*hit))

    def take(self):
        """The probes asked for and not yet handed out: [(point, j, value)]."""
        out, self.queue = self.queue, []
        return out

    def done(self, p, j, v, k, n):
        """Probe j of point p at value v finished with k successes of n runs."""
        self.in_flight -= 1
        if self.journal is not None:
            self.journal.add(p, j, v, k, n)
        self.hist[p][j] = (float(v), float(k), float(n))
        if self.ok[p].get(j, _ok(k, n)) != _ok(k, n):
            raise RuntimeError(f"boundary: probe {j} of point {p} was decided before it ended, wrongly")
        self.decide(p, j, v, _ok(k, n))

    def decide(self, p, j, v, ok):
        """Probe j of point p at value v has (ok) or has not a success rate of 50 %: the point's next probe."""
        if j in self.ok[p]:
            return
        self.ok[p][j] = bool(ok)
        if j < 2:  # the bracket: "below" as soon as lo fails; else "above" or "ok" once hi is decided too
            o_lo, o_hi = self.ok[p].get(0), self.ok[p].get(1)
            if self.bracket[p] or o_lo is None or (o_lo and o_hi is None):
                return
            self.bracket[p] = "below" if not o_lo else "above" if o_hi else "ok"
        elif ok:  # the crossing lies above v
            self.l[p] = v
        else:
            self.h[p] = v
        if self.bracket[p] == "ok" and max(j, 1) < self.n_it + 1:
            self._ask(p, max(j, 1) + 1, 0.5 * (self.l[p] + self.h[p]))

    def finished(self):
        return self.in_flight == 0 and not self.queue

    def result(self):
        """A dict of (points,) arrays: force_50, ci_low, ci_high, bracket ("ok" | "below" | "above"), monotone,
        n_runs; and probes, a list of (probes, 3) arrays of (value, k, n) per point, in probe order."""
        probes = [np.array([h[j] for j in sorted(h)], float) for h in self.hist]
        ci = [interval(pr[None, :, 0], pr[None, :, 1], pr[None, :, 2], self.lo, self.hi) for pr in probes]
        ci_lo, ci_hi, monotone = (np.array([c[i][0] for c in ci]) for i in range(3))
        b = self.bracket.astype(str)
        f50 = np.where(b == "ok", 0.5 * (self.l + self.h), np.where(b == "below", self.lo, self.hi))
        return dict(force_50=f50, ci_low=np.where(b == "below", -np.inf, ci_lo),
                    ci_high=np.where(b == "above", np.inf, ci_hi), bracket=b, monotone=monotone.astype(bool),
                    n_runs=np.array([pr[:, 2].sum() for pr in probes]).astype(int), probes=probes)


def _ok(k, n):
    """A probe's decision: success rate k / n at least 50 % (no run left: not)."""
    return bool(n > 0 and 2 * k >= n)


def certain_fall(m, fell, diverged):
    """Whether a probe of m runs, of which ``fell`` have fallen and ``diverged`` diverged so far, is sure to
    end below 50 % success: even if every run still going survives (k = m - fell - diverged of n = m -
    diverged), 2 k < n; a run that diverges later lowers k and n alike, which keeps it so."""
    return 2 * (m - fell - diverged) < m - diverged


def search(spec: Spec, probe, journal=None, progress=True):
    """The bisection of ``spec.boundary`` over the spec's points in rounds: each round calls probe(values) ->
    (k, n) per point, with ``values`` (points,) the value of each point's next probe (NaN for a point with
    none left; its k and n are ignored). The simple driver, for a probe of all points at once (tests, a
    synthetic evaluator); the simulator goes through ``search_lanes``. Returns ``Bisection.result``."""
    b = spec.boundary
    n_pts = spec.n_runs // spec.ensemble_n
    bis = Bisection(n_pts, b.lo, b.hi, b.tolerance, journal)
    rnd = 0
    while not bis.finished():
        pending, later = {}, []
        for job in bis.take():  # a point's first queued probe goes in this round, the rest wait
            if job[0] in pending:
                later.append(job)
            else:
                pending[job[0]] = job
        bis.queue = later + bis.queue
        values = np.full(n_pts, np.nan)
        for p, (_, _, v) in pending.items():
            values[p] = v
        t0 = time.time()
        k, n = probe(values)
        for p, (_, j, v) in pending.items():
            bis.done(p, j, v, k[p], n[p])
        if journal is not None:
            journal.flush()
        rnd += 1
        if progress:
            print(f"round {rnd}: {len(pending)} points x {spec.ensemble_n} members in {time.time() - t0:.1f} s",
                  file=sys.stderr)
    return bis.result()


def search_lanes(spec: Spec, ev, cols, journal=None, progress=True):
    """The bisection of ``spec.boundary`` through the sweep's evaluator ``ev`` (``runner.Evaluator``), every
    point on its own (``Bisection``): a probe's runs (the point's ensemble at the probe's value, the draws of
    a sweep of the same file) enter the lane pool as soon as the point's last probe has ended, and ended
    lanes take them at once. Returns ``Bisection.result``."""
    b, m = spec.boundary, spec.ensemble_n
    n_pts = spec.n_runs // m
    bis = Bisection(n_pts, b.lo, b.hi, b.tolerance, journal)
    jobs, got = [], {}  # probe id -> (point, j, value); probe id -> [fell (m,), diverged (m,), ended count]
    t0, n_done = time.time(), [0]
    members = np.arange(m)
    # Every run's parameters, built once with the searched value 0 (building them per batch of probes costs
    # ~75 ms a call); a batch takes its rows and sets the searched value, as ``build_params`` would (the value
    # plus the run's own jitter of that parameter, if any, cast to the spec's dtype).
    table = dict(cols)
    table[b.path] = np.zeros(spec.n_runs)
    every = jax.tree_util.tree_map(np.asarray, build_params(spec, table, slice(None)))
    jitter = cols.get("__perturb__", {}).get(b.path, np.zeros(spec.n_runs))

    per_batch = max(spec.chunk_size // m, 1)  # probes per batch of new runs: at most a chunk

    def feed():
        queue = []
        while True:
            queue += bis.take()
            if not queue:
                if bis.finished():
                    return
                yield None  # every probe asked for is in flight: wait for one to end
                continue
            batch, queue = queue[:per_batch], queue[per_batch:]
            ids = np.concatenate([(len(jobs) + q) * m + members for q in range(len(batch))])
            for job in batch:
                got[len(jobs)] = [np.zeros(m, bool), np.zeros(m, bool), 0]
                jobs.append(job)
            runs = np.concatenate([p * m + members for p, _, _ in batch])
            params = jax.tree_util.tree_map(lambda a: a[runs], every)
            values = np.repeat(np.array([v for _, _, v in batch], float), m) + jitter[runs]
            params = jax.tree_util.tree_map(np.asarray, set_path(params, b.path, values))
            yield ids, params, ev.start_states(params)

    def done(ids, carry):
        fell, div = (np.asarray(getattr(carry.m, key)) for key in ("fell", "diverged"))
        for r, q in enumerate(ids // m):
            g = got[q]
            g[0][ids[r] % m], g[1][ids[r] % m] = fell[r], div[r]
            g[2] += 1
        for q in np.unique(ids // m):
            g = got[q]
            if g[2] == m:
                k, n = stats.cell_counts(~g[0] & ~g[1], g[1], axis=-1)
                bis.done(*jobs[q], float(k), float(n))
                del got[q]
                n_done[0] += 1
            elif certain_fall(m, int(g[0].sum()), int(g[1].sum())):  # decided: the point's next probe can start
                bis.decide(*jobs[q], False)
        if journal is not None:
            journal.flush()
        if progress:
            print(f"\rprobes done {n_done[0]} ({n_done[0] * m} walks, {time.time() - t0:.0f} s)", end="",
                  file=sys.stderr)

    ev.run_lanes(feed(), done)
    if progress:
        print(file=sys.stderr)
    return bis.result()


def _evaluator_probe(spec, ev, cols):
    """probe(values) for ``search``: every point's members at its value (points,), through the sweep's
    evaluator in one pass (the grid of the tests, through the search's own compiled program)."""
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
    """The finished probes of a search, kept in ``path`` (npz: the spec's text and every probe's point, index,
    value, k and n) as they finish, so that an interrupted search loses at most the probes in flight: run
    again on the same folder, the search answers the probes it holds from it (a point's probes are
    deterministic given its results) and simulates only the rest. A journal of another spec (or of an older
    format) is set aside (renamed ``*.old.npz``)."""

    FORMAT = "per-point probes, v2"

    def __init__(self, path, text, progress=True):
        self.path, self.text = Path(path), self.FORMAT + "\n" + text
        self.rows, self.dirty = [], False
        if self.path.exists():
            try:
                z = np.load(self.path, allow_pickle=False)
                same = str(z["text"]) == self.text
                rows = [tuple(r) for r in np.asarray(z["rows"], float).reshape(-1, 5)]
            except (OSError, KeyError, ValueError):
                same, rows = False, []
            if same:
                self.rows = rows
                if progress and rows:
                    print(f"resuming: {len(rows)} probes from {self.path}", file=sys.stderr)
            else:
                self.path.replace(self.path.with_suffix(".old.npz"))
        self.index = {(int(p), int(j)): (v, k, n) for p, j, v, k, n in self.rows}

    def get(self, p, j, v):
        """(k, n) of probe j of point p if the journal holds it at value v, else None."""
        e = self.index.get((int(p), int(j)))
        return None if e is None or e[0] != float(v) else (e[1], e[2])

    def add(self, p, j, v, k, n):
        row = (float(p), float(j), float(v), float(k), float(n))
        self.rows.append(row)
        self.index[(int(p), int(j))] = row[2:]
        self.dirty = True

    def flush(self):
        """Write the journal if a probe was added since the last write (atomically: a kill mid-write leaves
        the previous journal)."""
        if not self.dirty:
            return
        tmp = self.path.with_suffix(".tmp.npz")
        np.savez(tmp, text=np.asarray(self.text), rows=np.asarray(self.rows, float).reshape(-1, 5))
        tmp.replace(self.path)
        self.dirty = False


# The reach of the N-step bounds drawn beside the critical push (``lip_bound``): the capture step's
# (comp.step_fwd's default); their swing is the step timing's shortest, comp.t_min (docs/compensator.md
# section 13, measured on this robot within its torque limits)
LIP_REACH_M = 0.15


def lip_bound(params, duration, n_steps=0, swing_time=None, reach=LIP_REACH_M):
    """The linear-inverted-pendulum estimate of the largest push [N] of ``duration`` [s] that the robot absorbs
    from standing with the divergent component of motion over the sole centre, holding its ZMP at the toe and
    then taking ``n_steps`` steps (0: the ankle alone; ``math.inf``: as many as it takes) of ``swing_time`` [s]
    (default ``params.comp.t_min``),
    each landing up to ``reach`` [m] ahead of the last (docs/metrics.md section 7):
    F_max = m w^2 (l + d_N / (e^{w T} - 1)), d_N = l + reach sum_{i=1..N} e^{-i w swing_time} (N-step
    capturability), w = sqrt(g / z_c), with m the total mass, z_c the gait's CoM height, l the half sole length
    and T the push duration. For N = 0 this is (m g l / z_c) e^{w T} / (e^{w T} - 1). Also returns the impulse
    scale m w l [N s] that normalizes J = F T."""
    r, g = params.robot, float(params.robot.gravity)
    m, zc, half = float(r.total_mass), float(params.gait.Hz), 0.5 * float(r.sole_length)
    w = math.sqrt(g / zc)
    c = math.exp(w * duration)
    b = math.exp(-w * (float(params.comp.t_min) if swing_time is None else swing_time))
    steps = b / (1.0 - b) if math.isinf(n_steps) else sum(b ** i for i in range(1, int(n_steps) + 1))
    d_n = half + reach * steps
    return m * g / zc * (half + d_n / (c - 1.0)), m * w * half


def lip_standing_bound(params, duration):
    """The linear-inverted-pendulum bound [N] of a push of ``duration`` [s] from behind that the robot standing
    in its initial pose (``pipeline.walk_initial_pose``: both feet flat, S apart) absorbs with both feet, its
    centre of pressure held at the front toe (docs/metrics.md section 7): with the centre of mass at rest at
    (x_c, z_c), the support's front end p_max (the front foot's reference point plus ``wrench.sole_extent``'s
    toe) and w = sqrt(g / z_c),

        F_max = m g (p_max - x_c) / z_F * e^{w T} / (e^{w T} - 1).

    Returns (the bound for a push at the centre of mass's height, z_F = z_c; the bound for the push as
    applied, at the height z_F of ``params.push.point`` on the base, whose moment about the centre of pressure
    is z_F / z_c times larger)."""
    r = params.robot
    q0 = np.asarray(pipeline.walk_initial_pose(params))
    x_c, z_c = (float(v) for v in np.asarray(kinematics.com(r, q0)))
    g, m = float(r.gravity), float(r.total_mass)
    feet = kinematics.feet(r, q0, np.zeros_like(q0))
    p_max = float(np.max(np.asarray(feet.x)[:, 0])) + float(wrench.sole_extent(r)[1])
    c = math.exp(math.sqrt(g / z_c) * duration)
    at_com = m * g * (p_max - x_c) / z_c * c / (c - 1.0)
    z_f = float(q0[1]) + float(np.asarray(params.push.point)[1])
    return at_com, at_com * z_c / z_f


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
    if spec.warm_start and b.path == "push.start":
        raise SpecError("sweep.warm_start: the search cannot move push.start (the start states are simulated for the "
                        "runs' push starts before it); use warm_start = 0")
    t0 = time.time()
    cols = point_table(spec)
    all_p = None
    for v in (b.lo, b.hi):  # every run's parameters at both ends of the bracket are valid
        cols[b.path] = np.full(spec.n_runs, v)
        all_p = check(spec, cols)
    ev = Evaluator(spec, cols, all_p, n_devices, progress=progress)
    out = Path(out_dir)
    journal = Journal(out / "boundary_probes.npz", spec.text + repr(sorted(spec.defaults.items())), progress)
    res = search_lanes(spec, ev, cols, journal, progress)
    wall = time.time() - t0
    recs = _records(spec, cols, res)
    base = resolved_defaults(spec)
    duration = float(base.push.duration)
    lip, imp = lip_bound(base, duration)
    lip_steps = {str(n): lip_bound(base, duration, n)[0] for n in (1, math.inf)}
    standing, standing_push = lip_standing_bound(base, duration)
    n_grid_values = int(math.floor((b.hi - b.lo) / b.tolerance)) + 1
    meta = dict(name=spec.name, searched=b.path, range=[b.lo, b.hi], tolerance=b.tolerance,
                points=spec.n_runs // spec.ensemble_n, members=spec.ensemble_n,
                iterations=max(len(p) for p in res["probes"]), walks=int(res["n_runs"].sum()),
                grid_walks_same_resolution=int(n_grid_values * spec.n_runs), wall_s=wall,
                compile_s=ev.compile_s, push_duration_s=duration, lip_bound_N=lip, impulse_scale_Ns=imp,
                lip_step_bounds_N=lip_steps, lip_swing_s=float(base.comp.t_min), lip_reach_m=LIP_REACH_M,
                lip_standing_N=standing, lip_standing_push_height_N=standing_push,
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

