"""The sweep runner: a parsed ``Spec`` -> chunks of closed-loop walks through the engine's compiled evaluator
-> the result store, resumable.

``run_sweep`` checks every input first (nothing is compiled for a bad sweep), compiles the evaluator once per
static configuration (in a thread, beside the warm-start walk), then runs the chunks that are not done yet
through lane compaction (``Evaluator.run``, ``engine.LanePool``: the lanes of ended walks take pending ones),
writing each chunk to the store as soon as all its walks have ended (an interrupted sweep loses only the
chunks that still had walks running: the pool holds one chunk's worth of walks). With ``warm_start`` (only
push and compensator parameters vary) the undisturbed walk is simulated once, in the same program
(``WarmStarts``), and each run starts from its state at the last segment boundary at least ``warm_start``
seconds before its push. Several processes may share the chunks (``jax.distributed``);
process 0 writes the labeled dataset.
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import sys
import threading
import time
import types
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils

from jaxbiped import engine, metrics, pipeline
from jaxbiped.errors import SpecError
from jaxbiped.study import validate
from jaxbiped.study.paths import set_path
from jaxbiped.study.spec import Spec, build_params, point_table, resolved_defaults
from jaxbiped.study.store import Store, check_writable, open_results

# The per-run results stored (bool or float) and what the labeled dataset derives from them.
FIELDS = {m: (bool if m in metrics.BOOLEAN else "f8") for m in metrics.FIELDS}
DERIVED = {"success": lambda a: metrics.success(a["fell"], a["diverged"]).astype("f8")}


def config(spec: Spec, params=None) -> pipeline.Config:
    """The run configuration of a sweep's evaluator (one compile per such value). params: the sweep's batched
    Params (all runs) or None (everything compiled in): see ``step_options``."""
    return pipeline.Config(pipeline.StepConfig(dt=spec.dt, **step_options(params)),
                           n_steps=int(round(spec.duration / spec.dt)), record_every=1)


def step_options(params) -> dict:
    """The static code options of the step (``StepConfig``) that the runs of the batched ``params`` need:
    the baselines' code (``recovery``) only if a run uses comp.dcm, comp.footstep or comp.timing, the compensator's
    refinements (``refinements``) only if a run uses comp.trigger 3 or comp.sign_rule 1, the ground's shape
    (``terrain``) only if a run's ground has one (static where it must be: a sweep of none and quintic on
    flat ground does not pay for them). params None: everything on."""
    if params is None:
        return dict(recovery=True, refinements=True, terrain=True)
    return dict(recovery=uses_recovery(params), refinements=uses_refinements(params), terrain=uses_terrain(params))


def uses_recovery(params) -> bool:
    """Whether any run of the batched ``params`` uses a push-recovery baseline (comp.dcm, comp.footstep or
    comp.timing)."""
    c = params.comp
    return bool(any(np.any(np.asarray(v) > 0.5) for v in (c.dcm, c.footstep, c.timing)))


def uses_terrain(params) -> bool:
    """Whether the ground of any run of the batched ``params`` has a shape (slope, step or bump): otherwise
    the contact takes it as flat (``StepConfig.terrain``)."""
    g = params.ground
    return bool(any(np.any(np.asarray(x) != 0.0) for x in (g.slope, g.step_height, g.bump_height)))


def uses_refinements(params) -> bool:
    """Whether any run of the batched ``params`` uses the braking-aware trigger (comp.trigger 3) or the
    whole-body sign rule (comp.sign_rule 1)."""
    return bool(np.any(np.asarray(params.comp.trigger) > 2.5) or np.any(np.asarray(params.comp.sign_rule) > 0.5))


def nominal_params(spec: Spec):
    """The parameters (numpy, unbatched) of the undisturbed walk that a warm-started sweep's runs share up to
    their start: the spec's defaults without push and compensator."""
    dtype = jnp.float64 if spec.dtype == "float64" else jnp.float32
    base = set_path(set_path(resolved_defaults(spec), "push.force", 0.0), "comp.kind", 0.0)
    return jax.tree_util.tree_map(np.asarray, pipeline.canonical(base, dtype))


def warm_steps(spec: Spec, params, grid):
    """(runs,) int: the step index of each run's start on the undisturbed walk (params batched, numpy): the
    last multiple of ``grid`` steps at least ``warm_start`` before its push."""
    lead = np.rint((np.asarray(params.push.start, float) - spec.warm_start) / spec.dt).astype(int)
    return lead // grid * grid


