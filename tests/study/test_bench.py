"""`jaxbiped bench --quick`: runs end to end and writes valid records; bad arguments exit 2."""
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from jaxbiped.study import bench
from jaxbiped.study.bench import harness, measure, mjx_rollout, studies


def _cli(*args, timeout=170):
    return subprocess.run([sys.executable, "-m", "jaxbiped", "bench", *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.slow
def test_quick_bench_writes_valid_json(tmp_path):
    """`--quick` for both dtypes (each in its own worker process, as the benchmark runs them)."""
    path = tmp_path / "bench.json"
    p = _cli("--quick", "--json", str(path), timeout=480)
    assert p.returncode == 0, p.stderr[-3000:]
    records = json.loads(path.read_text())
    assert isinstance(records, list) and records
    for r in records:
        for k in bench.RECORD_FIELDS:
            assert k in r, (k, r)
        assert r["engine"] in ("jaxbiped", "mujoco")
        assert r["dtype"] in ("float32", "float64")
        for k in ("env_steps_per_s", "compile_s", "peak_rss_mb"):
            assert isinstance(r[k], (int, float)) and math.isfinite(r[k]) and r[k] > 0, (k, r)
        assert isinstance(r["n_steps"], int) and r["n_steps"] == bench.QUICK_STEPS
    jb = {(r["dtype"], r["batch"]) for r in records if r["engine"] == "jaxbiped"}
    assert jb == {(dtype, b) for b in bench.QUICK_BATCHES for dtype in bench.DTYPES}
    if bench.mujoco_available():
        mj = [r for r in records if r["engine"] == "mujoco"]
        assert {r["batch"] for r in mj} == set(bench.QUICK_BATCHES)
        for r in records:
            if r["engine"] == "jaxbiped":
                assert r["ratio"] == pytest.approx(
                    r["env_steps_per_s"] / next(m["env_steps_per_s"] for m in mj if m["batch"] == r["batch"]))
    # the other workers were idle while each one measured (the harness does not measure itself)
    for r in records:
        assert 0.0 <= r["other_workers_cpu_s"] < 1.0, r
    assert r["cpu_model"] and "warning" not in p.stderr
    # the table printed on stdout has one row per record
    assert p.stdout.count("\n| jaxbiped |") + p.stdout.count("\n| mujoco |") == len(records)


@pytest.mark.parametrize("args", [["--batches", "0"], ["--batches", "a,b"], ["--dtypes", "float16"],
                                  ["--json", "/nonexistent-folder/x.json"], ["--json", "/proc/x.json"],
                                  ["--frobnicate"]])
def test_bad_arguments_exit_2(args, capsys):
    from jaxbiped import cli

    try:
        rc = cli.main(["bench", *args])
    except SystemExit as e:  # argparse's own errors
        rc = e.code
    assert rc == 2
    assert "error" in capsys.readouterr().err.strip().splitlines()[-1]


def test_format_table_and_ratio_columns():
    recs = [dict(engine="jaxbiped", dtype="float32", batch=64, env_steps_per_s=2e5, compile_s=5.0,
                 peak_rss_mb=700.0, n_steps=100, ratio=2.0, experiment="main"),
            dict(engine="mujoco", dtype="float64", batch=64, env_steps_per_s=1e5, compile_s=0.1,
                 peak_rss_mb=300.0, n_steps=100, experiment="main"),
            dict(engine="jaxbiped", dtype="float32", batch=4096, env_steps_per_s=3e5, compile_s=5.0,
                 peak_rss_mb=700.0, n_steps=100, experiment="variant:package", xla_flags="",
                 speedup_vs_default_flags=1.0, hlo_flops_per_env_step=3000.0)]
    text = bench.format_table(recs)
    assert "| jaxbiped | float32 | 64 | 100 | 2e+05 |" in text and "2.00x" in text
    assert "| package | `-` | 3e+05 | 1.00x |" in text


@pytest.mark.skipif(not bench.mjx_available(), reason="mujoco-mjx not installed")
def test_mjx_row_runs_the_mujoco_task():
    """The MJX row (``--mjx``): MJX steps the C rollout's task (same model, initial states, servo targets), so
    in float64 (x64 is on in the tests) its states after 30 steps equal MuJoCo's C rollout's to round-off;
    its record, the ratio column and the CLI's error without MJX."""
    import mujoco
    from mujoco import rollout

    batch, n = 3, 30
    session = mjx_rollout.MjxSession({"target_s": 0.05, "repeats": 1, "n_steps": n})
    qpos, qvel = session.run(batch, n)
    task = session.task
    sspec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    x = np.empty(mujoco.mj_stateSize(task.m, sspec))
    mujoco.mj_getState(task.m, task.d, x, sspec)
    x0 = np.tile(x, (batch, 1))
    x0[:, 1 + task.m.nq] = task.base_speeds(batch)
    states, _ = rollout.rollout(task.m, mujoco.MjData(task.m), x0, task.targets(batch)[:, None, :], nstep=n)
    nq = task.m.nq
    assert np.abs(qpos - task.q0).max() > 1e-3  # the robot moved: n steps were taken, not a copy of the start
    np.testing.assert_allclose(qpos, states[:, -1, 1:1 + nq], rtol=0, atol=1e-9)
    np.testing.assert_allclose(qvel, states[:, -1, 1 + nq:1 + 2 * nq], rtol=0, atol=1e-7)
    assert len(set(np.round(qpos[:, 0], 9))) == batch  # each env its own initial speed
    rec = session.measure(batch)
    assert rec["engine"] == "mjx" and rec["dtype"] == "float64" and rec["n_steps"] == n
    assert rec["diverged_fraction"] == 0.0 and rec["backend"] == "cpu" and rec["env_steps_per_s"] > 0
    for k in bench.RECORD_FIELDS:
        assert k in rec
    jb = dict(engine="jaxbiped", dtype="float32", batch=batch, env_steps_per_s=rec["env_steps_per_s"] * 4,
              compile_s=1.0, peak_rss_mb=1.0, n_steps=n, ratio=2.0, ratio_mjx=4.0, experiment="main")
    assert "| 2.00x |  | 4.00x |" in bench.format_table([jb, rec])


@pytest.mark.slow
@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="Linux's /proc")
def test_peak_rss_is_the_workers_own():
    """A worker's peak RSS is its own program's (VmHWM): ``ru_maxrss`` carries the parent's peak over through
    fork and exec, so every worker of a full run reported at least the harness's warm-up walk."""
    big = np.ones(400_000_000 // 8)
    big += 1.0  # 400 MB resident in this process
    code = "from jaxbiped.study.bench import measure; print(measure.peak_rss_mb())"
    child = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert child.returncode == 0, child.stderr[-2000:]
    assert float(child.stdout.split()[-1]) < measure.peak_rss_mb() - 300.0
    del big


@pytest.mark.slow
def test_a_hung_worker_ends_with_an_error_not_a_hung_benchmark():
    """A worker that answers its set-up but then never answers (a deadlocked program) is killed after its
    timeout, and its error names the request."""
    code = "import time; print(%r, flush=True); time.sleep(60)" % (measure.RESULT_PREFIX + json.dumps("ready"))
    w = harness.Worker("mjx", {}, timeout_s=2.0, cmd=[sys.executable, "-c", code])
    assert w.error is None
    assert w.ask({"batch": 1024}) is None
    assert "no answer within 2 s at request {'batch': 1024}" in w.error and w.proc.poll() is not None
    assert w.ask({"batch": 1}) is None  # a failed worker is asked nothing more


def test_mjx_flag_without_mjx_is_a_usage_error(monkeypatch, capsys):
    from jaxbiped import cli

    monkeypatch.setattr(bench, "mjx_available", lambda: False)
    assert cli.main(["bench", "--quick", "--mjx"]) == 2
    assert "mujoco-mjx" in capsys.readouterr().err


def test_study_row_times_a_sweep_through_lane_compaction(lanes_spec):
    """The study row (``--studies``): a sweep file's walks, timed apart from its compile, with the lane-steps
    lane compaction ran (fewer than full-length walks: most of these pushes fall); and its line in the
    table."""
    measure_study, _ = studies.study_session({})
    rec = measure_study({"study": str(lanes_spec)})
    assert rec["walks"] == 24 and rec["study_kind"] == "sweep" and rec["experiment"] == "study:lanes"
    assert rec["walks_per_s"] == pytest.approx(24 / rec["simulate_s"])
    assert 0.0 < rec["lane_steps_fraction"] < 1.0 and rec["compile_s"] > 0.0
    assert rec["env_steps_per_s"] == pytest.approx(rec["lane_steps_fraction"] * 24 * rec["n_steps"]
                                                   / rec["simulate_s"])
    for k in bench.RECORD_FIELDS:
        assert k in rec
    assert f"| {lanes_spec} | sweep | 24 | {rec['walks_per_s']:.1f} |" in bench.format_table([rec])
