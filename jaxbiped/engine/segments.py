"""The sweep's segment programs and lane compaction.

``lanes`` compiles the segment program of a sweep (a run continued for a segment of steps from its step
index, its observer's carry carried over), ``LanePool`` runs any number of runs through it with lane
compaction, and ``segment`` is the frozen-at-the-end program of a study that runs in segments with new
parameters between them. Programs are cached per static configuration (``PROGRAMS``), the observer
included: the observer is an argument (the study layer passes ``metrics.observer``), so this module knows
nothing of what a run accumulates.
"""
from __future__ import annotations

import jax
import numpy as np

from jaxbiped import pipeline
from jaxbiped.engine.batching import block_rows, block_shape
from jaxbiped.engine.devices import sharded
from jaxbiped.engine.options import compiler_options

# The compiled programs of ``segment`` and ``lanes`` by their key: ("segment", Config, observer, device count)
# and ("lanes", Config, horizon, observer, device count, throughput, dtype name).
PROGRAMS = {}


def _observer(observer):
    """The ``pipeline.Observer`` of ``observer``: itself, or what the factory returns."""
    return observer if isinstance(observer, pipeline.Observer) else observer()


def _emitters(throughput):
    """The fusion emitters a program is compiled with ("mlir" or "classic", ``options.compiler_options``): part
    of a program's cache key, so that a program compiled under JAXBIPED_EMITTERS=classic is not reused under
    the default."""
    return "mlir" if compiler_options(throughput)["xla_cpu_use_fusion_emitters"] else "classic"


def segment(cfg, observer, n_dev=1):
    """(params, states) -> (states after ``cfg.n_steps`` steps, observer carry), batch-last, blocked and
    sharded like ``lanes``, each run frozen where the observer says it stopped (``pipeline.Observer.stop``):
    the walks of a study that runs in segments with new parameters between them (``study.mfpt``;
    compile-bound, ``options.compiler_options``). observer: a hashable factory of the runs'
    ``pipeline.Observer`` (``metrics.observer``, called when the program is traced) or the Observer itself.
    Cached per (Config, observer, device count, emitters)."""
    key = ("segment", cfg, observer, n_dev, _emitters(False))
    if key not in PROGRAMS:
        PROGRAMS[key] = sharded(lambda p, s: pipeline.simulate(cfg, p, s, _observer(observer),
                                                                batch_last=True)[:2], n_dev)
    return PROGRAMS[key]


def lanes(cfg, horizon, observer, n_dev=1, throughput=False, dtype="float32"):
    """(params, states, carry, i) -> (states, carry): ``cfg.n_steps`` more steps of each lane's run,
    batch-last, sharded over the local devices in blocks (``batching.block_map``); i (lanes,) int32 is each
    lane's step index and carry its observer's carry. observer: a hashable factory of the runs'
    ``pipeline.Observer`` (``metrics.observer``, called when the program is traced) or the Observer itself; the
    cache key holds it, so two observers never share a program. A lane whose run stopped (the observer's
    ``stop``) or reached ``horizon`` steps keeps its carry as it was then; its state goes on to the segment's
    end (``pipeline.simulate(hold=False)``: the pool discards it). The sweep's program (``LanePool`` calls it
    in segments), so a sweep of any size compiles once per static configuration. throughput: compiled for
    throughput (``options.compiler_options``), in blocks for the runs' ``dtype`` (``batching.block_rows``).
    Cached per (Config, horizon, observer, device count, throughput, dtype, emitters)."""
    key = ("lanes", cfg, int(horizon), observer, n_dev, bool(throughput), np.dtype(dtype).name, _emitters(throughput))
    if key not in PROGRAMS:
        def fn(p, s, c, i):
            s, c, _ = pipeline.simulate(cfg, p, s, _observer(observer), batch_last=True, carry=c, start=i,
                                        horizon=int(horizon), hold=False)
            return s, c

        PROGRAMS[key] = sharded(fn, n_dev, throughput=throughput, dtype=dtype)
    return PROGRAMS[key]


