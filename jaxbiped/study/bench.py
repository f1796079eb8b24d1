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
execution); MuJoCo, the MJCF -> MjModel compile. ``peak_rss_mb``: ``ru_maxrss`` of the worker process that ran
the record, read right after it (the batches of one worker run in ascending order, so it is the peak over this
batch and the smaller ones before it, compilation included). n_steps per call is chosen so that a call takes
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
vector width, the batch sharded over 2 CPU devices, constant parameters, the PD controller as a reference for
what the walking controller costs) run each in its own process, XLA_FLAGS being read when JAX starts, and are
timed in ``FLAG_ROUNDS`` interleaved rounds. The package's flags are not changed.

Run: ``jaxbiped bench [--json PATH] [--quick] [--mjx]``; from Python :func:`run`.
"""
from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
import os
import queue
import resource
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxbiped import engine, metrics, mjcf, pipeline

BATCHES = (1, 64, 256, 1024, 4096, 16384)
QUICK_BATCHES = (64,)  # one compile per dtype: the smoke test of the harness (batch 1 is tested in tests/pipeline)
DTYPES = ("float32", "float64")
QUICK_STEPS = 20
TARGET_S = 1.0
REPEATS = 3
FLAG_BATCH = 4096
# The study files a full run times for walks/s (in the repository's sweeps/): the README's main job and the
# critical-push search.
STUDIES = ("default.toml", "boundary.toml")
FLAG_ROUNDS = 3
WORKER_TIMEOUT_S = 1200.0  # [s] a worker's longest answer (its set-up, or one batch: compile and timed calls)
# XLA's CPU runtime (jax 0.10.2) deadlocks in MJX's program from batch 1024 on (every thread idle in its
# second step; 256 runs): MJX rows on a CPU stop at this batch (docs/performance.md section 19)
MJX_CPU_MAX_BATCH = 256
VWIDTH = "--xla_cpu_prefer_vector_width=512"
# Variants of the jaxbiped float32 measurement at FLAG_BATCH, each in its own process: (name, extra environment,
# spec changes). "package" is what the package runs for a long sweep (its compile options for throughput,
# parameters as runtime data); the others change one thing.
VARIANTS = (
    ("package", {}, {}),
    ("classic_emitters", {"JAXBIPED_EMITTERS": "classic"}, {}),
    ("vector_width_512", {"XLA_FLAGS": VWIDTH}, {}),
    ("one_cpu_device", {}, {"n_devices": 1}),
    ("one_cpu_device_classic", {"JAXBIPED_EMITTERS": "classic"}, {"n_devices": 1}),
    ("constant_params", {}, {"params": "constant"}),
    ("pd_controller", {}, {"controller": "pd"}),
)
WARM_T = 1.6  # [s] warm-up walk: the first step's single support (t_hold + t_start = 1.2 s, T = 1 s)
DT = 1e-3
PUSH_MAX_N = 30.0  # pushes of 0-30 N for 0.1 s, from behind or in front: ~40 % of the runs fall within 3 s
WALK_STEPS = 1000.0
N_CONTACTS = 4
# Guesses of env-steps/s used to size the first call (resized after it if far off).
_RATE_GUESS = {"jaxbiped": {1: 4e4, 64: 7e5, 256: 9e5, 1024: 1.1e6, 4096: 1.2e6, 16384: 1.2e6},
               "mujoco": {1: 6.5e4, 64: 1.8e5, 256: 1.8e5, 1024: 1.8e5, 4096: 1.8e5, 16384: 1.8e5}}
_RESULT = "BENCH_RESULT "
RECORD_FIELDS = ("engine", "dtype", "batch", "env_steps_per_s", "compile_s", "peak_rss_mb", "n_steps")


def _guess(kind, batch):
    table = _RATE_GUESS[kind]
    return table[min(table, key=lambda b: abs(math.log(b) - math.log(batch)))]


def _steps_for(rate, batch, target_s, lo=10, hi=200_000):
    return int(min(hi, max(lo, round(target_s * rate / batch))))


def _peak_rss_mb():
    """This process's peak resident memory [MB]: Linux's VmHWM, the high-water mark of this program's own
    memory (``ru_maxrss`` carries over the parent's peak through fork and exec: every worker would report at
    least the harness's), else ``ru_maxrss``."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0  # kB
    except (OSError, ValueError, IndexError):
        pass
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # kilobytes on Linux
    return kb / 1024.0 if sys.platform != "darwin" else kb / 2**20


def _cpu_s():
    """User + system CPU seconds of this process, all threads."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _loadavg():
    """1-minute system load average (other processes competing for the cores make every number here slower)."""
    try:
        return os.getloadavg()[0]
    except (AttributeError, OSError):
        return None


def _timed(call, batch, n_steps, repeats):
    """(fields, last result): ``call()`` timed ``repeats`` times, each call ``batch`` envs x ``n_steps`` steps.
    fields: env_steps_per_s (of the median call), times_s, env_steps_per_s_best (the fastest), cpu_s (this
    process's over the calls), cpu_util (cores busy) and env_steps_per_cpu_s."""
    times, out = [], None
    cpu0 = _cpu_s()
    for _ in range(repeats):
        tr = time.perf_counter()
        out = call()
        times.append(time.perf_counter() - tr)
    cpu = _cpu_s() - cpu0
    work = batch * n_steps
    return dict(env_steps_per_s=work / statistics.median(times), times_s=times,
                env_steps_per_s_best=work / min(times), cpu_util=cpu / sum(times),
                env_steps_per_cpu_s=work * len(times) / cpu, cpu_s=cpu), out


def _log(msg):
    print(msg, file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------------------------------- jaxbiped
def _warm_state_file(path, quick):
    """Write the batch's start state (npz of the State's leaves, float32): mid-walk after a warm-up rollout, or
    the walk's initial standing pose in quick mode."""
    params = pipeline.default_params()
    cfg = pipeline.Config(dt=DT, n_steps=int(round(WARM_T / DT)), record_every=100, n_contacts=N_CONTACTS)
    s0 = jax.jit(lambda p: pipeline.initial_state(cfg, p))(params)
    if not quick:
        s0, _ = pipeline.rollout(cfg, params, s0)
    leaves = jax.tree_util.tree_leaves(s0)
    if not all(np.all(np.isfinite(np.asarray(x))) for x in leaves):
        raise RuntimeError("warm-up walk diverged")
    np.savez(path, *[np.asarray(x) for x in leaves])


class _JaxbipedSession:
    """The jaxbiped side of a worker, set up in its fresh process (XLA_FLAGS and x64 are read when JAX starts):
    ``measure(batch)`` -> record, ``extra()`` -> HLO costs of one unbatched step."""

    def __init__(self, spec):
        self.spec = spec
        self.dtype_name = spec["dtype"]
        if self.dtype_name == "float64":  # this worker's own process: before any of its arrays exist
            jax.config.update("jax_enable_x64", True)
        self.dtype = jnp.float64 if self.dtype_name == "float64" else jnp.float32
        self.controller = spec.get("controller", "walk")
        self.constant = spec.get("params", "batched") == "constant"
        params = pipeline.default_params()
        # A walk long enough for every call (batch 1 runs ~30 s of simulated time): no stop transition in the window.
        self.params = pipeline.canonical(dataclasses.replace(params, walk_steps=jnp.asarray(WALK_STEPS)), self.dtype)
        # the step of a sweep without the push-recovery baselines and the compensator's refinements, on flat
        # ground (the default map's): StepConfig.recovery, .refinements and .terrain off
        self.cfg0 = pipeline.Config(dt=DT, n_steps=1, record_every=1, n_contacts=N_CONTACTS, controller=self.controller,
                                    recovery=False, refinements=False, terrain=False)
        template = jax.eval_shape(lambda p: pipeline.initial_state(self.cfg0, p), self.params)
        with np.load(spec["state_file"]) as z:
            leaves = [z[f"arr_{i}"] for i in range(len(z.files))]
        self.s0 = pipeline.canonical(jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(template), leaves),
                                     self.dtype)
        self.t0 = float(self.s0.t)
        self.cache = {}  # batch -> the compiled call, reused when a batch is measured again (interleaved rounds)

    def one_step_cost(self):
        """HLO costs of one unbatched step of the sweep's loop (the step and the metrics observer; the lanes do
        not freeze an ended run's state, ``engine.lanes``) with the new state kept (a loop of one step whose
        state is dropped would let XLA drop the dynamics)."""
        cfg = self.cfg0
        obs = metrics.observer()

        def one(p, s, acc):
            s_new, out = pipeline.step(cfg, p, s)
            return s_new, obs.update(acc, p, out, 1)  # not the first step

        return _cost(engine.jit(one).lower(self.params, self.s0, metrics.init(self.dtype)).compile(), 1)

    def build(self, n_steps, n_dev):
        """The program timed: the sweep's own segment program (``engine.lanes``: every parameter runtime data,
        one value per env, sharded over the devices in blocks of engine.THROUGHPUT_BLOCK), compiled for throughput
        as a long sweep's is, here one segment of the whole window, or with constant parameters a plain vmap."""
        cfg = dataclasses.replace(self.cfg0, n_steps=n_steps)
        if not self.constant:
            return engine.lanes(cfg, n_steps, n_dev, throughput=True, dtype=self.dtype_name)
        params, dtype = self.params, self.dtype

        def run_c(force, angle, start, s):  # the default parameters as compile-time constants
            push = dataclasses.replace(params.push, force=force, angle=angle, start=start,
                                       duration=jnp.asarray(0.1, dtype))
            return metrics.evaluate(cfg, dataclasses.replace(params, push=push), s)

        return engine.jit(jax.vmap(run_c, (0, 0, 0, None)), throughput=True)

    def inputs(self, batch, n_steps):
        """A different push (0-30 N, from behind or in front, 0.1 s) for every env, from the mid-walk state."""
        rng = np.random.default_rng(batch)
        force = rng.uniform(0.0, PUSH_MAX_N, batch)
        angle = np.where(rng.random(batch) < 0.5, 0.0, np.pi) + rng.uniform(-0.3, 0.3, batch)
        start = self.t0 + rng.uniform(0.0, 0.5 * n_steps * DT, batch)
        push = tuple(jnp.asarray(a, self.dtype) for a in (force, angle, start))
        if self.constant:
            return push + (self.s0,)
        pb = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), self.params)
        pb = dataclasses.replace(pb, push=dataclasses.replace(pb.push, force=push[0], angle=push[1], start=push[2],
                                                               duration=jnp.full(batch, 0.1, self.dtype)))
        sb = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), self.s0)
        carry = jax.vmap(metrics.observer().init)(pb, sb)
        return pb, sb, carry, jnp.zeros(batch, jnp.int32)

    def n_devices(self, batch):
        """The batch sharded over the local devices (the CLI makes one CPU device per core), as sweeps do; a
        batch that does not divide runs on one device."""
        if self.constant:
            return 1
        n = int(self.spec.get("n_devices") or len(jax.local_devices()))
        return n if batch % n == 0 else 1

    def prepare(self, batch):
        """Compile the call for ``batch`` and size its step count so that a call takes about target_s."""
        spec = self.spec
        fixed = spec.get("n_steps")
        n_steps = fixed or _steps_for(_guess("jaxbiped", batch) * (0.6 if self.dtype_name == "float64" else 1.0),
                                      batch, spec["target_s"])
        for attempt in range(2):
            args = self.inputs(batch, n_steps)
            tc = time.perf_counter()
            compiled = self.build(n_steps, self.n_devices(batch)).lower(*args).compile()
            compile_s = time.perf_counter() - tc
            tf = time.perf_counter()
            m = _metrics(jax.block_until_ready(compiled(*args)))
            first_s = time.perf_counter() - tf
            if fixed or attempt or 0.4 * spec["target_s"] <= first_s <= 2.5 * spec["target_s"]:
                break
            n_steps = _steps_for(batch * n_steps / first_s, batch, spec["target_s"])
            _log(f"  jaxbiped {self.dtype_name} batch {batch}: first call {first_s:.2f} s, resizing to {n_steps} steps")
        return compiled, args, n_steps, compile_s, first_s, m

    def measure(self, batch):
        """One record: the median of ``repeats`` timed calls after the untimed first one."""
        if batch not in self.cache:
            self.cache[batch] = self.prepare(batch)
        compiled, args, n_steps, compile_s, first_s, m = self.cache[batch]
        timing, _ = _timed(lambda: jax.block_until_ready(compiled(*args)), batch, n_steps, self.spec["repeats"])
        n_dev = self.n_devices(batch)
        rec = dict(engine="jaxbiped", dtype=self.dtype_name, batch=batch, **timing,
                   compile_s=compile_s, peak_rss_mb=_peak_rss_mb(), n_steps=n_steps, first_call_s=first_s,
                   controller=self.controller, xla_flags=os.environ.get("XLA_FLAGS", ""), n_devices=n_dev,
                   emitters="mlir" if engine.compiler_options(True)["xla_cpu_use_fusion_emitters"] else "classic",
                   backend=jax.default_backend(), jax_version=jax.__version__,
                   fell_fraction=float(np.mean(np.asarray(m.fell))),
                   diverged_fraction=float(np.mean(np.asarray(m.diverged))),
                   experiment=self.spec.get("experiment", "main"), loadavg_1m=_loadavg())
        # XLA's cost analysis counts a while loop's body once (not times its trip count): per env-step = / batch.
        # The program is sharded (the analysis is per device) and runs a device's share in blocks of at most
        # engine.THROUGHPUT_BLOCK runs (a loop whose body, one block, is also counted once): per env-step = / rows.
        # blocks as engine.lanes runs them (CPU devices only)
        rows = engine.block_shape(batch // n_dev, engine.UNBLOCKED if self.constant
                                  else engine._block_rows(n_dev, None, True, self.dtype_name))[1]
        loop = " while(" in compiled.as_text()
        rec.update({f"hlo_{k}_per_env_step": v for k, v in _cost(compiled, rows * (1 if loop else n_steps)).items()})
        _log(f"  jaxbiped {self.dtype_name:7s} batch {batch:6d}: {rec['env_steps_per_s']:.3e} env-steps/s "
             f"(n_steps {n_steps}, compile {compile_s:.1f} s, times {', '.join(f'{t:.3f}' for t in rec['times_s'])} s)")
        return rec

    def extra(self):
        return {f"hlo_{k}_one_step": v for k, v in self.one_step_cost().items()}


