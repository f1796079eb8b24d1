"""The engine: how the simulation programs are compiled and fed, apart from what they compute.

* XLA options of every top-level program (``jit``, ``XLA_OPTIONS``);
* blocks and alignment: a batch is run in equal blocks of aligned rows (``block_shape``, ``block_map``,
  ``padded_batch``), padded by repeating its last run (``pad_rows``, the one padding);
* several local devices (one XLA CPU device per core, ``cpu_devices_flag``): one program replicated on them
  (``Replicated``), run in ``Pieces``;
* the sweep's segment program and lane compaction (``lanes``, ``LanePool``), cached per static configuration;
* JAX's persistent compilation cache (``compilation_cache_dir``, ``enable_compilation_cache``);
* the float64 switch (``require_x64``).

Process-wide settings (XLA flags, devices, x64, the compilation cache) are applied only by ``jaxbiped.cli``;
the functions here compute what they should be. Measurements behind each choice: docs/performance.md.
"""
from __future__ import annotations

import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
try:  # private (a program of several replicas: JAX's API compiles partitioned ones only); without them, SPMD
    from jax._src import compiler
    from jax._src.lib import xla_client as xc
except ImportError:
    compiler = xc = None
from jax.sharding import Mesh, PartitionSpec as P

from jaxbiped import metrics, pipeline
from jaxbiped.errors import UsageError


# XLA compile options of the jitted simulation programs (per compilation, never the global XLA_FLAGS). Two
# choices of the CPU backend's code generation, by what a program's wall time is made of:
# * compile-bound programs (a study of seconds of simulation, e.g. the default map: its compile is most of its
#   wall time) use the classic fusion emitters (``XLA_OPTIONS``): the step compiles in ~12 s instead of ~18 s;
# * throughput-bound programs (the benchmark, a sweep of at least ``THROUGHPUT_LANE_STEPS`` lane-steps) use
#   XLA's default, MLIR fusion emitters (``THROUGHPUT_OPTIONS``), which vectorize the step's elementwise
#   kernels better: the step runs ~1.2x faster in float32, ~1.08x in float64 (docs/performance.md section 17).
# All accuracy tests pass either way; outcomes at the fall boundary can differ at round-off level, as between
# chunk sizes (docs/performance.md). The option is a CPU code-generation choice, ignored by other backends.
# JAXBIPED_EMITTERS=classic or =mlir makes every program use one of them (JAXBIPED_XLA_DEFAULTS=1: mlir).
XLA_OPTIONS = {"xla_cpu_use_fusion_emitters": False}
THROUGHPUT_OPTIONS = {"xla_cpu_use_fusion_emitters": True}
THROUGHPUT_LANE_STEPS = 2e8  # ~90 s of simulation on 2 cores: where the faster step repays the longer compile


def compiler_options(throughput=False):
    """The XLA options of a program (a dict): ``XLA_OPTIONS`` for a compile-bound program,
    ``THROUGHPUT_OPTIONS`` for a throughput-bound one, unless JAXBIPED_EMITTERS (classic, mlir) or
    JAXBIPED_XLA_DEFAULTS=1 (mlir) chooses for every program."""
    forced = os.environ.get("JAXBIPED_EMITTERS") or ("mlir" if os.environ.get("JAXBIPED_XLA_DEFAULTS") else "")
    if forced not in ("", "classic", "mlir"):
        raise UsageError(f"JAXBIPED_EMITTERS must be classic or mlir, not {forced!r}")
    mlir = forced == "mlir" or (throughput and forced != "classic")
    return dict(THROUGHPUT_OPTIONS if mlir else XLA_OPTIONS)


def throughput_bound(lane_steps):
    """Whether a study of ``lane_steps`` lane-steps compiles its program for throughput (``compiler_options``)."""
    return lane_steps >= THROUGHPUT_LANE_STEPS


# A program that runs once and briefly (the warm-start walk: one run) spends most of its time compiling. LLVM's
# optimizations off halve that and make it run ~3x slower (docs/performance.md section 5); the arithmetic is
# the same IEEE arithmetic (no fast-math at either level).
QUICK_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def jit(fun, quick=False, throughput=False, **kwargs):
    """``jax.jit`` with the package's compiler options (``compiler_options(throughput)``), for top-level
    programs only (JAX refuses compiler options on a jit nested in another). quick: also ``QUICK_COMPILE``,
    for a program that runs once and briefly."""
    options = compiler_options(throughput)
    if quick:
        options.update(QUICK_COMPILE)
    return jax.jit(fun, compiler_options=options or None, **kwargs)



