"""Throughput benchmark: the full closed-loop step of a sweep against MuJoCo's multithreaded batch rollout.

What is timed
-------------
* ``jaxbiped``: the sweep's segment program (``engine.lanes``: the metrics-observed walk batch-last in blocks,
  sharded over the local devices), exactly what a sweep runs, as one segment of the timed window (a sweep
  calls it in segments with lane compaction between them): per env and step the walking
  controller (impedance control of the GCIPM walk), the ZMP compensator, the compliant ground with its
  tangential anchors, a push, the forward dynamics, semi-implicit Euler and the in-scan robustness metrics.
  The batch starts from one mid-walk state (single support of the first step, reached by a warm-up rollout) and
  every env gets its own push (0-30 N for 0.1 s, from behind or in front, starting inside the timed window), so
  the batch is not degenerate: a part of it falls (``fell_fraction`` in the records; a fallen run is frozen but
  still computed, as in a sweep).
  float32 and float64 each run in their own worker process (``jax_enable_x64`` must be set before JAX starts).
* ``mujoco``: ``mujoco.rollout`` of the same robot exported by :func:`jaxbiped.mjcf.to_mjcf` (same contact points,
  same time step, Euler), with MuJoCo's own position servos on the 6 leg joints (gains of ``Params.pd``) holding
  the walk's initial pose: a joint-PD standing task, initial base speeds varied over the batch. One ``MjData``
  per thread, ``nthread`` = the CPUs this process may use. MuJoCo computes in float64 only.
* ``mjx`` (``--mjx``): MJX, MuJoCo's physics in JAX (``mujoco-mjx``, its "jax" implementation), on the same
  task (model, initial states, servo targets), vmapped over the batch on JAX's default backend, in float32: the
  comparison for an accelerator. On a CPU it is slow (4-7e3 env-steps/s on the 2-core VM) and runs batches up
  to ``MJX_CPU_MAX_BATCH``. In float64 its states equal the C rollout's to round-off
  (``tests/study/test_bench.py``).

The MuJoCo task is a cheaper controller (a PD servo inside the actuator model) than jaxbiped's walking
controller + compensator + metrics, and MuJoCo's rollout also writes the full physics state of every step to
memory; the comparison is "what a sweep costs per env-step" in each engine.

Definitions: env-steps/s = batch * n_steps / wall time of one call (median of ``repeats`` calls, after a first
call that is not timed). ``compile_s``: jaxbiped, trace + lower + XLA compile (ahead of time, excludes the first
execution); MuJoCo, the MJCF -> MjModel compile. ``peak_rss_mb``: the peak resident memory [MB] of the worker
process that ran the record (Linux's VmHWM, the high-water mark of that process's own program), read right after
it (the batches of one worker run in ascending order, so it is the peak over this batch and the smaller ones
before it, compilation included). n_steps per call is chosen so that a call takes
about ``target_s`` seconds (resized and recompiled once if the first call misses by more than a factor ~2.5).

Shared machines: the workers (one per dtype, one for MuJoCo) stay up and take turns batch by batch, so the
engines compared at a batch size ran minutes apart at most. Other processes still decide whether an engine gets
one core or two (XLA's CPU runtime and MuJoCo's pool both use a free second core), so each record also has
``env_steps_per_s_best`` (the fastest call), ``cpu_util`` (CPU seconds / wall seconds over the timed calls:
the cores it got), ``env_steps_per_cpu_s`` (the steadier per-core throughput), ``ratio_per_cpu_s`` and
``loadavg_1m``. ``hlo_flops_per_env_step`` (also transcendentals, bytes) is XLA's cost analysis of the timed
executable divided by the batch: the analysis counts a while loop's body once, i.e. one step.
``hlo_*_one_step``: the same for one unbatched step (full run only).

Parameters are runtime data, one value per env, as in a sweep (XLA cannot fold them: with the default
parameters as compile-time constants the step runs ~1.3x faster, see the ``constant_params`` variant), and the
programs are compiled with the package's options for a throughput-bound program
(``engine.compiler_options(throughput=True)``: XLA's MLIR fusion emitters, what a sweep of at least
``engine.THROUGHPUT_LANE_STEPS`` lane-steps runs; ``emitters`` in the records). The studies' rows run the
study files as the CLI does (compile-bound: the classic emitters).

The variants (full run; ``VARIANTS`` at batch ``FLAG_BATCH`` float32: the classic fusion emitters, a wider
vector width, XLA's elementary functions instead of the vectorized ones (``JAXBIPED_ELEMENTARY=xla``), the batch
on one CPU device, constant parameters, the PD controller as a reference for what the walking controller costs) run each in its own process, XLA_FLAGS being read when JAX starts, and are
timed in ``FLAG_ROUNDS`` interleaved rounds. The package's flags are not changed.

Run: ``jaxbiped bench [--json PATH] [--quick] [--mjx]``; from Python :func:`run`.

The modules: ``measure`` (the settings, the sizing and timing of calls, a worker's readings),
``jaxbiped_engine`` (the jaxbiped rows), ``mujoco_rollout`` (the MuJoCo rows and their task), ``mjx_rollout``
(the MJX rows), ``studies`` (the study rows), ``harness`` (the worker processes and ``run``), ``report`` (the
ratios and ``format_table``); a worker process runs ``python -m jaxbiped.study.bench --worker KIND SPEC``
(``__main__``).
"""
from jaxbiped.study.bench.measure import (BATCHES, DTYPES, FLAG_BATCH, FLAG_ROUNDS, QUICK_BATCHES, QUICK_STEPS,
                                          RECORD_FIELDS, REPEATS, TARGET_S, VARIANTS, WORKER_TIMEOUT_S)
from jaxbiped.study.bench.mjx_rollout import MJX_CPU_MAX_BATCH, mjx_available
from jaxbiped.study.bench.mujoco_rollout import mujoco_available
from jaxbiped.study.bench.studies import STUDIES, default_studies
from jaxbiped.study.bench.harness import cpu_model, run
from jaxbiped.study.bench.report import format_table

__all__ = ["BATCHES", "DTYPES", "FLAG_BATCH", "FLAG_ROUNDS", "QUICK_BATCHES", "QUICK_STEPS", "RECORD_FIELDS",
           "REPEATS", "TARGET_S", "VARIANTS", "WORKER_TIMEOUT_S", "MJX_CPU_MAX_BATCH", "mjx_available",
           "mujoco_available", "STUDIES", "default_studies", "cpu_model", "run", "format_table"]
