"""The benchmark's harness: worker processes (fresh interpreters: XLA_FLAGS and x64 are read when JAX
starts) that measure one batch size per request, each row's engine in its own (``Worker``), taking turns
batch by batch (``ask_alone``), with a timeout per answer; the variants in interleaved rounds
(``flag_experiment``), the study files (``study_rows``), and ``run``, the whole benchmark.
"""
from __future__ import annotations

import json
import os
import platform
import queue
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from jaxbiped.study.bench.jaxbiped_engine import jaxbiped_session, warm_state_file
from jaxbiped.study.bench.measure import (BATCHES, DTYPES, FLAG_BATCH, FLAG_ROUNDS, QUICK_BATCHES, QUICK_STEPS,
                                          REPEATS, RESULT_PREFIX, TARGET_S, VARIANTS, WORKER_TIMEOUT_S)
from jaxbiped.study.bench.mjx_rollout import mjx_available, mjx_session
from jaxbiped.study.bench.mujoco_rollout import mujoco_available, mujoco_session, mujoco_version
from jaxbiped.study.bench.report import add_ratios
from jaxbiped.study.bench.studies import default_studies, study_session

# The sessions a worker can run: kind -> session(spec) -> (measure(request) -> record, extra() -> dict)
SESSIONS = {"jaxbiped": jaxbiped_session, "mujoco": mujoco_session, "mjx": mjx_session, "study": study_session}


class Worker:
    """A worker process (fresh interpreter) that measures one batch size per request, so that the engines can
    be measured batch by batch, close in time (under the same load from other processes). A request that
    gets no answer within ``timeout_s`` (a hung program) ends the worker: its error names the request, and
    the benchmark goes on without it. kind: "jaxbiped", "mujoco", "mjx" or "study" (``SESSIONS``); spec: the
    session's settings (JSON-able); env_extra: environment changes (XLA_FLAGS appended to); cmd: the command
    (default: this package's worker mode, ``python -m jaxbiped.study.bench --worker KIND SPEC``)."""

    def __init__(self, kind, spec, env_extra=None, timeout_s=None, cmd=None):
        env = dict(os.environ)
        for k, v in (env_extra or {}).items():
            env[k] = (env.get(k, "") + " " + v).strip() if k == "XLA_FLAGS" else v
        self.name = f"{kind} {spec.get('dtype', '')} {spec.get('experiment', '')}".strip()
        self.error = None
        self.timeout_s = WORKER_TIMEOUT_S if timeout_s is None else timeout_s
        cmd = cmd or [sys.executable, "-m", "jaxbiped.study.bench", "--worker", kind, json.dumps(spec)]  # __main__.py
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
            if line.startswith(RESULT_PREFIX):
                return json.loads(line[len(RESULT_PREFIX):])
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


