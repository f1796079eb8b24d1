"""The engine: how the simulation programs are compiled and fed, apart from what they compute.

* ``options``: XLA compile options of every top-level program (``jit``, ``compiler_options``,
  ``XLA_OPTIONS``, ``THROUGHPUT_OPTIONS``) and the float64 switch (``require_x64``);
* ``batching``: blocks and alignment: a batch is run in equal blocks of aligned rows (``block_shape``,
  ``block_map``, ``block_rows``), padded by repeating its last run (``pad_rows``, ``padded_batch``);
* ``devices``: several local devices (one XLA CPU device per core): one program replicated on them
  (``Replicated``, run in ``Pieces``) or one SPMD program on accelerators (``sharded``); the package's use of
  JAX's private API, in one place;
* ``segments``: the sweep's segment program and lane compaction (``lanes``, ``LanePool``, ``segment``),
  cached per static configuration and observer;
* ``runtime``: process set-up that the CLI applies: the CPU devices (``cpu_devices_flag``) and JAX's
  persistent compilation cache (``compilation_cache_dir``, ``enable_compilation_cache``).

Process-wide settings (XLA flags, devices, x64, the compilation cache) are applied only by ``jaxbiped.cli``;
the functions here compute what they should be. Measurements behind each choice: docs/performance.md. The
modules' public names are re-exported here (``from jaxbiped import engine; engine.lanes(...)``).
"""
from jaxbiped.engine.options import (QUICK_COMPILE, THROUGHPUT_LANE_STEPS, THROUGHPUT_OPTIONS, XLA_OPTIONS,
                                     compiler_options, jit, require_x64, throughput_bound)
from jaxbiped.engine.batching import (ALIGN, BLOCK, THROUGHPUT_BLOCK, UNBLOCKED, block_map, block_rows,
                                      block_shape, pad_rows, padded_batch)
from jaxbiped.engine.devices import Pieces, Replicated, sharded
from jaxbiped.engine.segments import PROGRAMS, LanePool, lane_shape, lanes, segment
from jaxbiped.engine.runtime import (CACHE_MAX_BYTES, MAX_CPU_DEVICES, compilation_cache_dir, cpu_devices_flag,
                                     enable_compilation_cache)

__all__ = ["QUICK_COMPILE", "THROUGHPUT_LANE_STEPS", "THROUGHPUT_OPTIONS", "XLA_OPTIONS", "compiler_options", "jit",
           "require_x64", "throughput_bound", "ALIGN", "BLOCK", "THROUGHPUT_BLOCK", "UNBLOCKED", "block_map",
           "block_rows", "block_shape", "pad_rows", "padded_batch", "Pieces", "Replicated", "sharded", "PROGRAMS",
           "LanePool", "lane_shape", "lanes", "segment", "CACHE_MAX_BYTES", "MAX_CPU_DEVICES",
           "compilation_cache_dir", "cpu_devices_flag", "enable_compilation_cache"]