def _metrics(out):
    """The ``Metrics`` of a timed call's result (the segment program returns (states, observer carry))."""
    return out if isinstance(out, metrics.Metrics) else out[1].m


def _study_session(spec):
    """A study's throughput (``--study``): the sweep or boundary file run as the CLI runs it, its program
    compiled first (``compile_s``) and its simulation timed apart: walks per second, and the lane-steps that
    lane compaction ran (``lane_steps_fraction``: of the steps of full-length walks)."""
    from jaxbiped.study import boundary, runner
    from jaxbiped.study.spec import load_spec, point_table

    def measure(request):
        path = Path(request["study"])
        study = load_spec(path)
        if study.dtype == "float64":
            jax.config.update("jax_enable_x64", True)
        cols = point_table(study)
        if study.boundary is not None:
            cols[study.boundary.path] = np.full(study.n_runs, study.boundary.lo)
        t0 = time.perf_counter()
        ev = runner.Evaluator(study, cols, runner.check(study, cols), progress=False)
        ev.prepare()  # the compile and the warm start (``warm_start_s``), not in the simulation's time
        setup_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        if study.boundary is None:
            ev.run(cols, [slice(i, min(i + study.chunk_size, study.n_runs))
                          for i in range(0, study.n_runs, study.chunk_size)], lambda k, m: None)
            kind, extra = "sweep", {}
        else:
            res = boundary.search_lanes(study, ev, cols, progress=False)
            kind, extra = "boundary", dict(points=study.n_runs // study.ensemble_n,
                                           iterations=max(len(p) for p in res["probes"]))
        sim_s = time.perf_counter() - t0
        walks = ev.walk_steps // ev.horizon
        rec = dict(engine="jaxbiped", dtype=study.dtype, batch=int(walks), n_steps=int(ev.horizon),
                   env_steps_per_s=ev.lane_steps / sim_s, compile_s=ev.compile_s, peak_rss_mb=_peak_rss_mb(),
                   experiment=f"study:{path.stem}", study=str(path), study_kind=kind, walks=int(walks),
                   walks_per_s=walks / sim_s, simulate_s=sim_s, setup_s=setup_s, warm_start_s=ev.warm_s,
                   lane_steps_fraction=ev.lane_steps / max(ev.walk_steps, 1), lanes_per_call=ev.piece,
                   n_devices=ev.n_dev, backend=jax.default_backend(), jax_version=jax.__version__,
                   xla_flags=os.environ.get("XLA_FLAGS", ""), loadavg_1m=_loadavg(), **extra)
        _log(f"  study {path.name} ({kind}): {walks} walks in {sim_s:.1f} s = {rec['walks_per_s']:.1f} walks/s "
             f"(compile {ev.compile_s:.1f} s; lane-steps {rec['lane_steps_fraction']:.0%} of full-length walks)")
        return rec

    return measure, lambda: {}


