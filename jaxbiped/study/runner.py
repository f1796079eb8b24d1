"""The sweep runner: a parsed ``Spec`` -> chunks of closed-loop walks through the engine's compiled evaluator
-> the result store, resumable.

``run_sweep`` checks every input first (nothing is compiled for a bad sweep), compiles the evaluator once per
static configuration (in a thread, beside the warm-start walk), then runs the chunks that are not done yet
through lane compaction (``Evaluator.run``, ``engine.LanePool``: the lanes of ended walks take pending ones),
writing each chunk to the store as soon as all its walks have ended (an interrupted sweep loses only the
chunks that still had walks running: the pool holds one chunk's worth of walks). With ``warm_start`` (only
push and compensator parameters vary) the undisturbed walk is simulated once and each run starts from its
state ``warm_start`` seconds before its push. Several processes may share the chunks (``jax.distributed``);
process 0 writes the labeled dataset.
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import sys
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
from jaxbiped.study.store import Store, open_results

# The per-run results stored (bool or float) and what the labeled dataset derives from them.
FIELDS = {m: (bool if m in metrics.BOOLEAN else "f8") for m in metrics.FIELDS}
DERIVED = {"success": lambda a: metrics.success(a["fell"], a["diverged"]).astype("f8")}


def config(spec: Spec, params=None) -> pipeline.Config:
    """The run configuration of a sweep's evaluator (one compile per such value). params: the sweep's batched
    Params (all runs) or None (everything compiled in): see ``step_options``."""
    return pipeline.Config(dt=spec.dt, n_steps=int(round(spec.duration / spec.dt)), record_every=1,
                           **step_options(params))


def step_options(params) -> dict:
    """The static code options of the step (``StepConfig``) that the runs of the batched ``params`` need:
    the baselines' code (``recovery``) only if a run uses comp.dcm or comp.footstep, the compensator's
    refinements (``refinements``) only if a run uses comp.trigger 3 or comp.sign_rule 1, the ground's shape
    (``terrain``) only if a run's ground has one (static where it must be: a sweep of none and quintic on
    flat ground does not pay for them). params None: everything on."""
    if params is None:
        return dict(recovery=True, refinements=True, terrain=True)
    return dict(recovery=uses_recovery(params), refinements=uses_refinements(params), terrain=uses_terrain(params))


def uses_recovery(params) -> bool:
    """Whether any run of the batched ``params`` uses a push-recovery baseline (comp.dcm or comp.footstep)."""
    return bool(np.any(np.asarray(params.comp.dcm) > 0.5) or np.any(np.asarray(params.comp.footstep) > 0.5))


def uses_terrain(params) -> bool:
    """Whether the ground of any run of the batched ``params`` has a shape (slope, step or bump): otherwise
    the contact takes it as flat (``StepConfig.terrain``)."""
    g = params.ground
    return bool(any(np.any(np.asarray(x) != 0.0) for x in (g.slope, g.step_height, g.bump_height)))


def uses_refinements(params) -> bool:
    """Whether any run of the batched ``params`` uses the braking-aware trigger (comp.trigger 3) or the
    whole-body sign rule (comp.sign_rule 1)."""
    return bool(np.any(np.asarray(params.comp.trigger) > 2.5) or np.any(np.asarray(params.comp.sign_rule) > 0.5))


def nominal_prefix(spec: Spec, n_steps):
    """The walk without push and compensator, from standing: (states, d_max) with states a State whose leaves
    have a leading axis of n_steps (the state at t = i dt, before step i) and d_max the largest |d| in the
    compensator's gate (``metrics.deviation_observer``)."""
    dtype = jnp.float64 if spec.dtype == "float64" else jnp.float32
    base = set_path(set_path(resolved_defaults(spec), "push.force", 0.0), "comp.kind", 0.0)
    base = pipeline.canonical(base, dtype)
    cfg = pipeline.Config(dt=spec.dt, n_steps=max(int(n_steps), 1), record_every=1, **step_options(base))

    @functools.partial(engine.jit, quick=True)  # one walk, run once: compile time is what it costs
    def run(p):
        _, dev, states = pipeline.simulate(cfg, p, pipeline.initial_state(cfg, p), metrics.deviation_observer(),
                                           record=lambda s, out: s)
        return states, dev.d_max

    states, d_max = run(base)
    return jax.tree_util.tree_map(np.asarray, states), float(d_max)


def _warm_states(spec, params, states):
    """Start states (batched) of the runs in ``params``: the nominal walk's state warm_start before each push."""
    idx = np.rint((np.asarray(params.push.start, float) - spec.warm_start) / spec.dt).astype(int)
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a[idx]), states)


# Steps per segment of lane compaction (``engine.LanePool``): between segments the ended runs' lanes are
# refilled. Shorter segments waste fewer steps of ended runs, longer ones make fewer calls; measured on the
# default map (docs/performance.md section 11).
SEGMENT_STEPS = 200


def _compile_evaluator(fn, spec, cols, piece, cfg):
    """(compiled segment program for ``piece`` lanes, seconds it took). Only shapes are needed: the start
    states' shapes come from ``initial_state``, so this can run before the warm-start walk exists."""
    t0 = time.time()
    params = engine.pad_rows(build_params(spec, cols, slice(0, min(piece, spec.n_runs))), piece)
    states = jax.eval_shape(jax.vmap(lambda p: pipeline.initial_state(cfg, p)), params)
    carry = jax.eval_shape(jax.vmap(metrics.observer().init), params, states)
    i = jax.ShapeDtypeStruct((piece,), jnp.int32)
    return fn.lower(params, states, carry, i).compile(), time.time() - t0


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


