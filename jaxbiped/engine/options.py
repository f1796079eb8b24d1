"""XLA compile options of the package's jitted programs, and the float64 switch.

Options are given per compilation (``jax.jit(compiler_options=...)``), never through the global XLA_FLAGS.
Two choices of the CPU backend's code generation, by what a program's wall time is made of:

* compile-bound programs (a study of seconds of simulation, e.g. the default map: its compile is most of its
  wall time) use the classic fusion emitters (``XLA_OPTIONS``): the step compiles in ~12 s instead of ~18 s;
* throughput-bound programs (the benchmark, a sweep of at least ``THROUGHPUT_LANE_STEPS`` lane-steps) use
  XLA's default, MLIR fusion emitters (``THROUGHPUT_OPTIONS``), which vectorize the step's elementwise
  kernels better: the step runs ~1.2x faster in float32, ~1.08x in float64 (docs/performance.md section 7).

All accuracy tests pass either way; outcomes at the fall boundary can differ at round-off level, as between
chunk sizes (docs/performance.md). The option is a CPU code-generation choice, ignored by other backends.
``JAXBIPED_EMITTERS=classic`` or ``=mlir`` makes every program use one of them (``JAXBIPED_XLA_DEFAULTS=1``:
mlir).
"""
from __future__ import annotations

import os

import jax

from jaxbiped.errors import UsageError

XLA_OPTIONS = {"xla_cpu_use_fusion_emitters": False}
THROUGHPUT_OPTIONS = {"xla_cpu_use_fusion_emitters": True}
THROUGHPUT_LANE_STEPS = 2e8  # ~90 s of simulation on 2 cores: where the faster step repays the longer compile

# A program that runs once and briefly (the warm-start walk: one run) spends most of its time compiling. LLVM's
# optimizations off halve that and make it run ~3x slower (docs/performance.md section 11); the arithmetic is
# the same IEEE arithmetic (no fast-math at either level).
QUICK_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def compiler_options(throughput=False):
    """The XLA options of a program (a dict): ``XLA_OPTIONS`` for a compile-bound program,
    ``THROUGHPUT_OPTIONS`` for a throughput-bound one, unless JAXBIPED_EMITTERS (classic, mlir) or
    JAXBIPED_XLA_DEFAULTS=1 (mlir) chooses for every program. UsageError for another JAXBIPED_EMITTERS."""
    forced = os.environ.get("JAXBIPED_EMITTERS") or ("mlir" if os.environ.get("JAXBIPED_XLA_DEFAULTS") else "")
    if forced not in ("", "classic", "mlir"):
        raise UsageError(f"JAXBIPED_EMITTERS must be classic or mlir, not {forced!r}")
    mlir = forced == "mlir" or (throughput and forced != "classic")
    return dict(THROUGHPUT_OPTIONS if mlir else XLA_OPTIONS)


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