def _jaxbiped_session(spec):
    """(measure(batch) -> record, extra() -> dict of HLO costs of one unbatched step), see ``_JaxbipedSession``."""
    session = _JaxbipedSession(spec)
    return session.measure, session.extra


def _cost(compiled, n_env_steps):
    """HLO cost analysis (flops, transcendentals, bytes accessed) divided by the env-steps of one call."""
    try:
        ca = compiled.cost_analysis()
    except Exception:  # not every backend implements it
        return {}
    if isinstance(ca, (list, tuple)):
        ca = ca[0] if ca else {}
    out = {}
    for key, name in (("flops", "flops"), ("transcendentals", "transcendentals"), ("bytes accessed", "bytes")):
        if ca and key in ca:
            out[name] = float(ca[key]) / n_env_steps
    return out


# ------------------------------------------------------------------------------------------------------ mujoco
class _ServoTask:
    """The task both MuJoCo rows time (the C rollout and MJX): the robot exported by ``mjcf.load_model`` (the
    bench's contact points and time step, Euler) with MuJoCo's position servos on the 6 leg joints (gains of
    ``Params.pd``) holding the walk's initial pose, from that pose, each env's base starting with its own x speed
    (``base_speeds``); ``compile_s`` is the MJCF -> MjModel compile."""

    def __init__(self):
        import mujoco  # optional dependency

        params = pipeline.default_params()
        tc = time.perf_counter()
        self.m = mjcf.load_model(params.robot, ground=params.ground, n_contacts=N_CONTACTS, dt=DT,
                                 actuators="position", kp=np.asarray(params.pd.kp, float),
                                 kv=np.asarray(params.pd.kd, float))
        self.compile_s = time.perf_counter() - tc
        self.q0 = np.asarray(pipeline.walk_initial_pose(params), float)  # (9,) [m, rad]
        self.d = mujoco.MjData(self.m)
        self.d.qpos[:] = self.q0

    @staticmethod
    def base_speeds(batch):
        """(batch,) the envs' initial base x speeds [m/s], uniform in +-0.3, seeded by the batch size."""
        return np.random.default_rng(batch).uniform(-0.3, 0.3, batch)

    def targets(self, batch):
        """(batch, 6) the servos' targets [rad]: the initial pose's leg joints."""
        return np.tile(self.q0[3:], (batch, 1))