def proc_cpu_s(pid):
    """CPU seconds (user + system) that process ``pid`` has used so far, from /proc (None where there is no
    /proc or the process is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def flag_experiment(base, state_file, log, rounds=FLAG_ROUNDS):
    """jaxbiped float32 at batch FLAG_BATCH under each of ``VARIANTS`` (one process each: XLA reads its flags
    at start): all compiled first, then timed in ``rounds`` interleaved rounds so that the variants share the
    same background load; one record per variant with the times of all rounds."""
    workers, recs, errors = [], {}, []
    try:
        for name, env, change in VARIANTS:
            experiment = f"variant:{name}"
            log(f"{experiment}: environment {env or '(unchanged)'}, spec {change or '(unchanged)'}, float32 batch "
                f"{FLAG_BATCH}")
            workers.append((experiment, Worker("jaxbiped", dict(base, dtype="float32", state_file=state_file,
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


def ask_alone(w, workers, request, log):
    """``w.ask(request)``, with the CPU seconds the other workers used meanwhile in the record
    (``other_workers_cpu_s``): they should be idle. A harness whose idle workers compete with the measured
    one would measure itself (measured: float32 at 1.29 M env-steps/s beside a competing float64 worker, 2.27 M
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
    return platform.processor() or "unknown"


def run(batches=None, dtypes=DTYPES, quick=False, flags=None, use_mujoco=True, target_s=TARGET_S,
        repeats=REPEATS, log=print, studies=None, mjx=False):
    """Run the benchmark; returns (records, errors): the list of records (see the package's docstring and
    ``RECORD_FIELDS``) and a list of one-line messages of workers that failed (their records are missing).

    quick: ``QUICK_BATCHES``, ``QUICK_STEPS`` steps per call, from the initial pose, no variants.
    flags: run the variants (``VARIANTS``) at batch ``FLAG_BATCH`` float32 (default: not quick).
    studies: sweep or boundary files whose throughput (walks/s) is timed in a worker of their own (default:
    ``default_studies()`` unless quick; [] for none).
    mjx: also time MJX on the MuJoCo rows' task (``MjxSession``), in a worker of its own.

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
        warm_state_file(state_file, quick)
        parts = [main_rows(base, state_file, batches, dtypes, quick, use_mujoco, mjx, log)]
        if flags:
            parts.append(flag_experiment(base, state_file, log))
        if studies:
            parts.append(study_rows(studies, log))
    for recs, errs in parts:
        records += recs
        errors += errs
    machine = dict(cpu_model=cpu_model(), mujoco_version=mujoco_version())
    for r in records:
        r.update(machine)
    add_ratios(records)
    for e in errors:
        log(f"error: {e}")
    return records, errors


def main_rows(base, state_file, batches, dtypes, quick, use_mujoco, mjx, log):
    """(records, errors) of the main table: a worker per dtype (``jaxbiped_engine.JaxbipedSession``), one for
    MuJoCo and one for MJX where asked and installed, taking turns batch by batch (``ask_alone``), then with
    ``quick`` off the HLO costs of one unbatched step added to the jaxbiped records. base: the workers' spec
    (target_s, repeats, n_steps); state_file: the batch's start state (``jaxbiped_engine.warm_state_file``)."""
    workers = [Worker("jaxbiped", dict(base, dtype=d, state_file=state_file)) for d in dtypes]
    if use_mujoco and mujoco_available():
        workers.append(Worker("mujoco", dict(base)))
    elif use_mujoco:
        log("mujoco: not installed, skipped")
    if mjx and mjx_available():
        workers.append(Worker("mjx", dict(base)))
    elif mjx:
        log("mjx: mujoco-mjx not installed, skipped")
    records, errors = [], []
    try:
        for batch in batches:
            log(f"batch {batch}: " + ", ".join(w.name for w in workers))
            for w in workers:
                rec = ask_alone(w, workers, {"batch": batch}, log)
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
    return records, errors


def study_rows(studies, log):
    """(records, errors) of the study files ``studies`` (paths), timed one after the other in one worker
    (``studies.study_session``)."""
    log("studies: " + ", ".join(str(p) for p in studies))
    records, errors = [], []
    w = Worker("study", {})
    try:
        for path in studies:
            rec = w.ask({"study": str(path)})
            records += [rec] if rec else []
    finally:
        w.close()
        errors += [w.error] if w.error else []
    return records, errors


def worker_main(kind, spec_json):
    """A worker's loop (``python -m jaxbiped.study.bench --worker KIND SPEC``): the session of ``kind`` set up
    from ``spec_json``, then one JSON request per stdin line ({"batch": B}, {"study": path} or {"extra": true}),
    one answer per stdout line (``RESULT_PREFIX`` and JSON)."""
    spec = json.loads(spec_json)
    measure, extra = SESSIONS[kind](spec)
    print(RESULT_PREFIX + json.dumps("ready"), flush=True)
    for line in sys.stdin:
        req = json.loads(line)
        ans = extra() if req.get("extra") else measure(req if kind == "study" else int(req["batch"]))
        print(RESULT_PREFIX + json.dumps(ans), flush=True)