class WarmStarts:
    """The start states of a warm-started sweep: the undisturbed walk's state every ``grid`` steps, simulated
    in the sweep's own compiled program (no second program is compiled). The walk is a chain of runs of one
    segment each (``engine.LanePool`` with first = horizon - grid), each from the last one's final state: the
    same arithmetic as one run from standing (docs/performance.md section 10).

    states: a State, numpy, leading axis k (the state at step j grid, j < k); d_max: the largest |d| in the
    compensator's gate on the walk (``metrics.gate_deviation``)."""

    def __init__(self, grid, states, d_max):
        self.grid, self.states, self.d_max = grid, states, d_max

    def of(self, spec: Spec, params):
        """Start states (numpy, batched) of the runs of the batched ``params``."""
        j = warm_steps(spec, params, self.grid) // self.grid
        return jax.tree_util.tree_map(lambda a: a[j], self.states)


# Steps per segment of lane compaction (``engine.LanePool``): between segments the ended runs' lanes are
# refilled. Shorter segments waste fewer steps of ended runs, longer ones make fewer calls; measured on the
# default map (docs/performance.md section 9).
SEGMENT_STEPS = 200


def _compile_evaluator(fn, spec, cols, piece, cfg, lowered=None):
    """(compiled segment program for ``piece`` lanes, seconds it took). Only shapes are needed: the start
    states' shapes come from ``initial_state``, so this can run before the warm-start walk exists. Sets the
    event ``lowered`` (if given) when the Python part (trace and lowering) is done and XLA's compile (outside the GIL)
    begins."""
    t0 = time.time()
    try:
        params = engine.pad_rows(build_params(spec, cols, slice(0, min(piece, spec.n_runs))), piece)
        # the start states' shapes from one run's trace, with the batch axis added (vmap's trace is ~2x longer)
        one = jax.eval_shape(lambda p: pipeline.initial_state(cfg, p), _row_shapes(params))
        states = jax.tree_util.tree_map(
            lambda x: jax.ShapeDtypeStruct((piece,) + x.shape, x.dtype, weak_type=x.weak_type), one)
        carry = jax.eval_shape(jax.vmap(metrics.observer().init), params, states)
        i = jax.ShapeDtypeStruct((piece,), jnp.int32)
        low = fn.lower(params, states, carry, i)
    finally:
        if lowered is not None:
            lowered.set()
    return low.compile(), time.time() - t0


def _row_shapes(tree):
    """The shapes of one row of a batched tree (leading axis dropped)."""
    return jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype, weak_type=x.weak_type), tree)


def check(spec: Spec, cols):
    """Every check of a sweep that needs its resolved parameters, before anything is compiled; returns all
    runs' parameters (numpy)."""
    all_p = jax.tree_util.tree_map(np.asarray, build_params(spec, cols, slice(None)))
    validate.check(all_p, spec.dt, duration=None if spec.warm_start else spec.duration)
    if spec.warm_start:
        starts = np.asarray(all_p.push.start, float) - spec.warm_start
        if starts.min() < 0:
            raise SpecError(f"sweep.warm_start {spec.warm_start:g} s is longer than the earliest push start "
                            f"({starts.min() + spec.warm_start:g} s)")
    return all_p


def _warm_starts(spec: Spec, all_p, ev, one, progress):
    """``WarmStarts`` of every run of ``all_p`` through the evaluator ``ev`` (``Evaluator.pool_run``) from the
    state at rest ``one`` (numpy), with the checks that the undisturbed walk stands and that no compensator
    would act in it before a push."""
    t_p = time.time()
    grid = ev.seg_cfg.n_steps
    k = int(warm_steps(spec, all_p, grid).max()) // grid + 1  # the states at steps 0, grid, ..., (k - 1) grid
    p1 = jax.tree_util.tree_map(lambda a: a[None], nominal_params(spec))
    states, carries = [jax.tree_util.tree_map(lambda a: a[None], one)], []
    first = np.array([ev.horizon - grid], np.int32)  # each link of the chain runs one segment

    def feed():
        for j in range(k - 1):
            while len(states) <= j:
                yield None
            yield np.array([j]), p1, states[j], first

    def done(ids, carry, s):
        carries.append(carry)
        states.append(s)

    ev.pool_run(feed(), done, with_states=True)
    cat = lambda trees: jax.tree_util.tree_map(lambda *a: np.concatenate(a), *trees)  # noqa: E731
    out = WarmStarts(grid, cat(states), float(max((np.max(c.d_gate_max) for c in carries), default=0.0)))
    if progress:
        print(f"warm start: the undisturbed walk to {(k - 1) * grid * spec.dt:.2f} s simulated in "
              f"{time.time() - t_p:.1f} s", file=sys.stderr)
    if carries:
        carry = cat(carries)
        bad = np.asarray(metrics.ended(carry))
        if bad.any():
            t = float(np.min(np.asarray(carry.m.t_fall)[bad]))
            raise SpecError(f"sweep.warm_start: the undisturbed walk falls or diverges at t = {t:.3f} s, before a "
                            f"push starts; use warm_start = 0 to see it in the results")
    c = all_p.comp
    dead = np.where(np.asarray(c.kind) > 1.5, np.asarray(c.d_boundary), np.asarray(c.d0))
    active = np.asarray(c.kind) > 0.5
    if active.any() and dead[active].min() <= out.d_max:
        raise SpecError(f"sweep.warm_start: the undisturbed walk reaches |d| = {out.d_max:.4f} m, inside which a "
                        f"compensator dead zone of {dead[active].min():g} m would already act before the "
                        f"push; use warm_start = 0")
    return out