def pad_rows(tree, n):
    """Pad the leading (batch) axis of every leaf to n rows by repeating the last run (a padded run is a real
    run whose result is dropped: no NaN, no extra compile for a ragged batch)."""
    def f(x):
        k = x.shape[0]
        return x if k == n else jnp.concatenate([x, jnp.repeat(x[-1:], n - k, axis=0)], 0)

    return jax.tree_util.tree_map(f, tree)


def require_x64(dtype):
    """Raise ValueError unless ``dtype`` ("float32"/"float64") can be simulated in this process: float64
    needs ``jax_enable_x64``, a process-wide switch that ``jaxbiped.cli`` sets (in Python:
    ``jax.config.update("jax_enable_x64", True)`` before anything else)."""
    if str(dtype) == "float64" and not jax.config.jax_enable_x64:
        raise ValueError("float64 needs jax_enable_x64: call jax.config.update('jax_enable_x64', True) first "
                         "(the CLI does so for --float64 and float64 sweeps)")


# Runs per block of a sharded program's batch (per device): a device's share of a batch is run as a sequence of
# blocks of at most this many runs, each block's whole rollout at once, so that the step's ~250 intermediate
# arrays stay in cache. Measured with the replicated program (``Replicated``), batch 4096 float32 on 2 devices,
# the block's rows in brackets (docs/performance.md section 16): 128 [128] 1.65 M env-steps/s, 256 [256] 1.97 M,
# 320 [320] 2.00 M, 384 [352] 2.10 M, 448 [416] 2.18 M, 512 [512] 1.53 M, 1024 [1024] 0.96 M; with rows that are
# not a power of two (``block_shape``) 384 [352] 2.02 M, 544 [544] 2.00 M, 704 [704] 2.06 M, 1100 [1056] 2.02 M:
# past ~350 rows the size hardly matters. float64: 384 [352] 1.12-1.22 M.
BLOCK = 384
# The block of a throughput-bound program (``compiler_options``: the MLIR emitters, whose faster kernels make
# a block's fixed per-kernel cost count more), by dtype: measured in one process, batch 4096 on 2 devices,
# against 384: float32 704 1.058x, 1056 1.040x, 2048 0.943x; float64 704 0.934x, 256 0.914x
# (docs/performance.md section 17).
THROUGHPUT_BLOCK = {"float32": 704, "float64": 384}
# Rows per block are rounded up to a multiple of this where that pads by at most 1/8: XLA's CPU loops then
# have no remainder, and each of the step's ~270 kernels compiles to a vector loop alone, without the
# vectorized epilogue and scalar remainder loops LLVM emits for an odd trip count. Measured on the default
# map's program (2 devices, 510 -> 512 rows each): XLA compile 5.84 -> ~5.0 s, run the same.
ALIGN = 32


UNBLOCKED = 1 << 62  # the block of a share run whole


