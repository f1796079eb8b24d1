"""Sweep runner: equals a Python loop, sharding does not change results, resume is exact, the CLI runs end
to end, and a sweep compiles once."""
import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from jaxbiped import metrics
from jaxbiped import pipeline
from jaxbiped.study import store
from jaxbiped.study import spec as specs
from jaxbiped.study import runner
from jaxbiped.errors import SpecError
from jaxbiped import engine

TINY = """
[sweep]
name = "tiny"
chunk_size = {chunk}
duration = 1.8
cycle_step = 0
dtype = "float64"
seed = 3
[defaults]
walk_steps = 1
"push.duration_ms" = 150
"push.start" = 1.2
[[axis]]
name = "comp.variant"
values = ["none", "quintic"]
[[axis]]
name = "push.force"
values = [0.0, 80.0]
[ensemble]
n = 2
[ensemble.perturb]
"push.phase" = {{uniform = [0.0, 0.05]}}
"""


def _spec(tmp_path, chunk=4, name="tiny.toml"):
    p = tmp_path / name
    p.write_text(TINY.format(chunk=chunk))
    return specs.load_spec(p)


def _tol(name):
    """How closely two float64 runs of the same walk in differently compiled programs agree (an unbatched
    one-run program against a sweep's, shards compiled for another per-device batch, a warm-start prefix;
    lanes of one program at any chunk size agree bit for bit, tests/study/test_lanes.py). Two programs round
    differently, and a discrete event near its threshold (the support switch's contact confirmation, ``metrics.loaded``) can then come one step apart:
    lengths differ by up to 3e-5 m (measured: base rise 1.7e-5 m, ZMP 2.9e-5 m on an unpushed walk; with the
    cone switched off the lanes agree bit for bit), a fall time by a step, and the compensator's largest jump
    of its desired acceleration (m/s^2) on a falling run by 1e-3 relative (measured), and so does the peak
    joint torque (measured 1.0e-3 relative) (docs/design-notes.md section 9). The outcomes are asserted equal
    separately."""
    if name == "t_fall":
        return dict(rtol=0.0, atol=2e-3)
    if name in ("zdd_desired_max_jump", "tau_max_Nm"):
        return dict(rtol=2e-3, atol=1e-4)
    return dict(rtol=1e-6, atol=5e-5)


def _arrays(ds):
    return {m: np.asarray(ds[m].values) for m in runner.FIELDS}


def test_spec_points_and_units(tmp_path):
    spec = _spec(tmp_path)
    assert spec.shape == (2, 2, 2) and spec.n_runs == 8
    assert spec.defaults["push.duration"] == pytest.approx(0.15)  # _ms suffix -> SI
    cols = specs.point_table(spec)
    params = specs.build_params(spec, cols, slice(0, 8))
    # C order: variant, force, member
    np.testing.assert_array_equal(np.asarray(params.comp.kind), [0, 0, 0, 0, 1, 1, 1, 1])
    np.testing.assert_array_equal(np.asarray(params.comp.order), [5] * 8)
    np.testing.assert_array_equal(np.asarray(params.push.force), [0, 0, 80, 80] * 2)
    start = np.asarray(params.push.start)
    assert np.all((start >= 1.2) & (start <= 1.2 + 2 * 0.05))  # phase 0 + jitter of the cycle from step 0
    assert len(np.unique(start)) == 4  # seeded jitter: one draw per force and member ...
    np.testing.assert_array_equal(start[:4], start[4:])  # ... shared by both variants (paired)


def test_sweep_equals_python_loop(tmp_path):
    """A sweep (its 8 runs through a pool of 4 lanes) equals a Python loop over its points, one run at a time,
    within _tol. (Other lane counts, through sharding: test_two_processes_jax_distributed_equal_one; a run's
    independence of its lane and neighbours: tests/study/test_lanes.py.)"""
    spec4 = _spec(tmp_path, chunk=4)
    ds4 = runner.run_sweep(spec4, tmp_path / "a.zarr", progress=False)
    a4 = _arrays(ds4)
    # the paired design, on the stored draws: both variants' members met the same phase jitter
    j = ds4["jitter_push.phase"]
    np.testing.assert_array_equal(j.sel({"comp.variant": "none"}).values, j.sel({"comp.variant": "quintic"}).values)
    assert len(np.unique(j.values)) == 4 and json.loads(ds4.attrs["paired_axes"]) == ["comp.variant"]
    # a Python loop over the same points, one run at a time
    cols = specs.point_table(spec4)
    cfg = pipeline.Config(pipeline.StepConfig(dt=spec4.dt), n_steps=int(round(spec4.duration / spec4.dt)),
                          record_every=1)
    one = jax.jit(lambda p: metrics.evaluate_from_params(cfg, p))
    batched = specs.build_params(spec4, cols, slice(0, 8))
    for i in range(8):
        p_i = jax.tree_util.tree_map(lambda x: x[i], batched)
        m = one(p_i)
        idx = np.unravel_index(i, spec4.shape)
        for name in runner.FIELDS:
            np.testing.assert_allclose(np.asarray(getattr(m, name), float), a4[name][idx].astype(float),
                                       **_tol(name), err_msg=f"{name} run {i}")
    # the physics is not trivial: the 80 N pushes fall, the unpushed walks do not
    assert not a4["fell"][:, 0].any() and a4["fell"][:, 1].all()
    assert not a4["diverged"].any()
    assert np.all(ds4["success"].values[:, 0] == 1.0)