def _mujoco_session(spec):
    import mujoco  # optional dependency
    from mujoco import rollout

    task = _ServoTask()
    m, d = task.m, task.d
    nthread = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    sspec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    nstate = mujoco.mj_stateSize(m, sspec)
    x = np.empty(nstate)
    mujoco.mj_getState(m, d, x, sspec)
    datas = [mujoco.MjData(m) for _ in range(nthread)]  # one MjData per thread
    qvel_adr = 1 + m.nq  # FULLPHYSICS: time, qpos, qvel, ...
    pool = rollout.Rollout(nthread=nthread)

    def measure(batch):
        x0 = np.tile(x, (batch, 1))
        x0[:, qvel_adr] = task.base_speeds(batch)
        ctrl = task.targets(batch)[:, None, :]  # (batch, 1, 6): the same targets at every step
        fixed = spec.get("n_steps")
        n_steps = fixed or _steps_for(_guess("mujoco", batch), batch, spec["target_s"])
        cap = max(10, int(512e6 / (8 * nstate * batch)))  # the state output array <= 512 MB
        for attempt in range(2):
            n_steps = min(n_steps, cap)
            out = np.empty((batch, n_steps, nstate))
            tf = time.perf_counter()
            pool.rollout(m, datas, x0, ctrl, nstep=n_steps, state=out)
            first_s = time.perf_counter() - tf
            if fixed or attempt or 0.4 * spec["target_s"] <= first_s <= 2.5 * spec["target_s"]:
                break
            n_steps = _steps_for(batch * n_steps / first_s, batch, spec["target_s"])
        timing, _ = _timed(lambda: pool.rollout(m, datas, x0, ctrl, nstep=n_steps, state=out), batch, n_steps,
                           spec["repeats"])
        fin = np.isfinite(out[:, -1]).all(axis=1)
        rec = dict(engine="mujoco", dtype="float64", batch=batch, **timing,
                   compile_s=task.compile_s, peak_rss_mb=_peak_rss_mb(), n_steps=n_steps, first_call_s=first_s,
                   controller="position servo (PD)", nthread=nthread, mujoco_version=mujoco.__version__,
                   diverged_fraction=float(1.0 - fin.mean()), experiment="main", loadavg_1m=_loadavg())
        _log(f"  mujoco   float64 batch {batch:6d}: {rec['env_steps_per_s']:.3e} env-steps/s "
             f"(n_steps {n_steps}, {nthread} threads, times {', '.join(f'{t:.3f}' for t in rec['times_s'])} s)")
        return rec

    return measure, lambda: {}