def block_shape(n, block=BLOCK, align=ALIGN):
    """(number of blocks, rows per block) in which ``block_map`` runs a batch of n runs: the fewest blocks
    of at most ``block`` rows, of equal size, rounded up to a multiple of ``align`` rows where that pads by
    at most n / 8 and stays within ``block``; in blocks of a bounded size (the CPU devices' blocks, not a
    share run whole) a power of two of 256 rows or more is rounded up once more (to 288, 544, ...) where that
    pads by at most n / 8 too. Why: the step's ~250 arrays of one block then start a power of two of bytes
    apart and compete for the same cache sets; measured, blocks of 512 rows ran 1.30 M env-steps/s where 544
    ran 2.08 M (float32, batch 4096, docs/performance.md section 16)."""
    nb = -(-n // block)
    bs = -(-n // nb)
    aligned = -(-bs // align) * align
    if aligned <= block and 8 * (nb * aligned - n) <= n:
        bs = aligned
    if block < UNBLOCKED and bs >= 256 and bs & (bs - 1) == 0 and 8 * (nb * (bs + align) - n) <= n:
        bs += align
    return nb, bs


def block_map(fn, block=BLOCK, align=ALIGN, batched=False):
    """A function of batched arguments (leading axis n, any n) that runs ``fn`` (per run) vmapped over blocks
    of at most ``block`` runs, one block after the other (``lax.map``); n is padded to a whole number of
    equal blocks (of rows a multiple of ``align`` where cheap: ``block_shape``) by repeating the last run,
    and the padding is dropped from the result. batched: ``fn`` already takes and returns a leading batch
    axis (it is not vmapped here)."""

    vfn = fn if batched else jax.vmap(fn)

    def run(*args):
        n = jax.tree_util.tree_leaves(args)[0].shape[0]
        nb, bs = block_shape(n, block, align)
        if nb * bs == n and nb == 1:
            return vfn(*args)

        args = pad_rows(args, nb * bs)
        if nb == 1:
            return jax.tree_util.tree_map(lambda y: y[:n], vfn(*args))
        out = jax.lax.map(lambda a: vfn(*a), jax.tree_util.tree_map(lambda x: x.reshape((nb, bs) + x.shape[1:]), args))
        return jax.tree_util.tree_map(lambda y: y.reshape((nb * bs,) + y.shape[2:])[:n], out)

    return run


# JAX's compiler entry points that ``Replicated`` needs (private: a JAX without them takes the SPMD path)
_REPLICAS = hasattr(compiler, "get_compile_options") and hasattr(compiler, "compile_or_get_cached") and xc is not None


def _on_cpu(platform=None):
    return (platform or jax.local_devices()[0].platform) == "cpu"


def _block_rows(n_dev, platform=None, throughput=False, dtype="float32"):
    # Blocks only with one CPU device per core: a single device spreads every kernel over all cores, and blocks
    # of 512 make those kernels too small (measured, batch 4096 float32 on one device: 1.10 M unblocked, 0.94 M
    # in blocks); an accelerator runs its whole share at once.
    if not (n_dev > 1 and _on_cpu(platform)):
        return UNBLOCKED
    return THROUGHPUT_BLOCK.get(np.dtype(dtype).name, BLOCK) if throughput else BLOCK


def padded_batch(n, n_dev):
    """The batch n runs are padded to before a sharded program of ``n_dev`` devices runs them (``segment``):
    a whole number of equal per-device shares, each a whole number of aligned blocks (``block_shape``), so
    that the program itself pads nothing (padding inside it cost ~0.2 s of compile)."""
    nb, bs = block_shape(-(-n // n_dev), _block_rows(n_dev))
    return n_dev * nb * bs


def _sharded(fn, n_dev, platform=None, throughput=False, dtype="float32"):
    """The batch function ``fn`` (leading batch axes in and out) jitted and, with n_dev > 1, split over the
    local devices, one share per device. On CPU devices (one per core) each share runs in blocks, as one
    program replicated on the devices (``Replicated``, results on the host); on accelerators (``platform``:
    the local devices' by default) the shares run whole, as one SPMD program whose arguments and results stay
    on the devices (``shard_map``; also on CPU devices if this JAX lacks what ``Replicated`` needs).
    throughput: compiled for throughput (``compiler_options``), in blocks for ``dtype`` (``THROUGHPUT_BLOCK``)."""
    block = _block_rows(n_dev, platform, throughput, dtype)
    fn = block_map(fn, block, batched=True)
    if n_dev <= 1:
        return jit(fn, throughput=throughput)
    devices = jax.local_devices()[:n_dev]
    if _on_cpu(platform) and _REPLICAS:
        return Pieces(Replicated(fn, devices, throughput), n_dev, block)
    mesh = Mesh(np.array(devices), ("batch",))
    return jit(jax.shard_map(fn, mesh=mesh, in_specs=P("batch"), out_specs=P("batch"), check_vma=False),
               throughput=throughput)


def segment(cfg, n_dev=1):
    """(params, states) -> (states after ``cfg.n_steps`` steps, metrics accumulator), batch-last, blocked and
    sharded like ``lanes``, each run frozen at its first fall: the walks of a study that runs in
    segments with new parameters between them (``study.mfpt``; compile-bound, ``compiler_options``). Cached
    per (Config, device count)."""
    key = ("segment", cfg, n_dev)
    if key not in _EVAL_CACHE:
        _EVAL_CACHE[key] = _sharded(lambda p, s: pipeline.simulate(cfg, p, s, metrics.observer(),
                                                                   batch_last=True)[:2], n_dev)
    return _EVAL_CACHE[key]


def lanes(cfg, horizon, n_dev=1, throughput=False, dtype="float32"):
    """(params, states, carry, i) -> (states, carry): ``cfg.n_steps`` more steps of each lane's run,
    batch-last, sharded over the local devices in blocks (``block_map``); i (lanes,) int32 is each lane's step
    index and carry its metrics observer's carry (``metrics.observer``). A lane whose run fell, diverged or
    reached ``horizon`` steps keeps its carry as it was then; its state goes on to the segment's end
    (``pipeline.simulate(hold=False)``: the pool discards it). The sweep's program (``LanePool`` calls it in
    segments), so a sweep of any size compiles once per static configuration. throughput: compiled for
    throughput (``compiler_options``), in blocks for the runs' ``dtype`` (``THROUGHPUT_BLOCK``). Cached per
    (Config, horizon, device count, throughput, dtype)."""
    key = ("lanes", cfg, int(horizon), n_dev, bool(throughput), np.dtype(dtype).name)
    if key not in _EVAL_CACHE:
        def fn(p, s, c, i):
            s, c, _ = pipeline.simulate(cfg, p, s, metrics.observer(), batch_last=True, carry=c, start=i,
                                        horizon=int(horizon), hold=False)
            return s, c

        _EVAL_CACHE[key] = _sharded(fn, n_dev, throughput=throughput, dtype=dtype)
    return _EVAL_CACHE[key]


def lane_shape(n, n_dev, throughput=False, dtype="float32"):
    """(lanes per call, calls in the pool) of lane compaction for chunks of n runs on n_dev devices: a call
    runs one aligned block per device (``block_shape``), and the pool holds as many
    blocks as one padded chunk (``padded_batch``). On one device (a single CPU device, or a GPU) a call is the
    whole padded chunk."""
    nb, bs = block_shape(-(-n // n_dev), _block_rows(n_dev, None, throughput, dtype))
    return n_dev * bs, nb


class LanePool:
    """Lane compaction (docs/performance.md section 11): runs of ``horizon`` steps go through a compiled
    program of ``piece`` lanes (``lanes``) in segments of ``seg_steps`` steps. Between segments the host
    retires the lanes whose runs have ended (fell, diverged or reached ``horizon``: ``metrics.ended``), reports
    their carries, refills the lanes with pending runs and packs the live lanes into the first of the pool's
    ``n_pieces`` calls; calls without a live lane are skipped. A lane's arithmetic is elementwise, so a run's
    result does not depend on its lane or its neighbours (tests/study/test_lanes.py).

    program: the compiled segment ``(params, states, carry, i) -> (states, carry)`` for ``piece`` lanes.
    init_carry(params, states) -> carry of fresh runs (batched). All trees are numpy with a leading lane
    axis."""

    def __init__(self, program, piece, n_pieces, horizon, seg_steps, init_carry):
        self.program, self.piece, self.n_pieces = program, int(piece), int(n_pieces)
        self.horizon, self.seg_steps, self.init_carry = int(horizon), int(seg_steps), init_carry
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
            busy = live.reshape(self.n_pieces, self.piece).any(1)
            if busy.sum() > -(-live.sum() // self.piece):  # fewer calls would hold them
                order = np.argsort(~live, kind="stable")  # live lanes first, in their order
                pool = _take(pool, order)
                ids, step = ids[order], step[order]
                live = ids >= 0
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
            step = np.where(live, np.minimum(step + self.seg_steps, self.horizon), step).astype(np.int32)
            over = live & (np.asarray(metrics.ended(pool[2])) | (step >= self.horizon))
            if over.any():
                done = np.flatnonzero(over)
                if with_states:
                    on_done(ids[done], _take(pool[2], done), _take(pool[1], done))
                else:
                    on_done(ids[done], _take(pool[2], done))
                ids[done] = -1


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


class Packing:
    """How a tree of batched leaves (leading axis: rows) travels as one (rows, width) array per dtype: a
    leaf's trailing axes are flattened into consecutive columns of its dtype's array. One transfer per dtype
    instead of one per leaf: a segment's ~120 parameter, state and carry leaves took ~10 ms of host time per
    block to move one by one (docs/performance.md section 15)."""

    def __init__(self, tree):
        leaves, self.treedef = jax.tree_util.tree_flatten(tree)
        self.shapes = [tuple(x.shape[1:]) for x in leaves]
        self.dtypes = sorted({np.dtype(x.dtype).name for x in leaves})
        self.slots, width = [], dict.fromkeys(self.dtypes, 0)
        for x, sh in zip(leaves, self.shapes):
            k, w = np.dtype(x.dtype).name, int(np.prod(sh, dtype=int))
            self.slots.append((self.dtypes.index(k), width[k], w))
            width[k] += w
        self.widths = [width[k] for k in self.dtypes]

    def specs(self, rows):
        return tuple(jax.ShapeDtypeStruct((rows, w), k) for k, w in zip(self.dtypes, self.widths))

    def pack(self, tree, xp=np):
        """The per-dtype arrays (numpy with xp=np, traced with xp=jnp) of ``tree``."""
        leaves = self.treedef.flatten_up_to(tree)
        cols = [[] for _ in self.dtypes]
        for x, (d, _, w) in zip(leaves, self.slots):
            cols[d].append(xp.reshape(x, (x.shape[0], w)))
        return tuple(xp.concatenate(c, axis=1) if len(c) > 1 else c[0] for c in cols)

    def unpack(self, bufs):
        """The tree of ``pack``'s arrays (column views of them, for numpy)."""
        leaves = [bufs[d][:, o:o + w].reshape((bufs[d].shape[0],) + sh)
                  for (d, o, w), sh in zip(self.slots, self.shapes)]
        return self.treedef.unflatten(leaves)


class Replicated:
    """A batch function (leading batch axis in and out) run as one program per device, each on its share of
    the batch: the program is compiled once for one share, as an XLA program of n_dev replicas (no
    partitioning), and each call runs the replicas at once, replica k on rows [k n / n_dev, (k + 1) n / n_dev).

    Arguments and results travel packed, one array per dtype (``Packing``), and results come back as numpy.
    Why not ``shard_map`` on CPU devices: the runs never communicate, yet XLA's partitioner passes (Shardy,
    SPMD partitioning) took ~0.5 s of the sweep program's compile, and the packed replicas run the map's
    segments ~16 % faster (docs/performance.md sections 15 and 16). JAX's persistent compilation cache holds
    the program as it holds a ``jax.jit`` one. ``lower(*args).compile()`` and calling work as on a
    ``jax.jit`` function (a call compiles once per input shapes; a batch that does not split evenly is an
    error). The compiled object answers ``as_text`` and ``cost_analysis`` (of one replica) and has
    ``dispatch``/``finish`` to start several calls before waiting for any."""

    def __init__(self, fn, devices, throughput=False):
        self.fn, self.devices, self.throughput = fn, list(devices), throughput
        self.mesh = Mesh(np.array(self.devices), ("batch",))
        self._compiled = {}

    def lower(self, *args):
        n, k = jax.tree_util.tree_leaves(args)[0].shape[0], len(self.devices)
        if n % k:
            raise ValueError(f"Replicated: a batch of {n} does not split over {k} devices")
        share = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct((n // k,) + x.shape[1:], x.dtype), args)
        pin, pout = Packing(share), []

        def run(*bufs):  # (JAX names the program and its cache entry after this function: jit_run)
            out = self.fn(*pin.unpack(bufs))
            pout.append(Packing(out))  # the results' layout, from this one trace (no second trace for it)
            return pout[-1].pack(out, jnp)

        # every buffer kept (a jit drops unused arguments from its program), so the replicas take them as given
        lowered = jit(run, keep_unused=True).lower(*pin.specs(n // k))
        return _ReplicatedLowered(lowered, self, pin, pout[-1])

    def __call__(self, *args):
        key = jax.tree_util.tree_structure(args), tuple((x.shape, x.dtype) for x in jax.tree_util.tree_leaves(args))
        if key not in self._compiled:
            self._compiled[key] = self.lower(*args).compile()
        return self._compiled[key](*args)


class _ReplicatedLowered:
    def __init__(self, lowered, rep, pin, pout):
        self.lowered, self.rep, self.pin, self.pout = lowered, rep, pin, pout

    def as_text(self):
        return self.lowered.as_text()

    def compile(self):
        devices = self.rep.devices
        backend = devices[0].client
        options = compiler.get_compile_options(
            num_replicas=len(devices), num_partitions=1, device_assignment=np.array([[d.id] for d in devices]),
            env_options_overrides=compiler_options(self.rep.throughput) or None,
            backend=backend)
        options.executable_build_options.use_spmd_partitioning = False
        exe = compiler.compile_or_get_cached(backend, self.lowered.compiler_ir("stablehlo"), np.array(devices),
                                             options, [], xc.DeviceList(tuple(devices)))
        return _ReplicatedCompiled(exe, self)


class _ReplicatedCompiled:
    def __init__(self, exe, lowered):
        self.exe, self.pin, self.pout = exe, lowered.pin, lowered.pout
        self.sharding = jax.sharding.NamedSharding(lowered.rep.mesh, P("batch"))

    def __call__(self, *args):
        """The results (numpy) of the batch ``args`` (numpy or arrays, the tree and shapes compiled for)."""
        return self.finish(self.dispatch(*args))

    def dispatch(self, *args):
        """Start the program on ``args`` and return at once (``finish`` waits for the results): a caller with
        several batches dispatches them all before it waits, so that the host's work overlaps the devices'."""
        bufs = jax.device_put(self.pin.pack(jax.tree_util.tree_map(np.asarray, args)), self.sharding)
        return self.exe.execute_sharded(list(bufs)).disassemble_into_single_device_arrays()

    def finish(self, outs):
        return self.pout.unpack([np.concatenate([np.asarray(a) for a in per_device]) for per_device in outs])

    def as_text(self):
        return self.exe.hlo_modules()[0].to_string()

    def cost_analysis(self):
        return self.exe.cost_analysis()


class Pieces:
    """A jitted batch function run as consecutive calls of one compiled program for a single block per
    device, where a batch would need several (n_dev x nb x bs rows, ``block_shape``): the program is then the
    same for every batch size, and it compiles without ``block_map``'s loop over blocks, whose per-block
    copies of the ~160 parameter and state leaves (the inner scan's operands) were ~80 more kernels and
    +0.5 s of compile (measured at batch 4096: 5.1 -> 4.6 s; the run 3 % slower at 300 steps per call, from
    the host-side slicing and the extra calls). Batches that do not split evenly fall back to the loop inside
    one program. ``lower(*args).compile()`` and calling work as on a ``jax.jit`` function (a call compiles
    once per input shapes); the compiled object also answers ``as_text`` and ``cost_analysis`` (of one piece)."""

    def __init__(self, jitted, n_dev, block):
        self.jitted, self.n_dev, self.block = jitted, n_dev, block
        self._compiled = {}

    def _piece(self, args):

        n = jax.tree_util.tree_leaves(args)[0].shape[0]
        if n % self.n_dev:
            return None, 1
        nb, bs = block_shape(n // self.n_dev, self.block)
        piece = self.n_dev * bs
        return (piece, nb) if nb > 1 and nb * piece == n else (None, 1)

    def lower(self, *args):

        piece, nb = self._piece(args)
        if piece is None:
            return self.jitted.lower(*args)
        one = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct((piece,) + x.shape[1:], x.dtype), args)
        return _PiecesLowered(self.jitted.lower(*one), piece, nb)

    def __call__(self, *args):

        piece, _ = self._piece(args)
        if piece is None:
            return self.jitted(*args)  # jax.jit's own cache
        key = jax.tree_util.tree_structure(args), tuple((x.shape, x.dtype) for x in jax.tree_util.tree_leaves(args))
        if key not in self._compiled:
            self._compiled[key] = self.lower(*args).compile()
        return self._compiled[key](*args)


class _PiecesLowered:
    def __init__(self, lowered, piece, nb):
        self.lowered, self.piece, self.nb = lowered, piece, nb

    def compile(self):
        return _PiecesCompiled(self.lowered.compile(), self.piece, self.nb)


class _PiecesCompiled:
    def __init__(self, compiled, piece, nb):
        self.compiled, self.piece, self.nb = compiled, piece, nb

    def __call__(self, *args):

        p = self.piece
        args = jax.tree_util.tree_map(np.asarray, args)  # host views: slicing them is free (CPU arrays share memory)
        pieces = [jax.tree_util.tree_map(lambda x: x[k * p:(k + 1) * p], args) for k in range(self.nb)]
        if isinstance(self.compiled, _ReplicatedCompiled):  # every piece started before the first is awaited
            started = [self.compiled.dispatch(*a) for a in pieces]
            return jax.tree_util.tree_map(lambda *ys: np.concatenate(ys), *[self.compiled.finish(o) for o in started])
        outs = [self.compiled(*a) for a in pieces]
        return jax.tree_util.tree_map(lambda *ys: jnp.concatenate(ys), *outs)

    def __getattr__(self, name):  # as_text, cost_analysis, ...: those of the one piece's program
        return getattr(self.compiled, name)


_EVAL_CACHE = {}


MAX_CPU_DEVICES = 8


def cpu_devices_flag(environ=None):
    """Split the host CPU into one XLA device per core (at most ``MAX_CPU_DEVICES``) unless the user chose:
    returns the XLA_FLAGS value to use (the environment's, or it plus
    ``--xla_force_host_platform_device_count=N``).

    Why: XLA's CPU runtime spreads one program's small kernels over the cores poorly (a step is ~250 kernels of
    a few microseconds); sweeps and the benchmark shard their batch over the local devices instead, one shard
    per core. Measured on 2 cores, batch 4096 float32: 1.09 -> 1.53 M env-steps/s (docs/performance.md). Outcomes are
    the same and floats agree to round-off (tests/study/test_sweep.py). Set JAXBIPED_CPU_DEVICES=1 to keep one device,
    or put the flag in XLA_FLAGS yourself. Only the CPU platform is affected; it must be set before JAX creates
    its backend, which is why the CLI does it first thing."""
    env = os.environ if environ is None else environ
    flags = env.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" in flags:
        return flags
    raw = env.get("JAXBIPED_CPU_DEVICES")
    if raw is None:
        n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        n = min(n, MAX_CPU_DEVICES)
    else:
        try:
            n = int(raw)
        except ValueError:
            raise UsageError(f"JAXBIPED_CPU_DEVICES must be a whole number >= 1, got {raw!r}")
        if n < 1:
            raise UsageError(f"JAXBIPED_CPU_DEVICES must be a whole number >= 1, got {raw!r}")
    return (flags + f" --xla_force_host_platform_device_count={n}").strip() if n > 1 else flags


_CACHE_OFF = ("", "0", "off", "none", "false", "no")
CACHE_MAX_BYTES = 1 << 30


def compilation_cache_dir(environ=None):
    """Where the CLI keeps XLA's compiled programs between runs (JAX's persistent compilation cache), or None:
    ``JAXBIPED_CACHE_DIR`` if set (``off``/``0``/empty: no cache), else ``$XDG_CACHE_HOME/jaxbiped/xla``
    (default ``~/.cache/jaxbiped/xla``).

    Why: compiling the sweep's programs is most of a small sweep's time (the default map's evaluator: 4.6 s
    cold on 2 cores, trace and lowering 0.7 s of it, beside the warm-start walk's program); from the cache a
    program loads in ~0.3 s, so a rerun of any sweep configuration, or a sweep of other values on the same
    axes, compiles in ~1 s. A
    program is found again only when it is the same computation with the same shapes, XLA options and
    jax/jaxlib version (JAX's cache key), so a cached program is the program XLA would build."""
    env = os.environ if environ is None else environ
    raw = env.get("JAXBIPED_CACHE_DIR")
    if raw is not None:
        return None if raw.strip().lower() in _CACHE_OFF else Path(raw).expanduser()
    base = env.get("XDG_CACHE_HOME")
    if not base:
        try:
            base = str(Path.home() / ".cache")
        except RuntimeError:  # no home directory: no cache
            return None
    return Path(base) / "jaxbiped" / "xla"


def enable_compilation_cache(path):
    """Point JAX's persistent compilation cache at ``path`` (created; an unusable path disables the cache
    quietly: it only saves time). Programs that compile in under a second are not stored."""
    if path is None:
        return False
    try:
        Path(path).mkdir(parents=True, exist_ok=True)
        if not os.access(path, os.W_OK):
            return False
    except OSError:
        return False

    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    jax.config.update("jax_compilation_cache_max_size", CACHE_MAX_BYTES)  # least recently used evicted
    return True