def _open_store(out, spec, resume, process_index, process_count):
    """The store, created by process 0 (the others open it once it exists); locked when one process writes."""
    if process_count == 1:
        store = Store(out, spec, resume, FIELDS, DERIVED)
        store.acquire()
        return store
    if process_index == 0:
        store = Store(out, spec, resume, FIELDS, DERIVED)
    multihost_utils.sync_global_devices("jaxbiped-sweep-store-created")
    return store if process_index == 0 else Store(out, spec, True, FIELDS, DERIVED)


def _store_finished(out, spec, resume):
    """True when a resumed store has every chunk done (then nothing needs compiling)."""
    if not (resume and Path(out).exists()):
        return False
    try:
        return bool(Store(out, spec, True, FIELDS, DERIVED).done().all())
    except SpecError:
        return False  # reported when the store is opened


def _run_chunks(spec, store, todo, ev, cols, progress):
    """Run the chunks ``todo`` through the evaluator ``ev`` and store each as soon as all its runs have
    ended (lane compaction runs several chunks at once); returns the number of runs simulated."""
    t_start, state = time.time(), dict(runs=0, chunks=0)
    slices = [slice(i * spec.chunk_size, min((i + 1) * spec.chunk_size, spec.n_runs)) for i in todo]

    def write(k, res):
        store.write_chunk(todo[k], res)
        state["runs"] += slices[k].stop - slices[k].start
        state["chunks"] += 1
        if progress:
            rate = state["runs"] / max(time.time() - t_start, 1e-9)
            left = sum(sl.stop - sl.start for sl in slices) - state["runs"]
            print(f"\rchunk {state['chunks']}/{len(todo)} stored (chunk {todo[k] + 1} of {store.n_chunks}): "
                  f"{rate:7.1f} walks/s, ETA {left / rate:5.0f} s", end="", flush=True, file=sys.stderr)

    lane0, walk0 = ev.lane_steps, ev.walk_steps
    ev.run(cols, slices, write)
    if progress and todo:
        el = max(time.time() - t_start, 1e-9)
        n = state["runs"]
        lanes, walks = ev.lane_steps - lane0, ev.walk_steps - walk0
        print(f"\nsimulated {n} walks in {el:.1f} s ({n / el:.1f} walks/s; {lanes / el / 1e6:.3f} M lane-steps/s, "
              f"{lanes / max(walks, 1):.0%} of the steps of full-length walks)", file=sys.stderr)
    return state["runs"]