# --------------------------------------------------------------------------------------------------------- mjx
def _import_mjx():
    with contextlib.redirect_stdout(io.StringIO()):  # it prints why its optional Warp backend did not load
        from mujoco import mjx
    return mjx


def mjx_available():
    """Whether MJX (``mujoco-mjx``, MuJoCo in JAX) can be imported."""
    try:
        _import_mjx()
    except ImportError:
        return False
    return True


class _MjxSession:
    """MJX (``mujoco.mjx``, MuJoCo's physics written in JAX, its "jax" implementation) on the C rollout's task
    (``_ServoTask``: the same model, initial states and servo targets), vmapped over the batch and jitted on
    JAX's default backend (a GPU where there is one), in the process's default float (float32; float64 under
    ``jax_enable_x64``). A call steps every env ``n`` steps (a runtime argument: one compile per batch size)
    and returns the final (qpos, qvel) (batch, 9) each; the C rollout writes every step's state."""

    def __init__(self, spec):
        self.spec, self.mjx = spec, _import_mjx()
        self.task = _ServoTask()
        self.mx = self.mjx.put_model(self.task.m, impl="jax")
        self.dx = self.mjx.put_data(self.task.m, self.task.d, impl="jax")
        self.dtype = jnp.asarray(self.dx.qpos).dtype
        self.cache = {}  # batch -> (compiled, compile_s)

    def _program(self, batch):
        if batch not in self.cache:
            mjx, mx = self.mjx, self.mx

            def one(dx, v0, ctrl, n):
                def body(_, d):
                    new = mjx.step(mx, d)  # (put_data's int32 contact indices come back int64 under x64)
                    return jax.tree_util.tree_map(lambda a, b: b.astype(a.dtype), d, new)

                d = jax.lax.fori_loop(0, n, body, dx.replace(qvel=dx.qvel.at[0].set(v0), ctrl=ctrl))
                return d.qpos, d.qvel

            fn = jax.jit(jax.vmap(one, in_axes=(None, 0, 0, None)))
            tc = time.perf_counter()
            with jax.numpy_rank_promotion("allow"):  # (MJX's own code broadcasts ranks implicitly)
                compiled = fn.lower(self.dx, *self._inputs(batch), jnp.int32(1)).compile()
            self.cache[batch] = compiled, time.perf_counter() - tc
        return self.cache[batch]

    def _inputs(self, batch):
        return (jnp.asarray(self.task.base_speeds(batch), self.dtype),
                jnp.asarray(self.task.targets(batch), self.dtype))

    def run(self, batch, n_steps):
        """(qpos, qvel), each (batch, 9) numpy, after ``n_steps`` steps of every env."""
        compiled, _ = self._program(batch)
        return tuple(np.asarray(x) for x in jax.block_until_ready(
            compiled(self.dx, *self._inputs(batch), jnp.int32(n_steps))))

    def measure(self, batch):
        """One record, or None for a batch past ``MJX_CPU_MAX_BATCH`` on a CPU."""
        import mujoco

        if jax.default_backend() == "cpu" and batch > MJX_CPU_MAX_BATCH:
            _log(f"  mjx      batch {batch:6d}: skipped (on a CPU MJX runs batches up to {MJX_CPU_MAX_BATCH}: "
                 "XLA's CPU runtime deadlocks in its program at larger ones)")
            return None
        compiled, compile_s = self._program(batch)
        args = (self.dx,) + self._inputs(batch)
        fixed = self.spec.get("n_steps")
        probe = 10
        tf = time.perf_counter()
        jax.block_until_ready(compiled(*args, jnp.int32(probe)))  # the first call, and a rate to size the rest
        first_s = time.perf_counter() - tf
        n_steps = fixed or _steps_for(batch * probe / first_s, batch, self.spec["target_s"])
        jax.block_until_ready(compiled(*args, jnp.int32(n_steps)))  # untimed
        timing, out = _timed(lambda: jax.block_until_ready(compiled(*args, jnp.int32(n_steps))), batch, n_steps,
                             self.spec["repeats"])
        fin = np.isfinite(np.asarray(out[0])).all(axis=1) & np.isfinite(np.asarray(out[1])).all(axis=1)
        dev = jax.local_devices()[0]
        rec = dict(engine="mjx", dtype=np.dtype(self.dtype).name, batch=batch, **timing,
                   compile_s=compile_s, peak_rss_mb=_peak_rss_mb(), n_steps=n_steps, first_call_s=first_s,
                   controller="position servo (PD)", impl="jax", mujoco_version=mujoco.__version__,
                   backend=jax.default_backend(), device_kind=dev.device_kind, jax_version=jax.__version__,
                   xla_flags=os.environ.get("XLA_FLAGS", ""), diverged_fraction=float(1.0 - fin.mean()),
                   experiment="main", loadavg_1m=_loadavg())
        _log(f"  mjx      {rec['dtype']} batch {batch:6d}: {rec['env_steps_per_s']:.3e} env-steps/s "
             f"(n_steps {n_steps}, {rec['backend']}, compile {compile_s:.1f} s, "
             f"times {', '.join(f'{t:.3f}' for t in rec['times_s'])} s)")
        return rec


def _mjx_session(spec):
    session = _MjxSession(spec)
    return session.measure, lambda: {}