def test_resume_equals_uninterrupted_and_compiles_once(tmp_path, monkeypatch):
    spec = _spec(tmp_path, chunk=2)
    compiles = []
    real = runner._compile_evaluator
    monkeypatch.setattr(runner, "_compile_evaluator", lambda *a: compiles.append(1) or real(*a))
    full = _arrays(runner.run_sweep(spec, tmp_path / "full.zarr", progress=False))
    n_compiled = len(engine.PROGRAMS)
    assert len(compiles) == 1  # four chunks, one compiled program
    assert runner.run_sweep(spec, tmp_path / "part.zarr", progress=False, max_chunks=2) is None
    assert store.Store(tmp_path / "part.zarr", spec, resume=True).done().tolist() == [True, True, False, False]
    with pytest.raises(SpecError, match="exists; pass --resume"):
        runner.run_sweep(spec, tmp_path / "part.zarr", progress=False)
    resumed = _arrays(runner.run_sweep(spec, tmp_path / "part.zarr", resume=True, progress=False))
    for m in runner.FIELDS:
        np.testing.assert_array_equal(full[m], resumed[m], err_msg=m)
    # one evaluator per static Config: the partial and resumed sweeps (new values, same Config and chunk
    # size) reuse the first's, and each sweep compiles its program once, not once per chunk (a repeated
    # compile of the same program is a hit in the compilation cache, tests below)
    assert len(engine.PROGRAMS) == n_compiled
    assert len(compiles) == 3