class Evaluator:
    """The compiled evaluator of a spec's runs and the inputs of any slice of them: what the sweep runs, and
    what the boundary search runs with other values of the searched parameter in ``cols``.

    Runs go through lane compaction (``engine.LanePool``): a program of one aligned block per device runs
    ``SEGMENT_STEPS`` steps of its lanes, and between segments the lanes of ended runs take pending runs. The
    program is compiled (from shapes alone) in a thread while the inputs are prepared (XLA compiles outside
    the GIL). With ``warm_start``, the undisturbed walk to every run's start is then simulated in the same
    program (``WarmStarts``, ``prepare``), so a sweep compiles one simulation program."""

    def __init__(self, spec: Spec, cols, all_p, n_devices=None, compile_now=True, progress=True):
        self.spec, self.progress = spec, progress
        self.n_dev = len(jax.local_devices()) if n_devices is None else n_devices
        self.warm = spec.warm_start > 0
        cfg = config(spec, all_p)
        self.horizon = cfg.n_steps
        self.seg_cfg = dataclasses.replace(cfg, n_steps=min(SEGMENT_STEPS, cfg.n_steps))
        self.throughput = engine.throughput_bound(spec.n_runs * self.horizon)  # static for the whole sweep
        self.piece, self.n_pieces = engine.lane_shape(spec.chunk_size, self.n_dev, self.throughput, spec.dtype)
        fn = engine.lanes(self.seg_cfg, self.horizon, metrics.observer, self.n_dev, self.throughput, spec.dtype)
        self._compiling = None
        if compile_now:
            pool = concurrent.futures.ThreadPoolExecutor(1)
            lowered = threading.Event()
            self._compiling = pool.submit(_compile_evaluator, fn, spec, cols, self.piece, cfg, lowered)
            pool.shutdown(wait=False)
            # the caller's Python work (the start state, the store) waits for the lowering: both need the GIL,
            # and sharing it slowed each several times over (the store's creation 0.08 -> 2.4 s)
            lowered.wait()
        self._start = engine.jit(jax.vmap(lambda p: pipeline.initial_state(cfg, p)), quick=True)
        self._all_p, self.starts, self.warm_s = all_p, None, 0.0
        self._nominal = self.initial_state(nominal_params(spec)) if self.warm else None  # beside the compile
        self._compiled, self.compile_s = None, 0.0
        self.lane_steps = self.walk_steps = 0

    def initial_state(self, p1):
        """The state at rest at t = 0 (numpy) of one run's parameters ``p1`` (numpy, unbatched)."""
        one = jax.tree_util.tree_map(lambda a: np.asarray(a)[None], p1)
        return jax.tree_util.tree_map(lambda a: np.asarray(a)[0], self._start(one))

    def prepare(self):
        """Wait for the compile and, with ``warm_start``, simulate the start states (``WarmStarts``; once)."""
        self.compiled()
        if self.warm and self.starts is None:
            t = time.time()
            self.starts = _warm_starts(self.spec, self._all_p, self, self._nominal, self.progress)
            self.warm_s = time.time() - t

    def compiled(self):
        """The compiled program (waits for the compile)."""
        if self._compiled is None and self._compiling is not None:
            self._compiled, self.compile_s = self._compiling.result()
        return self._compiled

    def inputs(self, cols, sl):
        """(params, start states) of runs ``sl`` (a slice) of the point table ``cols``, numpy."""
        params = jax.tree_util.tree_map(np.asarray, build_params(self.spec, cols, sl))
        return params, self.start_states(params)

    def start_states(self, params):
        """The start states (numpy, batched) of the runs of the batched ``params`` (numpy): the warm-start
        walk's state before each push, or the state at rest at t = 0."""
        if self.warm:
            self.prepare()
            states = self.starts.of(self.spec, params)
        else:  # padded to a whole chunk: one compile of the start states for every chunk
            n = len(params.push.start)
            start = self._start(engine.pad_rows(params, max(n, self.spec.chunk_size)))
            states = jax.tree_util.tree_map(lambda a: a[:n], start)
        return jax.tree_util.tree_map(np.asarray, states)

    def run(self, cols, slices, on_slice):
        """Simulate the runs of every slice in ``slices`` (run ranges of ``cols``); ``on_slice(k, {metric:
        (runs,) numpy})`` is called for slice k as soon as all its runs have ended."""
        slices = list(slices)
        sizes = np.array([sl.stop - sl.start for sl in slices], int)
        first = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(int)
        owner = np.repeat(np.arange(len(slices)), sizes)  # the slice of each run id (ids count across slices)
        left = sizes.copy()
        got = [{name: np.empty(n, kind) for name, kind in FIELDS.items()} for n in sizes]

        def feed():
            for k, sl in enumerate(slices):
                yield (first[k] + np.arange(sizes[k]),) + self.inputs(cols, sl)

        def done(ids, carry):
            for k in np.unique(owner[ids]):
                mine = owner[ids] == k
                for name in FIELDS:
                    got[k][name][ids[mine] - first[k]] = np.asarray(getattr(carry.m, name))[mine]
                left[k] -= int(mine.sum())
                if left[k] == 0:
                    on_slice(int(k), got[k])

        self.run_lanes(feed(), done)

    def run_lanes(self, feed, on_done, with_states=False):
        """Run every run of ``feed`` through lane compaction (``engine.LanePool.run``: batches of (ids,
        params, states[, first]), numpy, from ``inputs``; it may yield None for "nothing ready yet");
        ``on_done(ids, carry[, states])`` receives the runs as they end. The walks' lane-steps are counted in
        ``lane_steps`` and ``walk_steps`` (the warm start's are not)."""
        self.prepare()
        ended = [0]

        def done(ids, *res):
            ended[0] += len(ids)
            on_done(ids, *res)

        pool = self.pool_run(feed, done, with_states)
        self.lane_steps += pool.lane_steps
        self.walk_steps += ended[0] * self.horizon

    def pool_run(self, feed, on_done, with_states=False):
        """``engine.LanePool.run`` of the compiled program (waits for the compile, not for the warm start);
        returns the pool."""
        pool = engine.LanePool(self.compiled(), self.piece, self.n_pieces, self.horizon, self.seg_cfg.n_steps,
                               fresh_carry, metrics.ended)
        pool.run(feed, on_done, with_states=with_states)
        return pool

    def __call__(self, cols, sl):
        """{metric: (runs,) numpy} of runs ``sl`` of ``cols``."""
        res = {}
        self.run(cols, [sl], lambda k, m: res.update(m))
        return res