def lane_shape(n, n_dev, throughput=False, dtype="float32"):
    """(lanes per call, calls in the pool) of lane compaction for chunks of n runs on n_dev devices: a call
    runs one aligned block per device (``batching.block_shape``), and the pool holds as many blocks as one
    padded chunk (``batching.padded_batch``). On one device (a single CPU device, or a GPU) a call is the
    whole padded chunk."""
    nb, bs = block_shape(-(-n // n_dev), block_rows(n_dev, None, throughput, dtype))
    return n_dev * bs, nb


class LanePool:
    """Lane compaction (docs/performance.md section 9): runs of ``horizon`` steps go through a compiled
    program of ``piece`` lanes (``lanes``) in segments of ``seg_steps`` steps. Between segments the host
    retires the lanes whose runs have ended (``ended`` of their carry, or ``horizon`` reached), reports
    their carries, refills the lanes with pending runs and packs the live lanes into the first of the pool's
    ``n_pieces`` calls; calls without a live lane are skipped. A lane's arithmetic is elementwise, so a run's
    result does not depend on its lane or its neighbours (tests/study/test_lanes.py).

    program: the compiled segment ``(params, states, carry, i) -> (states, carry)`` for ``piece`` lanes.
    init_carry(params, states) -> carry of fresh runs (batched). ended(carry) -> (lanes,) bool: the run has
    ended (fell or diverged: ``metrics.ended`` for the metrics observer's carry). All trees are numpy with a
    leading lane axis."""

    def __init__(self, program, piece, n_pieces, horizon, seg_steps, init_carry, ended):
        self.program, self.piece, self.n_pieces = program, int(piece), int(n_pieces)
        self.horizon, self.seg_steps, self.init_carry, self.ended = int(horizon), int(seg_steps), init_carry, ended
        self.calls = self.lane_steps = 0

    def run(self, feed, on_done, with_states=False):
        """Run every run of ``feed`` (an iterable of (ids (k,) int, params, states) or (ids, params, states,
        first): batches of runs, in order) to its end; ``on_done(ids, carry)`` receives each batch of runs as
        they end (ids (m,), carry rows), and with ``with_states`` ``on_done(ids, carry, states)`` also their
        states at the end of the segment in which they ended (a run's final state where it ends at a segment's
        end, like the warm start's links; ``lanes`` lets an ended run's state go on). first (k,) int: the step
        index each run starts at (default 0); a run ends at step index ``horizon``, so first = horizon - n runs
        n steps (n may exceed the horizon: first < 0).
        The feed may yield None for "nothing ready yet": the pool goes on with its live lanes and asks again
        after the next segment, so a feed can make new runs from the results of ended ones (a run's next
        probe, a sequential search)."""
        feed = iter(feed)
        size = self.piece * self.n_pieces
        pend = None  # (ids, params, states) not yet in a lane
        pool = None  # (params, states, carry) of the lanes
        ids = np.full(size, -1, np.int64)
        step = np.zeros(size, np.int32)
        exhausted = False
        while True:
            free = np.flatnonzero(ids < 0)
            while free.size and not exhausted and (pend is None or pend[0].size < free.size):
                nxt = next(feed, _END)
                exhausted = nxt is _END
                if nxt is None or exhausted:
                    break
                first = np.asarray(nxt[3] if len(nxt) > 3 else np.zeros(len(nxt[0])), np.int32)
                nxt = (np.asarray(nxt[0], np.int64), _host(nxt[1]), _host(nxt[2]), first)
                pend = nxt if pend is None else _cat(pend, nxt)
            if pend is not None and pend[0].size and free.size:
                k = min(free.size, pend[0].size)
                take, pend = _split(pend, k)
                new = (take[1], take[2], _host(self.init_carry(take[1], take[2])))
                if pool is None:  # the first fill: every lane a copy of the first run, ended before it starts
                    pool = _tile(new, size)
                    step[:] = self.horizon
                slots = free[:k]
                _put(pool, slots, new)
                ids[slots], step[slots] = take[0], take[3]
            live = ids >= 0
            if not live.any():
                if exhausted:
                    return
                # the feed waits for results (it yielded None), but no run is left to give one
                raise RuntimeError("LanePool.run: the feed has nothing ready and no run is in flight")
            pool, ids, step, live = self._pack(pool, ids, step, live)
            self._segment(pool, step, live)
            step = np.where(live, np.minimum(step + self.seg_steps, self.horizon), step).astype(np.int32)
            over = live & (np.asarray(self.ended(pool[2])) | (step >= self.horizon))
            if over.any():
                done = np.flatnonzero(over)
                if with_states:
                    on_done(ids[done], _take(pool[2], done), _take(pool[1], done))
                else:
                    on_done(ids[done], _take(pool[2], done))
                ids[done] = -1

    def _pack(self, pool, ids, step, live):
        """(pool, ids, step, live) with the live lanes moved first, in their order, where fewer calls would
        hold them; as given otherwise."""
        busy = live.reshape(self.n_pieces, self.piece).any(1)
        if busy.sum() > -(-live.sum() // self.piece):  # fewer calls would hold them
            order = np.argsort(~live, kind="stable")  # live lanes first, in their order
            pool = _take(pool, order)
            ids, step = ids[order], step[order]
            live = ids >= 0
        return pool, ids, step, live

    def _segment(self, pool, step, live):
        """One segment of every call that holds a live lane: the pool's states and carries updated in place."""
        for c in range(self.n_pieces):
            sl = slice(c * self.piece, (c + 1) * self.piece)
            if not live[sl].any():
                continue
            p, s, carry = (_rows(t, sl) for t in pool)
            s, carry = self.program(p, s, carry, step[sl])
            _assign(pool[1], sl, _host(s))
            _assign(pool[2], sl, _host(carry))
            self.calls += 1
            self.lane_steps += self.piece * self.seg_steps


_END = object()


def _host(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


def _rows(tree, idx):
    return jax.tree_util.tree_map(lambda x: x[idx], tree)


_take = _rows


def _cat(a, b):
    return jax.tree_util.tree_map(lambda x, y: np.concatenate([x, y]), a, b)


def _split(tree, k):
    return _rows(tree, slice(0, k)), _rows(tree, slice(k, None))


def _tile(tree, n):
    return jax.tree_util.tree_map(lambda x: np.repeat(x[:1], n, axis=0), tree)


def _put(pool, idx, rows):
    for dst, src in zip(pool, rows):
        _assign(dst, idx, src)


def _assign(dst, idx, src):
    for d, v in zip(jax.tree_util.tree_leaves(dst), jax.tree_util.tree_leaves(src)):
        d[idx] = v
