"""What every row of the benchmark shares: its settings (batches, dtypes, call sizes, the variants, the task's
time step and pushes), the sizing and timing of calls, and the worker's own readings (peak resident memory,
CPU seconds, load, XLA's cost analysis). The package's face (``jaxbiped.study.bench``) describes what is
timed and how.
"""
from __future__ import annotations

import math
import os
import resource
import statistics
import sys
import time
from pathlib import Path

BATCHES = (1, 64, 256, 1024, 4096, 16384)
QUICK_BATCHES = (64,)  # one compile per dtype: the smoke test of the harness (batch 1 is tested in tests/pipeline)
DTYPES = ("float32", "float64")
QUICK_STEPS = 20
TARGET_S = 1.0
REPEATS = 3
FLAG_BATCH = 4096
FLAG_ROUNDS = 3
WORKER_TIMEOUT_S = 1200.0  # [s] a worker's longest answer (its set-up, or one batch: compile and timed calls)
VWIDTH = "--xla_cpu_prefer_vector_width=512"
# Variants of the jaxbiped float32 measurement at FLAG_BATCH, each in its own process: (name, extra environment,
# spec changes). "package" is what the package runs for a long sweep (its compile options for throughput,
# parameters as runtime data); the others change one thing.
VARIANTS = (
    ("package", {}, {}),
    ("classic_emitters", {"JAXBIPED_EMITTERS": "classic"}, {}),
    ("vector_width_512", {"XLA_FLAGS": VWIDTH}, {}),
    ("xla_elementary", {"JAXBIPED_ELEMENTARY": "xla"}, {}),  # XLA's sin/cos/exp/log/rsqrt (physics/elementary.py)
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
RATE_GUESS = {"jaxbiped": {1: 4e4, 64: 7e5, 256: 9e5, 1024: 1.1e6, 4096: 1.2e6, 16384: 1.2e6},
              "mujoco": {1: 6.5e4, 64: 1.8e5, 256: 1.8e5, 1024: 1.8e5, 4096: 1.8e5, 16384: 1.8e5}}
RESULT_PREFIX = "BENCH_RESULT "  # a worker's answer: this, then one line of JSON
RECORD_FIELDS = ("engine", "dtype", "batch", "env_steps_per_s", "compile_s", "peak_rss_mb", "n_steps")


def guess(kind, batch):
    """A first guess of ``kind``'s ("jaxbiped", "mujoco") env-steps/s at ``batch`` (``RATE_GUESS``'s nearest
    batch, on a log scale), to size the first call."""
    table = RATE_GUESS[kind]
    return table[min(table, key=lambda b: abs(math.log(b) - math.log(batch)))]


def steps_for(rate, batch, target_s, lo=10, hi=200_000):
    """Steps per call for a call of ``batch`` envs to take about ``target_s`` [s] at ``rate`` env-steps/s,
    within [lo, hi]."""
    return int(min(hi, max(lo, round(target_s * rate / batch))))


def peak_rss_mb():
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


def cpu_s():
    """User + system CPU seconds of this process, all threads."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def loadavg():
    """1-minute system load average (other processes competing for the cores make every number here slower)."""
    try:
        return os.getloadavg()[0]
    except (AttributeError, OSError):
        return None


def timed(call, batch, n_steps, repeats):
    """(fields, last result): ``call()`` timed ``repeats`` times, each call ``batch`` envs x ``n_steps`` steps.
    fields: env_steps_per_s (of the median call), times_s, env_steps_per_s_best (the fastest), cpu_s (this
    process's over the calls), cpu_util (cores busy) and env_steps_per_cpu_s."""
    times, out = [], None
    cpu0 = cpu_s()
    for _ in range(repeats):
        tr = time.perf_counter()
        out = call()
        times.append(time.perf_counter() - tr)
    cpu = cpu_s() - cpu0
    work = batch * n_steps
    return dict(env_steps_per_s=work / statistics.median(times), times_s=times,
                env_steps_per_s_best=work / min(times), cpu_util=cpu / sum(times),
                env_steps_per_cpu_s=work * len(times) / cpu, cpu_s=cpu), out


def log_stderr(msg):
    """Print a progress line to stderr (a worker's stdout carries its answers)."""
    print(msg, file=sys.stderr, flush=True)


def hlo_cost(compiled, n_env_steps):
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