def _warm_prefix(spec: Spec, all_p, progress):
    """The undisturbed walk to the latest warm start, with the check that no compensator acts in it."""
    starts = np.asarray(all_p.push.start, float) - spec.warm_start
    t_p = time.time()
    prefix, d_max = nominal_prefix(spec, int(np.rint(starts.max() / spec.dt)) + 1)
    if progress:
        print(f"warm start: the undisturbed walk to {starts.max():.2f} s simulated in {time.time() - t_p:.1f} s "
              f"(compile included)", file=sys.stderr)
    c = all_p.comp
    dead = np.where(np.asarray(c.kind) > 1.5, np.asarray(c.d_boundary), np.asarray(c.d0))
    active = np.asarray(c.kind) > 0.5
    if active.any() and dead[active].min() <= d_max:
        raise SpecError(f"sweep.warm_start: the undisturbed walk reaches |d| = {d_max:.4f} m, inside which a "
                        f"compensator dead zone of {dead[active].min():g} m would already act before the "
                        f"push; use warm_start = 0")
    return prefix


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
    program is compiled (from shapes alone) in a thread while the warm-start walk compiles and runs: XLA
    compiles outside the GIL, and the two compilations are most of a small sweep's time."""

    def __init__(self, spec: Spec, cols, all_p, n_devices=None, compile_now=True, progress=True):
        self.spec, self.progress = spec, progress
        self.n_dev = len(jax.local_devices()) if n_devices is None else n_devices
        self.piece, self.n_pieces = engine.lane_shape(spec.chunk_size, self.n_dev)
        self.warm = spec.warm_start > 0
        cfg = config(spec, all_p)
        self.horizon = cfg.n_steps
        self.seg_cfg = dataclasses.replace(cfg, n_steps=min(SEGMENT_STEPS, cfg.n_steps))
        fn = engine.lanes(self.seg_cfg, self.horizon, self.n_dev)
        self._compiling = None
        if compile_now:
            pool = concurrent.futures.ThreadPoolExecutor(1)
            self._compiling = pool.submit(_compile_evaluator, fn, spec, cols, self.piece, cfg)
            pool.shutdown(wait=False)
        self.prefix = _warm_prefix(spec, all_p, progress) if self.warm else None
        self._start = None if self.warm else engine.jit(jax.vmap(lambda p: pipeline.initial_state(cfg, p)),
                                                         quick=True)
        self._compiled, self.compile_s = None, 0.0
        self.lane_steps = self.walk_steps = 0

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
            states = _warm_states(self.spec, params, self.prefix)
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

    def run_lanes(self, feed, on_done):
        """Run every run of ``feed`` through lane compaction (``engine.LanePool.run``: batches of (ids,
        params, states), numpy, from ``inputs``; it may yield None for "nothing ready yet");
        ``on_done(ids, carry)`` receives the runs as they end."""
        pool = engine.LanePool(self.compiled(), self.piece, self.n_pieces, self.horizon, self.seg_cfg.n_steps,
                               _fresh_carry)
        ended = [0]

        def done(ids, carry):
            ended[0] += len(ids)
            on_done(ids, carry)

        pool.run(feed, done)
        self.lane_steps += pool.lane_steps
        self.walk_steps += ended[0] * self.horizon

    def __call__(self, cols, sl):
        """{metric: (runs,) numpy} of runs ``sl`` of ``cols``."""
        res = {}
        self.run(cols, [sl], lambda k, m: res.update(m))
        return res


def _fresh_carry(params, states):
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
              max_chunks=None):
    """Run (or resume) a sweep into the Zarr store ``out``. Returns the xarray Dataset when complete (else None).

    n_devices: local devices to shard each chunk over (default all). process_index / process_count: this
    process's share of the chunks (round robin) when several processes write the same store; only process 0
    finalizes. max_chunks: stop after this many chunks (testing). float64 sweeps need jax_enable_x64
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
    ev = Evaluator(spec, cols, all_p, n_devices, compile_now=not _store_finished(out, spec, resume),
                   progress=progress)
    store = _open_store(out, spec, resume, process_index, process_count)
    try:
        done = store.done()
        todo = [i for i in range(store.n_chunks) if not done[i] and i % process_count == process_index]
        if progress:
            print(f"sweep {spec.name!r}: {spec.n_runs} walks of {spec.duration:g} s in {store.n_chunks} chunks of "
                  f"{spec.chunk_size} ({spec.dtype}, {ev.n_dev} device(s)) -> {out}; {int(done.sum())} chunks "
                  f"done before, {len(todo)} to run here", file=sys.stderr)
        todo = todo if max_chunks is None else todo[:max_chunks]
        # compiled ahead of the first chunk, so that compile time and simulation speed are reported apart
        if todo:
            ev.compiled()
            if progress:
                print(f"compiled in {ev.compile_s:.1f} s" + (" (alongside the warm start)" if ev.warm else ""),
                      file=sys.stderr)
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