# ---------------------------------------------------------------------------------------------- orchestration
class _Worker:
    """A worker process (fresh interpreter) that measures one batch size per request, so that the engines can
    be measured batch by batch, close in time (under the same load from other processes). A request that
    gets no answer within ``timeout_s`` (a hung program) ends the worker: its error names the request, and
    the benchmark goes on without it."""

    def __init__(self, kind, spec, env_extra=None, timeout_s=None, cmd=None):
        env = dict(os.environ)
        for k, v in (env_extra or {}).items():
            env[k] = (env.get(k, "") + " " + v).strip() if k == "XLA_FLAGS" else v
        self.name = f"{kind} {spec.get('dtype', '')} {spec.get('experiment', '')}".strip()
        self.error = None
        self.timeout_s = WORKER_TIMEOUT_S if timeout_s is None else timeout_s
        cmd = cmd or [sys.executable, "-m", "jaxbiped.study.bench", "--worker", kind, json.dumps(spec)]
        self.proc = subprocess.Popen(cmd, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=None,
                                     text=True, bufsize=1)
        self._lines = queue.Queue()  # the worker's stdout, line by line (None at its end), read by a thread
        threading.Thread(target=self._read, daemon=True).start()
        self._answer("start")  # wait until it is set up: workers set up one at a time, not during a measurement

    def _read(self):
        try:
            for line in self.proc.stdout:
                self._lines.put(line)
        except (OSError, ValueError):
            pass
        self._lines.put(None)

    def _answer(self, request):
        deadline = time.monotonic() + self.timeout_s
        while True:
            try:
                line = self._lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                self.proc.kill()
                self.proc.wait()
                self.error = f"{self.name} worker gave no answer within {self.timeout_s:.0f} s at request {request}"
                return None
            if line is None:
                break
            if line.startswith(_RESULT):
                return json.loads(line[len(_RESULT):])
        self.error = f"{self.name} worker exited with status {self.proc.wait()} at request {request}"
        return None

    def ask(self, request):
        """Send one request (dict); returns its answer, or None (and sets ``error``) if the worker died or
        hung."""
        if self.error:
            return None
        try:
            self.proc.stdin.write(json.dumps(request) + "\n")
            self.proc.stdin.flush()
        except OSError:
            self.error = f"{self.name} worker exited with status {self.proc.wait()} at request {request}"
            return None
        return self._answer(request)

    def close(self):
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        rc = self.proc.wait()
        if rc and not self.error:
            self.error = f"{self.name} worker exited with status {rc}"


def _flag_experiment(base, state_file, log, rounds=FLAG_ROUNDS):
    """jaxbiped float32 at batch FLAG_BATCH under each of ``VARIANTS`` (one process each: XLA reads its flags
    at start): all compiled first, then timed in ``rounds`` interleaved rounds so that the variants share the
    same background load; one record per variant with the times of all rounds."""
    workers, recs, errors = [], {}, []
    try:
        for name, env, change in VARIANTS:
            experiment = f"variant:{name}"
            log(f"{experiment}: environment {env or '(unchanged)'}, spec {change or '(unchanged)'}, float32 batch "
                f"{FLAG_BATCH}")
            workers.append((experiment, _Worker("jaxbiped", dict(base, dtype="float32", state_file=state_file,
                                                                 experiment=experiment, **change), env)))
        for k in range(rounds):
            log(f"variants: round {k + 1} of {rounds}")
            for experiment, w in workers:
                rec = w.ask({"batch": FLAG_BATCH})
                if rec is None:
                    continue
                if experiment in recs:  # pool the rounds: median and best over all timed calls
                    prev = recs[experiment]
                    rec["times_s"] = prev["times_s"] + rec["times_s"]
                    rec["cpu_s"] += prev["cpu_s"]
                n = rec["batch"] * rec["n_steps"]
                rec["env_steps_per_s"] = n / statistics.median(rec["times_s"])
                rec["env_steps_per_s_best"] = n / min(rec["times_s"])
                rec["cpu_util"] = rec["cpu_s"] / sum(rec["times_s"])
                rec["env_steps_per_cpu_s"] = n * len(rec["times_s"]) / rec["cpu_s"]
                rec["rounds"] = k + 1
                rec["variant_env"] = dict(next(v[1] for v in VARIANTS if f"variant:{v[0]}" == experiment))
                recs[experiment] = rec
    finally:
        for _, w in workers:
            w.close()
            errors += [w.error] if w.error else []
    return [recs[e] for e, _ in workers if e in recs], errors


def proc_cpu_s(pid):
    """CPU seconds (user + system) that process ``pid`` has used so far, from /proc (None where there is no
    /proc or the process is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def _ask_alone(w, workers, request, log):
    """``w.ask(request)``, with the CPU seconds the other workers used meanwhile in the record
    (``other_workers_cpu_s``): they should be idle. A harness whose idle workers compete with the measured
    one would measure itself (issue 17 saw float32 at 1.29 M env-steps/s beside a float64 worker and 2.27 M
    alone), so more than 5 % of the call's time is reported as a warning."""
    others = [o for o in workers if o is not w and o.proc.poll() is None]
    before = [proc_cpu_s(o.proc.pid) for o in others]
    t0 = time.perf_counter()
    rec = w.ask(request)
    wall = time.perf_counter() - t0
    after = [proc_cpu_s(o.proc.pid) for o in others]
    used = [a - b for a, b in zip(after, before) if a is not None and b is not None]
    if rec is not None and used:
        rec["other_workers_cpu_s"] = sum(used)
        if sum(used) > 0.05 * wall:
            log(f"warning: while {w.name} measured batch {request.get('batch')}, the other workers used "
                f"{sum(used):.1f} CPU-s of its {wall:.1f} s: the measurement is disturbed")
    return rec


