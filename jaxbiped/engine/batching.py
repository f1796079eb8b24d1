"""Blocks, alignment and padding: a batch is run in equal blocks of aligned rows (``block_shape``,
``block_map``), its rows padded by repeating the last run (``pad_rows``, the one padding; ``padded_batch``).

A block is what one device computes at once: the step's ~250 intermediate arrays of one block stay in cache.
The rows per block (``block_rows``) depend on the devices (blocks only with one CPU device per core) and, for
a throughput-bound program, on the dtype. Measurements behind each constant: docs/performance.md section 8.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

# Runs per block of a sharded program's batch (per device): a device's share of a batch is run as a sequence of
# blocks of at most this many runs, each block's whole rollout at once. Measured with the replicated program
# (``devices.Replicated``), batch 4096 float32 on 2 devices, the block's rows in brackets (docs/performance.md
# section 8): 128 [128] 1.65 M env-steps/s, 256 [256] 1.97 M, 320 [320] 2.00 M, 384 [352] 2.10 M, 448 [416]
# 2.18 M, 512 [512] 1.53 M, 1024 [1024] 0.96 M; with rows that are not a power of two (``block_shape``) 384 [352]
# 2.02 M, 544 [544] 2.00 M, 704 [704] 2.06 M, 1100 [1056] 2.02 M: past ~350 rows the size hardly matters.
# float64: 384 [352] 1.12-1.22 M.
BLOCK = 384
# The block of a throughput-bound program (``options.compiler_options``: the MLIR emitters, whose faster kernels
# make a block's fixed per-kernel cost count more), by dtype: measured in one process, batch 4096 on 2 devices,
# against 384: float32 704 1.058x, 1056 1.040x, 2048 0.943x; float64 704 0.934x, 256 0.914x
# (docs/performance.md section 8).
THROUGHPUT_BLOCK = {"float32": 704, "float64": 384}
# Rows per block are rounded up to a multiple of this where that pads by at most 1/8: XLA's CPU loops then
# have no remainder, and each of the step's ~270 kernels compiles to a vector loop alone, without the
# vectorized epilogue and scalar remainder loops LLVM emits for an odd trip count. Measured on the default
# map's program (2 devices, 510 -> 512 rows each): XLA compile 5.84 -> ~5.0 s, run the same.
ALIGN = 32

UNBLOCKED = 1 << 62  # the block of a share run whole
# The fewest rows of a block: XLA compiles a batch dimension of 1 or 2 into other arithmetic than a longer one
# (measured: the same walk alone or in a batch of 2 differed from the walk in a batch of 3 or more at round-off
# level, batches of 3, 8, 32, 1024 and 1027 agreed bit for bit), so a small batch is padded up to this
MIN_ROWS = 8


def pad_rows(tree, n):
    """Pad the leading (batch) axis of every leaf to n rows by repeating the last run (a padded run is a real
    run whose result is dropped: no NaN, no extra compile for a ragged batch)."""
    def f(x):
        k = x.shape[0]
        return x if k == n else jnp.concatenate([x, jnp.repeat(x[-1:], n - k, axis=0)], 0)

    return jax.tree_util.tree_map(f, tree)


def block_shape(n, block=BLOCK, align=ALIGN):
    """(number of blocks, rows per block) in which ``block_map`` runs a batch of n runs: the fewest blocks
    of at most ``block`` rows, of equal size and at least ``MIN_ROWS`` rows (a walk gives the same bits in
    any block, docs/performance.md section 7), rounded up to a multiple of ``align`` rows where that pads by
    at most n / 8 and stays within ``block``; in blocks of a bounded size (the CPU devices' blocks, not a
    share run whole) a power of two of 256 rows or more is rounded up once more (to 288, 544, ...) where that
    pads by at most n / 8 too. Why: the step's ~250 arrays of one block then start a power of two of bytes
    apart and compete for the same cache sets; measured, blocks of 512 rows ran 1.30 M env-steps/s where 544
    ran 2.08 M (float32, batch 4096, docs/performance.md section 8)."""
    nb = -(-n // block)
    bs = -(-n // nb)
    bs = max(bs, MIN_ROWS) if block >= MIN_ROWS else bs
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


def on_cpu(platform=None):
    """Whether ``platform`` (default: the local devices') is the CPU."""
    return (platform or jax.local_devices()[0].platform) == "cpu"


def block_rows(n_dev, platform=None, throughput=False, dtype="float32"):
    """The largest block (rows) of a sharded program on ``n_dev`` devices of ``platform`` (default: the local
    devices'): ``BLOCK``, or for a throughput-bound program ``THROUGHPUT_BLOCK`` of ``dtype``, with one CPU
    device per core (n_dev > 1); ``UNBLOCKED`` otherwise. Why: a single CPU device spreads every kernel over
    all cores, and blocks of 512 make those kernels too small (measured, batch 4096 float32 on one device:
    1.10 M env-steps/s unblocked, 0.94 M in blocks); an accelerator runs its whole share at once."""
    if not (n_dev > 1 and on_cpu(platform)):
        return UNBLOCKED
    return THROUGHPUT_BLOCK.get(np.dtype(dtype).name, BLOCK) if throughput else BLOCK


def padded_batch(n, n_dev):
    """The batch n runs are padded to before a sharded program of ``n_dev`` devices runs them
    (``segments.segment``): a whole number of equal per-device shares, each a whole number of aligned blocks
    (``block_shape``), so that the program itself pads nothing (padding inside it cost ~0.2 s of compile)."""
    nb, bs = block_shape(-(-n // n_dev), block_rows(n_dev))
    return n_dev * nb * bs