def fresh_carry(params, states):
    """The metrics observer's carry of fresh runs (numpy, batched). It depends on the dtype alone
    (``metrics.init``), so it is computed once per dtype: the lane pool asks for it at every refill."""
    n = jax.tree_util.tree_leaves(params)[0].shape[0]
    one = _fresh_one(np.asarray(states.q).dtype.name)
    return jax.tree_util.tree_map(lambda a: np.repeat(a[None], n, axis=0), one)


@functools.lru_cache(maxsize=None)
def _fresh_one(dtype):
    state = types.SimpleNamespace(q=np.zeros(9, dtype))  # what the observer's init reads: the state's dtype
    return jax.tree_util.tree_map(np.asarray, metrics.observer().init(None, state))


def run_sweep(spec: Spec, out, resume=False, progress=True, n_devices=None, process_index=0, process_count=1,
              max_chunks=None, while_compiling=None):
    """Run (or resume) a sweep into the Zarr store ``out``. Returns the xarray Dataset when complete (else None).

    n_devices: local devices to shard each chunk over (default all). process_index / process_count: this
    process's share of the chunks (round robin) when several processes write the same store; only process 0
    finalizes. max_chunks: stop after this many chunks (testing). while_compiling: a function called once
    while XLA compiles the program (outside the GIL), for the caller's own slow Python work (the CLI imports
    matplotlib there). float64 sweeps need jax_enable_x64
    (``engine.require_x64``)."""
    try:
        engine.require_x64(spec.dtype)
    except ValueError as e:
        raise SpecError(f"sweep.dtype = 'float64': {e}")
    if spec.boundary is not None:
        raise SpecError("the file has a [boundary] table: it is a boundary search (jaxbiped boundary), not a sweep")
    cols = point_table(spec)
    all_p = check(spec, cols)
    if process_index == 0 and not resume and Path(out).exists():  # before the compile starts: fail at once
        raise SpecError(f"output {str(out)!r} exists; pass --resume to continue it or choose another path")
    if process_index == 0 and not Path(out).exists():
        check_writable(out)
    work = not _store_finished(out, spec, resume)
    if progress:
        n_dev = len(jax.local_devices()) if n_devices is None else n_devices
        print(f"sweep {spec.name!r}: {spec.n_runs} walks of {spec.duration:g} s ({spec.dtype}, {n_dev} "
              f"device(s)) -> {out}" + ("; compiling its program" if work else ""), file=sys.stderr)
    ev = Evaluator(spec, cols, all_p, n_devices, compile_now=work, progress=progress)
    if while_compiling is not None:
        while_compiling()
    if work:
        # compiled and warm-started ahead of the first chunk, so that compile time and simulation speed are
        # reported apart, and so that a warm start the checks refuse leaves no store behind
        ev.compiled()
        if progress:
            print(f"compiled in {ev.compile_s:.1f} s", file=sys.stderr)
        ev.prepare()
    store = _open_store(out, spec, resume, process_index, process_count)
    try:
        done = store.done()
        todo = [i for i in range(store.n_chunks) if not done[i] and i % process_count == process_index]
        if progress:
            print(f"{store.n_chunks} chunks of {spec.chunk_size}: {int(done.sum())} done before, {len(todo)} to run "
                  f"here", file=sys.stderr)
        todo = todo if max_chunks is None else todo[:max_chunks]
        _run_chunks(spec, store, todo, ev, cols, progress)
        if process_count > 1:  # every process has written its chunks before process 0 assembles the dataset
            multihost_utils.sync_global_devices("jaxbiped-sweep-chunks-done")
        if process_index == 0 and store.done().all():
            store.finalize(cols)
        if process_count > 1:
            multihost_utils.sync_global_devices("jaxbiped-sweep-finalized")
        return open_results(out) if store.done().all() else None
    finally:
        if process_count == 1:
            store.release()