def cpu_model():
    """The CPU's model name (from /proc/cpuinfo, else ``platform.processor()``)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform
    return platform.processor() or "unknown"


def _mujoco_version():
    try:
        import mujoco
    except ImportError:
        return None
    return mujoco.__version__


def mujoco_available():
    try:
        import mujoco  # noqa: F401
        from mujoco import rollout  # noqa: F401
    except ImportError:
        return False
    return True


def default_studies():
    """The study files a full run times (``STUDIES`` in the repository's ``sweeps/``), those that exist."""
    root = Path(__file__).resolve().parents[2] / "sweeps"
    return [root / name for name in STUDIES if (root / name).is_file()]


def run(batches=None, dtypes=DTYPES, quick=False, flags=None, use_mujoco=True, target_s=TARGET_S,
        repeats=REPEATS, log=print, studies=None, mjx=False):
    """Run the benchmark; returns (records, errors): the list of records (see the module docstring and
    ``RECORD_FIELDS``) and a list of one-line messages of workers that failed (their records are missing).

    quick: ``QUICK_BATCHES``, ``QUICK_STEPS`` steps per call, from the initial pose, no variants.
    flags: run the variants (``VARIANTS``) at batch ``FLAG_BATCH`` float32 (default: not quick).
    studies: sweep or boundary files whose throughput (walks/s) is timed in a worker of their own (default:
    ``default_studies()`` unless quick; [] for none).
    mjx: also time MJX on the MuJoCo rows' task (``_MjxSession``), in a worker of its own.

    The workers and this process may share one accelerator: each takes its memory as it needs it
    (``XLA_PYTHON_CLIENT_PREALLOCATE=false``, unless set), not three quarters of a GPU when it starts."""
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    if studies is None:
        studies = [] if quick else default_studies()
    if batches is None:
        batches = QUICK_BATCHES if quick else BATCHES
    batches = sorted(set(int(b) for b in batches))
    if flags is None:
        flags = not quick
    base = dict(target_s=target_s, repeats=repeats, n_steps=QUICK_STEPS if quick else None)
    records, errors = [], []
    with tempfile.TemporaryDirectory(prefix="jaxbiped-bench-") as tmp:
        state_file = os.path.join(tmp, "state.npz")
        _warm_state_file(state_file, quick)
        workers = [_Worker("jaxbiped", dict(base, dtype=d, state_file=state_file)) for d in dtypes]
        if use_mujoco and mujoco_available():
            workers.append(_Worker("mujoco", dict(base)))
        elif use_mujoco:
            log("mujoco: not installed, skipped")
        if mjx and mjx_available():
            workers.append(_Worker("mjx", dict(base)))
        elif mjx:
            log("mjx: mujoco-mjx not installed, skipped")
        try:
            for batch in batches:
                log(f"batch {batch}: " + ", ".join(w.name for w in workers))
                for w in workers:
                    rec = _ask_alone(w, workers, {"batch": batch}, log)
                    records += [rec] if rec else []
            if not quick:
                for w, d in zip(workers, dtypes):
                    cost = w.ask({"extra": True})
                    for r in records:
                        if cost and r["engine"] == "jaxbiped" and r["dtype"] == d:
                            r.update(cost)
        finally:
            for w in workers:
                w.close()
                errors += [w.error] if w.error else []
        if flags:
            recs, errs = _flag_experiment(base, state_file, log)
            records += recs
            errors += errs
        if studies:
            log("studies: " + ", ".join(str(p) for p in studies))
            w = _Worker("study", {})
            try:
                for path in studies:
                    rec = w.ask({"study": str(path)})
                    records += [rec] if rec else []
            finally:
                w.close()
                errors += [w.error] if w.error else []
    machine = dict(cpu_model=cpu_model(), mujoco_version=_mujoco_version())
    for r in records:
        r.update(machine)
    mj = {r["batch"]: r["env_steps_per_s"] for r in records if r["engine"] == "mujoco"}
    mj_cpu = {r["batch"]: r["env_steps_per_cpu_s"] for r in records if r["engine"] == "mujoco"}
    mx = {r["batch"]: r["env_steps_per_s"] for r in records if r["engine"] == "mjx"}
    default = next((r for r in records if r["experiment"] == "variant:package"), None)
    for r in records:
        if r["engine"] == "jaxbiped" and not r["experiment"].startswith("study:"):
            r["ratio"] = r["env_steps_per_s"] / mj[r["batch"]] if r["batch"] in mj else None
            r["ratio_per_cpu_s"] = r["env_steps_per_cpu_s"] / mj_cpu[r["batch"]] if r["batch"] in mj_cpu else None
            if r["batch"] in mx:
                r["ratio_mjx"] = r["env_steps_per_s"] / mx[r["batch"]]
            if r["experiment"].startswith("variant:") and default:
                r["speedup_vs_default_flags"] = r["env_steps_per_s"] / default["env_steps_per_s"]
                r["speedup_per_cpu_s_vs_default_flags"] = r["env_steps_per_cpu_s"] / default["env_steps_per_cpu_s"]
    for e in errors:
        log(f"error: {e}")
    return records, errors


def format_table(records):
    """The main table (engines x dtypes x batches) and the variants, as text."""
    lines = []
    loads = [r["loadavg_1m"] for r in records if r.get("loadavg_1m") is not None]
    if loads:
        lines.append(f"{os.cpu_count()} CPUs; 1-min load average during the run {min(loads):.1f}-{max(loads):.1f} "
                     "(this run's own worker counts ~1-2)")
        lines.append("")
    main = [r for r in records if r["experiment"] == "main"]
    if main:
        with_mjx = any(r["engine"] == "mjx" for r in main)
        lines.append("| engine | dtype | batch | n_steps/call | env-steps/s (median) | best of repeats | cores busy "
                     "| env-steps per CPU-s | compile s | peak RSS MB | HLO flops/env-step | jaxbiped/mujoco "
                     "| jaxbiped/mujoco per CPU-s |" + (" jaxbiped/mjx |" if with_mjx else ""))
        lines.append("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"
                     + (" ---: |" if with_mjx else ""))
        order = {"jaxbiped": 0, "mujoco": 1, "mjx": 2}
        for r in sorted(main, key=lambda r: (r["batch"], order[r["engine"]], r["dtype"])):
            ratio = f"{r['ratio']:.2f}x" if r.get("ratio") else ""
            ratio_cpu = f"{r['ratio_per_cpu_s']:.2f}x" if r.get("ratio_per_cpu_s") else ""
            best = f"{r['env_steps_per_s_best']:.3g}" if r.get("env_steps_per_s_best") else ""
            util = f"{r['cpu_util']:.2f}" if r.get("cpu_util") else ""
            per_cpu = f"{r['env_steps_per_cpu_s']:.3g}" if r.get("env_steps_per_cpu_s") else ""
            flops = f"{r['hlo_flops_per_env_step']:.0f}" if r.get("hlo_flops_per_env_step") else ""
            lines.append(f"| {r['engine']} | {r['dtype']} | {r['batch']} | {r['n_steps']} | "
                         f"{r['env_steps_per_s']:.3g} | {best} | {util} | {per_cpu} | {r['compile_s']:.2f} | "
                         f"{r['peak_rss_mb']:.0f} | {flops} | {ratio} | {ratio_cpu} |"
                         + (f" {r['ratio_mjx']:.2f}x |" if r.get("ratio_mjx") else " |" if with_mjx else ""))
    fl = [r for r in records if r["experiment"].startswith("variant:")]
    if fl:
        lines.append("")
        rounds = max(r.get("rounds", 1) for r in fl)
        calls = max(len(r.get("times_s", ())) for r in fl)
        lines.append(f"Variants, jaxbiped float32 batch {FLAG_BATCH} (each in its own process; {rounds} interleaved "
                     f"round(s), {calls} timed calls in all; 'package' is what sweeps run):")
        lines.append("")
        lines.append("| variant | changed | env-steps/s (median) | vs package | best of repeats | cores busy "
                     "| env-steps per CPU-s | vs package per CPU-s | compile s | HLO flops/env-step |")
        lines.append("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
        for r in fl:
            sp = r.get("speedup_vs_default_flags")
            sp_cpu = r.get("speedup_per_cpu_s_vs_default_flags")
            flops = r.get("hlo_flops_per_env_step")
            best = f"{r['env_steps_per_s_best']:.3g}" if r.get("env_steps_per_s_best") else ""
            name = r["experiment"].split(":", 1)[1]
            what = next((", ".join([f"{k}={v}" for k, v in env.items()] + [f"{k}={v}" for k, v in ch.items()])
                         for n, env, ch in VARIANTS if n == name), "")
            lines.append(f"| {name} | `{what or '-'}` | "
                         f"{r['env_steps_per_s']:.3g} | {f'{sp:.2f}x' if sp else ''} | {best} | "
                         f"{r.get('cpu_util', float('nan')):.2f} | {r.get('env_steps_per_cpu_s', float('nan')):.3g} | "
                         f"{f'{sp_cpu:.2f}x' if sp_cpu else ''} | {r['compile_s']:.2f} | {f'{flops:.0f}' if flops else ''} |")
    st = [r for r in records if r["experiment"].startswith("study:")]
    if st:
        lines.append("")
        lines.append("Studies (simulation timed apart from compile; lane compaction's lane-steps as a fraction of "
                     "full-length walks):")
        lines.append("")
        lines.append("| study | kind | walks | walks/s | simulate s | lane-steps | M lane-steps/s | compile s |")
        lines.append("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |")
        for r in st:
            lines.append(f"| {r['study']} | {r['study_kind']} | {r['walks']} | {r['walks_per_s']:.1f} | "
                         f"{r['simulate_s']:.1f} | {r['lane_steps_fraction']:.0%} | {r['env_steps_per_s'] / 1e6:.3f} | "
                         f"{r['compile_s']:.1f} |")
    cost = {}
    for r in main:
        if r["engine"] == "jaxbiped" and "hlo_flops_one_step" in r:
            cost[r["dtype"]] = r
    if cost:
        lines.append("")
        lines.append("HLO cost analysis of one closed-loop step + metrics update (one env, unbatched, new state kept): "
                     + "; ".join(f"{k}: {v['hlo_flops_one_step']:.0f} flops, "
                                 f"{v.get('hlo_transcendentals_one_step', float('nan')):.0f} transcendentals"
                                 for k, v in sorted(cost.items())))
    return "\n".join(lines)


def _worker_main(kind, spec_json):
    """Worker loop: one JSON request per stdin line ({"batch": B} or {"extra": true}), one answer per line."""
    spec = json.loads(spec_json)
    session = {"jaxbiped": _jaxbiped_session, "mujoco": _mujoco_session, "mjx": _mjx_session,
               "study": _study_session}[kind]
    measure, extra = session(spec)
    print(_RESULT + json.dumps("ready"), flush=True)
    for line in sys.stdin:
        req = json.loads(line)
        ans = extra() if req.get("extra") else measure(req if kind == "study" else int(req["batch"]))
        print(_RESULT + json.dumps(ans), flush=True)


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--worker":
        _worker_main(sys.argv[2], sys.argv[3])
    else:
        print("usage: jaxbiped bench [--json PATH] [--quick] (this module's --worker mode is internal)",
              file=sys.stderr)
        sys.exit(2)
