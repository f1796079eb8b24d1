"""The process-wide JAX settings of the commands that simulate; the CLI is the only place that sets them.

* one XLA CPU device per core (XLA_FLAGS, ``engine.runtime.cpu_devices_flag``), the XLA code-generation choice
  (JAXBIPED_EMITTERS, checked before any work) and JAX's persistent compilation cache: ``set_up``, called by
  the dispatch (``jaxbiped.cli.main``) before the command's handler module is loaded. Importing JAX (this
  module does) creates no backend, so XLA_FLAGS still applies; the handlers' study modules are loaded after it;
* float64 (``x64``), switched on by a handler once it knows the run's dtype, before the run's arrays exist;
* joining ``jax.distributed`` for a sweep over several processes (``distributed``).
"""
from __future__ import annotations

import os

import jax

from jaxbiped import engine
from jaxbiped.engine import runtime
from jaxbiped.errors import UsageError


def set_up(command):
    """Set XLA_FLAGS (``runtime.cpu_devices_flag``), check JAXBIPED_EMITTERS (``engine.compiler_options``) and,
    except for ``bench`` (it reports cold compile times), turn on the compilation cache
    (``runtime.compilation_cache_dir``). ``transfer`` always simulates in float64 (MuJoCo's precision, both
    engines): switched on here, before its modules load. UsageError (one line) on a bad environment."""
    os.environ["XLA_FLAGS"] = runtime.cpu_devices_flag()
    engine.compiler_options()  # JAXBIPED_EMITTERS checked before any work
    if command != "bench":
        runtime.enable_compilation_cache(runtime.compilation_cache_dir())
    if command == "transfer":
        x64("float64")


def x64(dtype):
    """Switch JAX to 64-bit floats for a float64 run (process-wide), before any of the run's arrays exist;
    float32 leaves the setting as it is."""
    if dtype == "float64":
        jax.config.update("jax_enable_x64", True)


def distributed(coordinator, num_processes, process_id):
    """(process index, process count), after joining ``jax.distributed`` at ``coordinator`` (HOST:PORT) when it
    is given (before anything touches a JAX backend; CPU collectives by gloo); (0, 1) without it."""
    if not coordinator:
        return 0, 1
    if num_processes is None or process_id is None:
        raise UsageError("--coordinator needs --num-processes and --process-id")
    if not 0 <= process_id < num_processes:
        raise UsageError(f"--process-id must be in [0, {num_processes}), got {process_id}")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # cross-process barriers on CPU
    jax.distributed.initialize(coordinator, num_processes=num_processes, process_id=process_id)
    return jax.process_index(), jax.process_count()