@pytest.mark.slow
def test_cli_sweep_and_plot_end_to_end(tmp_path):
    """The CLI's sweep, its plots and the labeled store; a second sweep to an existing output is a one-line
    error; a rerun loads its programs from the compilation cache with identical results."""
    spec_file = tmp_path / "map.toml"
    spec_file.write_text(textwrap.dedent("""
        [sweep]
        chunk_size = 4
        duration = 1.5
        cycle_step = 0
        [defaults]
        walk_steps = 1
        [[axis]]
        name = "comp.variant"
        values = ["none", "quintic"]
        [[axis]]
        name = "push.force"
        linspace = [0.0, 40.0, 2]
        [[axis]]
        name = "push.phase"
        values = [0.0, 0.1]
    """))
    out = tmp_path / "res" / "map.zarr"
    cmd = [sys.executable, "-m", "jaxbiped", "sweep", str(spec_file), "--out", str(out), "--quiet"]
    cache = tmp_path / "cache"  # the CLI stores its compiled programs (JAX's persistent cache)
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAXBIPED_CACHE_DIR=str(cache))
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    entries = sorted(p.name for p in cache.glob("*-cache"))
    assert any(e.startswith("jit_run") for e in entries), entries  # the sweep's program (compiles > 1 s)
    assert "success" in r.stdout
    for f in ("stability_map.png", "stability_map.pdf", "margin_map.png", "survivable_push.png"):
        assert (tmp_path / "res" / f).stat().st_size > 1000, f
    import xarray as xr

    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # consolidated metadata: no "failed to open" warning
        ds = xr.open_zarr(str(out))  # the one line a scientist types
    assert dict(ds["success"].sizes) == {"comp.variant": 2, "push.force": 2, "push.phase": 2, "member": 1}
    # per cell: the counts and the rate's Wilson interval
    assert dict(ds["n_valid"].sizes) == {"comp.variant": 2, "push.force": 2, "push.phase": 2}
    assert np.all(ds["success_ci_low"].values <= ds["success_rate"].values)
    assert np.all(ds["success_rate"].values <= ds["success_ci_high"].values)
    meta = json.loads(ds.attrs["jaxbiped_meta"])
    assert meta["dtype"] == "float32" and "push.phase" in meta["spec_text"]
    r = subprocess.run([sys.executable, "-m", "jaxbiped", "plot", str(out), "--out", str(tmp_path / "p")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert (tmp_path / "p" / "stability_map.png").exists()
    # existing output without --resume: one line, exit 2, no traceback
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "--resume" in r.stderr
    # a rerun loads the compiled programs from the cache (nothing new compiled and stored) and gives the same
    # results bit for bit
    r = subprocess.run(cmd[:-3] + ["--out", str(tmp_path / "again.zarr"), "--no-plot", "--quiet"],
                       capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    # JAX stores only programs that took over 1 s to compile, so a small program near that line may be stored by
    # either run; the sweep's own program must come from the cache, not be compiled and stored again
    again = sorted(p.name for p in cache.glob("*-cache"))
    assert set(entries) <= set(again), (entries, again)
    assert [e for e in again if e.startswith("jit_run")] == [e for e in entries if e.startswith("jit_run")]
    a, b = _arrays(ds), _arrays(store.open_results(tmp_path / "again.zarr"))
    for m in runner.FIELDS:
        np.testing.assert_array_equal(a[m], b[m], err_msg=m)


@pytest.mark.slow
def test_two_processes_jax_distributed_equal_one(tmp_path):
    """Two processes on loopback (jax.distributed) split the chunks of one store; the result equals a
    single-process run, whose chunks are sharded over two devices, and that equals an unsharded run."""
    import socket

    spec_file = tmp_path / "tiny.toml"
    spec_file.write_text(TINY.format(chunk=2))
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    # the single-process reference through the CLI too (the same local devices per process; this test process
    # has x64 enabled, under which XLA may fuse, and round, the same program differently)
    subprocess.run([sys.executable, "-m", "jaxbiped", "sweep", str(spec_file), "--out", str(tmp_path / "one.zarr"),
                    "--quiet", "--no-plot"], check=True, capture_output=True, env=env, timeout=400)
    ref = _arrays(store.open_results(tmp_path / "one.zarr"))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "two.zarr"
    procs = [subprocess.Popen([sys.executable, "-m", "jaxbiped", "sweep", str(spec_file), "--out", str(out),
                               "--quiet", "--no-plot", "--coordinator", f"127.0.0.1:{port}", "--num-processes",
                               "2", "--process-id", str(i)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, env=env) for i in range(2)]
    for p in procs:
        _, err = p.communicate(timeout=400)
        assert p.returncode == 0, err[-2000:]
    two = _arrays(store.open_results(out))
    for m in runner.FIELDS:
        np.testing.assert_array_equal(two[m], ref[m], err_msg=m)
    # the CLI's chunks are sharded over its 2 CPU devices; this process has one: the outcomes are identical
    # and the float metrics agree within _tol (the sharded program is compiled for a per-device batch of 1 and
    # XLA may fuse it differently)
    assert len(jax.devices()) == 1
    one = _arrays(runner.run_sweep(specs.load_spec(spec_file), tmp_path / "in_process.zarr", progress=False))
    for m in ("fell", "diverged"):
        np.testing.assert_array_equal(one[m], ref[m], err_msg=m)
    for m in runner.FIELDS:
        np.testing.assert_allclose(one[m].astype(float), ref[m].astype(float), **_tol(m), err_msg=m)


def test_random_mode_is_seeded_and_labeled(tmp_path):
    spec_text = textwrap.dedent("""
        [sweep]
        mode = "random"
        samples = 5
        seed = 42
        duration = 1.8
        cycle_step = 0
        [defaults]
        walk_steps = 1
        [[axis]]
        name = "push.force"
        range = [0.0, 40.0]
        [[axis]]
        name = "push.phase"
        range = [0.0, 0.1]
    """)
    (tmp_path / "r.toml").write_text(spec_text)
    spec = specs.load_spec(tmp_path / "r.toml")
    a, b = specs.point_table(spec), specs.point_table(spec)
    np.testing.assert_array_equal(a["push.force"], b["push.force"])  # seeded: the same points twice
    assert np.all((a["push.force"] >= 0) & (a["push.force"] <= 40)) and len(np.unique(a["push.force"])) == 5
    ds = runner.run_sweep(spec, tmp_path / "r.zarr", progress=False)
    assert dict(ds["success"].sizes) == {"sample": 5, "member": 1}
    np.testing.assert_allclose(ds["push.force"].values, a["push.force"])
    # the forces decide: the larger pushes are the falls
    f, ok = ds["push.force"].values, ds["success"].values[:, 0]
    assert ok[f < 10].all() and not ok[f > 35].any()


WARM = """
[sweep]
duration = {duration}
warm_start = {warm}
cycle_step = 0
chunk_size = 8
dtype = "float64"
[defaults]
walk_steps = 2
"push.start" = 1.9
"push.duration" = 0.15
[[axis]]
name = "comp.variant"
values = ["none", "cubic", "quintic", "ref9"]
[[axis]]
name = "push.force"
values = [0.0, 100.0]
"""


def test_warm_start_equals_runs_from_standing(tmp_path):
    """Starting each run from the undisturbed walk's state 0.05 s before its push gives the metrics of
    simulating it from standing (same end time), for every compensator variant."""
    (tmp_path / "full.toml").write_text(WARM.format(duration=2.6, warm=0.0))
    # the runs start at 1.8 s: the last 0.2 s grid point (SEGMENT_STEPS) at least 0.05 s before the push
    (tmp_path / "warm.toml").write_text(WARM.format(duration=round(2.6 - 1.8, 6), warm=0.05))
    full = _arrays(runner.run_sweep(specs.load_spec(tmp_path / "full.toml"), tmp_path / "f.zarr", progress=False))
    warm = _arrays(runner.run_sweep(specs.load_spec(tmp_path / "warm.toml"), tmp_path / "w.zarr", progress=False))
    # bit for bit: the undisturbed walk is simulated in the sweep's own program, one segment per link of its
    # chain, the same arithmetic as the from-standing runs
    for m in runner.FIELDS:
        np.testing.assert_array_equal(warm[m], full[m], err_msg=m)
    assert full["fell"][:, 1].any() and not full["fell"][:, 0].any()  # not vacuous
    # a compensator whose dead zone the undisturbed walk already crosses is refused (it would act before the push)
    (tmp_path / "dz.toml").write_text(WARM.format(duration=0.8, warm=0.05).replace("[defaults]\n",
                                                                                  '[defaults]\n"comp.d0" = 1e-4\n'))
    with pytest.raises(SpecError, match="would already act before the push"):
        runner.run_sweep(specs.load_spec(tmp_path / "dz.toml"), tmp_path / "dz.zarr", progress=False)
    assert not (tmp_path / "dz.zarr").exists()  # refused before the store is created
    # a warm start is refused where the walk before the push differs between runs
    bad = WARM.format(duration=1.0, warm=0.05) + '[[axis]]\nname = "robot.m_base"\nvalues = [9.0, 11.0]\n'
    (tmp_path / "bad.toml").write_text(bad)
    with pytest.raises(SpecError, match="warm_start needs every axis"):
        specs.load_spec(tmp_path / "bad.toml")


def test_compilation_cache_dir_from_environment(tmp_path):

    assert engine.compilation_cache_dir({"JAXBIPED_CACHE_DIR": str(tmp_path)}) == tmp_path
    for off in ("off", "0", "", "None"):
        assert engine.compilation_cache_dir({"JAXBIPED_CACHE_DIR": off}) is None
    assert engine.compilation_cache_dir({"XDG_CACHE_HOME": str(tmp_path)}) == tmp_path / "jaxbiped" / "xla"
    assert not engine.enable_compilation_cache(None)
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert not engine.enable_compilation_cache(blocker / "sub")  # cannot be created: no cache, no error


def test_tiny_spec_points_and_params(tiny_spec):
    """The point table and the batched parameters of a sweep file, without simulating: C order of the axes,
    the variant table's kind and order, SI values."""
    spec = specs.load_spec(tiny_spec)
    assert spec.shape == (2, 2, 1) and spec.n_runs == 4 and spec.chunk_size == 4
    cols = specs.point_table(spec)
    assert cols["push.force"].tolist() == [0.0, 0.0, 10.0, 10.0]
    assert cols["comp.variant"].tolist() == ["none", "quintic", "none", "quintic"]
    p = specs.build_params(spec, cols, slice(None))
    assert np.asarray(p.push.force).tolist() == [0.0, 0.0, 10.0, 10.0]
    assert np.asarray(p.comp.kind).tolist() == [0.0, 1.0, 0.0, 1.0] and np.asarray(p.comp.order).tolist() == [5.0] * 4
    assert np.asarray(p.walk_steps).tolist() == [1.0] * 4 and np.allclose(np.asarray(p.push.start), 1.2)
