"""XLA compile options of the package's jitted programs, and the float64 switch.

Options are given per compilation (``jax.jit(compiler_options=...)``), never through the global XLA_FLAGS.
Every program uses XLA's default code generation for the CPU, the MLIR fusion emitters (``THROUGHPUT_OPTIONS``):
with them a lane's arithmetic does not depend on the batch it runs in, so a walk gives the same bits in any
lane, at any chunk size and alone (in blocks of at least ``batching.MIN_ROWS`` rows; docs/performance.md
section 7), and the step runs ~1.2x faster in float32 than with the classic emitters. The classic emitters
(``XLA_OPTIONS``, ``JAXBIPED_EMITTERS=classic``) compile the step ~1/3 faster, but their result depends on
the batch size at round-off level (measured: the same walk in a batch of 32 and of 1024 differed by 5e-7 m
after 2.6 s), which a fall boundary turns into different margins and fall times. ``JAXBIPED_EMITTERS=mlir``
(or ``JAXBIPED_XLA_DEFAULTS=1``) is the default; the option is a CPU code-generation choice, ignored by
other backends.
"""
from __future__ import annotations

import os

import jax

from jaxbiped.errors import UsageError

XLA_OPTIONS = {"xla_cpu_use_fusion_emitters": False}
THROUGHPUT_OPTIONS = {"xla_cpu_use_fusion_emitters": True}
THROUGHPUT_LANE_STEPS = 2e8  # ~90 s of simulation on 2 cores: from here on a sweep runs in throughput blocks

# A program that runs once and briefly (the warm-start walk: one run) spends most of its time compiling. LLVM's
# optimizations off halve that and make it run ~3x slower (docs/performance.md section 11); the arithmetic is
# the same IEEE arithmetic (no fast-math at either level).
QUICK_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def compiler_options(throughput=False):
    """The XLA options of a program (a dict): ``THROUGHPUT_OPTIONS`` (XLA's default emitters) unless
    JAXBIPED_EMITTERS=classic chooses ``XLA_OPTIONS`` for every program. throughput: whether the program is
    throughput-bound (``throughput_bound``; it sets the program's blocks, ``batching.block_rows``, not its
    emitters). UsageError for another JAXBIPED_EMITTERS."""
    forced = os.environ.get("JAXBIPED_EMITTERS") or ("mlir" if os.environ.get("JAXBIPED_XLA_DEFAULTS") else "")
    if forced not in ("", "classic", "mlir"):
        raise UsageError(f"JAXBIPED_EMITTERS must be classic or mlir, not {forced!r}")
    return dict(XLA_OPTIONS if forced == "classic" else THROUGHPUT_OPTIONS)


def throughput_bound(lane_steps):
    """Whether a study of ``lane_steps`` lane-steps (runs x steps) compiles its program for throughput
    (``compiler_options``): at least ``THROUGHPUT_LANE_STEPS``."""
    return lane_steps >= THROUGHPUT_LANE_STEPS


def jit(fun, quick=False, throughput=False, **kwargs):
    """``jax.jit`` with the package's compiler options (``compiler_options(throughput)``), for top-level
    programs only (JAX refuses compiler options on a jit nested in another). quick: also ``QUICK_COMPILE``,
    for a program that runs once and briefly. kwargs: passed to ``jax.jit``."""
    options = compiler_options(throughput)
    if quick:
        options.update(QUICK_COMPILE)
    return jax.jit(fun, compiler_options=options or None, **kwargs)


def require_x64(dtype):
    """Raise ValueError unless ``dtype`` ("float32"/"float64") can be simulated in this process: float64
    needs ``jax_enable_x64``, a process-wide switch that ``jaxbiped.cli`` sets (in Python:
    ``jax.config.update("jax_enable_x64", True)`` before anything else)."""
    if str(dtype) == "float64" and not jax.config.jax_enable_x64:
        raise ValueError("float64 needs jax_enable_x64: call jax.config.update('jax_enable_x64', True) first "
                         "(the CLI does so for --float64 and float64 sweeps)")
