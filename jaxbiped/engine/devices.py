"""Several local devices: one program run on each device's share of a batch (one XLA CPU device per core,
``runtime.cpu_devices_flag``, or the accelerators).

``sharded`` picks the form: on CPU devices one program replicated on the devices (``Replicated``, its
arguments and results packed per dtype, ``Packing``), run in ``Pieces`` of one block per device; on
accelerators one SPMD program (``shard_map``). This module holds the package's use of JAX's private API
(``jax._src.compiler`` and ``xla_client``: JAX's public API compiles partitioned programs only, not one of
several replicas); a JAX without them takes the SPMD path on CPU devices too. Measurements:
docs/performance.md section 8.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec as P

from jaxbiped.engine.batching import block_map, block_rows, block_shape, on_cpu
from jaxbiped.engine.options import compiler_options, jit

try:  # private (a program of several replicas: JAX's API compiles partitioned ones only); without them, SPMD
    from jax._src import compiler
    from jax._src.lib import xla_client as xc
except ImportError:
    compiler = xc = None

# JAX's compiler entry points that ``Replicated`` needs (private: a JAX without them takes the SPMD path)
REPLICAS = hasattr(compiler, "get_compile_options") and hasattr(compiler, "compile_or_get_cached") and xc is not None


def sharded(fn, n_dev, platform=None, throughput=False, dtype="float32"):
    """The batch function ``fn`` (leading batch axes in and out) jitted and, with n_dev > 1, split over the
    local devices, one share per device. On CPU devices (one per core) each share runs in blocks, as one
    program replicated on the devices (``Replicated``, results on the host); on accelerators (``platform``:
    the local devices' by default) the shares run whole, as one SPMD program whose arguments and results stay
    on the devices (``shard_map``; also on CPU devices if this JAX lacks what ``Replicated`` needs).
    throughput: compiled for throughput (``options.compiler_options``), in blocks for ``dtype``
    (``batching.block_rows``)."""
    block = block_rows(n_dev, platform, throughput, dtype)
    fn = block_map(fn, block, batched=True)
    if n_dev <= 1:
        return jit(fn, throughput=throughput)
    devices = jax.local_devices()[:n_dev]
    if on_cpu(platform) and REPLICAS:
        return Pieces(Replicated(fn, devices, throughput), n_dev, block)
    mesh = Mesh(np.array(devices), ("batch",))
    return jit(jax.shard_map(fn, mesh=mesh, in_specs=P("batch"), out_specs=P("batch"), check_vma=False),
               throughput=throughput)


class Packing:
    """How a tree of batched leaves (leading axis: rows) travels as one (rows, width) array per dtype: a
    leaf's trailing axes are flattened into consecutive columns of its dtype's array. One transfer per dtype
    instead of one per leaf: a segment's ~120 parameter, state and carry leaves took ~10 ms of host time per
    block to move one by one (docs/performance.md section 8)."""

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
        """The packed arrays' shapes and dtypes for ``rows`` rows (``jax.ShapeDtypeStruct``, one per dtype)."""
        return tuple(jax.ShapeDtypeStruct((rows, w), k) for k, w in zip(self.dtypes, self.widths))

    def pack(self, tree, xp=np):
        """The per-dtype arrays (rows, width) (numpy with xp=np, traced with xp=jnp) of ``tree``."""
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


def _signature(args):
    """A call's cache key: its tree structure and each leaf's shape and dtype."""
    return jax.tree_util.tree_structure(args), tuple((x.shape, x.dtype) for x in jax.tree_util.tree_leaves(args))


class Replicated:
    """A batch function (leading batch axis in and out) run as one program per device, each on its share of
    the batch: the program is compiled once for one share, as an XLA program of n_dev replicas (no
    partitioning), and each call runs the replicas at once, replica k on rows [k n / n_dev, (k + 1) n / n_dev).

    Arguments and results travel packed, one array per dtype (``Packing``), and results come back as numpy.
    Why not ``shard_map`` on CPU devices: the runs never communicate, yet XLA's partitioner passes (Shardy,
    SPMD partitioning) took ~0.5 s of the sweep program's compile, and the packed replicas run the map's
    segments ~16 % faster (docs/performance.md section 8). JAX's persistent compilation cache holds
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
        key = _signature(args)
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
    device, where a batch would need several (n_dev x nb x bs rows, ``batching.block_shape``): the program is
    then the same for every batch size, and it compiles without ``batching.block_map``'s loop over blocks,
    whose per-block copies of the ~160 parameter and state leaves (the inner scan's operands) are ~80 more
    kernels and +0.5 s of compile (measured at batch 4096: 5.1 -> 4.6 s; the run 3 % slower at 300 steps per
    call, from the host-side slicing and the extra calls). Batches that do not split evenly fall back to the
    loop inside one program. ``lower(*args).compile()`` and calling work as on a ``jax.jit`` function (a call
    compiles once per input shapes); the compiled object also answers ``as_text`` and ``cost_analysis`` (of
    one piece)."""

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
        key = _signature(args)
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
