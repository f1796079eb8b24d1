"""Reliability: bad input gets a one-line error and exit 2; diverged runs are isolated and flagged; a sweep
killed with SIGKILL resumes to the identical result; float32 and float64 agree on a reduced map."""
import dataclasses
import os
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbiped import cli
from jaxbiped import metrics
from jaxbiped import pipeline
from jaxbiped.study import store
from jaxbiped.study import spec as specs
from jaxbiped.study import runner

GOOD = """
[sweep]
duration = 1.6
cycle_step = 0
[defaults]
walk_steps = 1
"push.start" = 1.2
{defaults}
[[axis]]
name = "push.force"
values = [0.0, 10.0]
{extra}
"""


def _run_cli(argv, capsys):
    try:
        rc = cli.main(argv)
    except SystemExit as e:  # argparse's own errors
        rc = e.code
    err = capsys.readouterr().err
    return rc, err


def _sweep_file(tmp_path, defaults="", extra="", raw=None):
    p = tmp_path / "s.toml"
    p.write_text(raw if raw is not None else GOOD.format(defaults=defaults, extra=extra))
    return p


# (sweep file: defaults lines, extra lines or raw text) -> a word the one-line message must contain
SPEC_CASES = [
    ('"robot.m_basse" = 1.0', "", None, "robot.m_basse"),  # unknown parameter path
    ('"robot.m_base" = "ten"', "", None, "robot.m_base"),  # wrong type
    ('"robot.m_base" = nan', "", None, "finite"),  # non-finite
    ('"robot.m_base" = -10.0', "", None, "robot.m_base"),  # negative mass
    ('"robot.l_thigh" = 0.0', "", None, "robot.l_thigh"),  # zero length
    ('"ground.k_n" = -1.0', "", None, "ground.k_n"),  # negative stiffness
    ('"push.duration" = 0.0', "", None, "push.duration"),  # zero duration
    ('"gait.T" = -1.0', "", None, "gait.T"),  # negative duration
    ('"comp.d0" = 0.12', "", None, "comp.d0"),  # d0 not smaller than the half sole
    ('"comp.ds" = 0.03', "", None, "comp.ds"),  # ds <= d0
    ('"comp.order" = 4', "", None, "order"),  # unknown polynomial order
    ('"comp.kind" = "magic"', "", None, "magic"),  # unknown compensator kind
    ('"comp.trigger" = "sometimes"', "", None, "sometimes"),  # unknown trigger
    ('"imp.hold_both" = 1.5', "", None, "imp.hold_both"),  # a double-support law that is none of 0, 1, 2
    ('"ground.k_n" = 1e12', "", None, "dt"),  # time step too large for the contact stiffness
    ('"push.start_ms" = 9000.0', "", None, "push.start"),  # push after the walk ends
    (None, None, '[defaults]\nwalk_steps = 1.5\n[[axis]]\nname = "push.force"\nvalues = [1.0]', "walk_steps"),
    ('"imp.K0" = 1.0', "", None, "imp.K0"),  # a vector leaf without an index
    ('"imp.K0[7]" = 1.0', "", None, "imp.K0[7]"),  # index out of range
    ('"push.phase" = 0.1', "", None, "push.phase"),  # axis-only name as a default
    ("", '[[axis]]\nname = "push.force"\nvalues = [1.0]', None, "twice"),  # duplicated axis
    ("", '[[axis]]\nvalues = [1.0]', None, "name"),  # axis without a name
    ("", '[[axis]]\nname = "comp.d0"\nvalues = []', None, "values"),  # empty axis
    ("", '[[axis]]\nname = "comp.d0"\nlinspace = [0.05, 0.01, 3]', None, "reversed"),  # reversed axis
    ("", '[[axis]]\nname = "comp.d0"\nvalues = [0.02]\nlinspace = [0.0, 1.0, 2]', None, "exactly one"),
    ("", '[[axis]]\nname = "comp.d0"\nrange = [0.01, 0.05]', None, "random"),  # range without random mode
    ("", '[[axis]]\nname = "push.phase"\nvalues = [1.5]', None, "push.phase"),  # phase outside [0, 1)
    ("", '[[axis]]\nname = "comp.variant"\nvalues = ["septic"]', None, "septic"),
    ("", '[ensemble]\nn = 2\n[ensemble.perturb]\n"robot.m_base" = {gauss = 1.0}', None, "normal"),
    ("", '[ensemble]\nn = 0', None, "ensemble.n"),
    (None, None, '[sweep]\nname = "x"\n[[axis]\nname = 1', "TOML"),  # malformed TOML
    (None, None, '[swep]\nname = "x"', "swep"),  # unknown section
    (None, None, '[sweep]\nchunks = 4', "sweep.chunks"),  # unknown field
    (None, None, '[sweep]\ndtype = "float16"', "sweep.dtype"),
    (None, None, '[sweep]\nchunk_size = -3', "sweep.chunk_size"),
    (None, None, '[sweep]\ndt = inf', "sweep.dt"),
]


@pytest.mark.parametrize("defaults, extra, raw, word", SPEC_CASES)
def test_bad_sweep_file(tmp_path, capsys, defaults, extra, raw, word):
    f = _sweep_file(tmp_path, defaults or "", extra or "", raw)
    rc, err = _run_cli(["sweep", str(f), "--out", str(tmp_path / "o.zarr"), "--quiet"], capsys)
    assert rc == 2, err
    assert "Traceback" not in err
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("jaxbiped")]
    assert len(lines) == 1 and word in lines[0], err
    assert not (tmp_path / "o.zarr").exists()  # refused before anything was written


def test_unreadable_empty_and_huge_sweep_files(tmp_path, run_cli):
    """Files that are not a sweep (binary, UTF-16, a folder, empty, comments only) and sweeps of absurd size
    are refused with one line naming the problem, exit 2, before anything is allocated or compiled."""
    binary = tmp_path / "binary.toml"
    binary.write_bytes(bytes(range(256)) * 4)
    utf16 = tmp_path / "utf16.toml"
    utf16.write_text(GOOD.format(defaults="", extra=""), encoding="utf-16")
    folder = tmp_path / "folder.toml"
    folder.mkdir()
    empty = tmp_path / "empty.toml"
    empty.write_text("")
    comments = tmp_path / "comments.toml"
    comments.write_text("# a sweep\n# nothing here yet\n")
    nul = tmp_path / "nul.toml"
    nul.write_text("[sweep]\nname = 'a'\n\x00\n")
    huge = _sweep_file(tmp_path, extra='[[axis]]\nname = "comp.d0"\nlinspace = [0.01, 0.05, 1000000000000]')
    product = tmp_path / "product.toml"
    product.write_text('[[axis]]\nname = "push.force"\nlinspace = [0.0, 30.0, 3000]\n'
                       '[[axis]]\nname = "push.phase"\nlinspace = [0.0, 0.9, 3000]\n')
    cases = [(binary, "not UTF-8"), (utf16, "UTF-16"), (folder, "is a folder"), (empty, "empty"),
             (comments, "empty"), (nul, "NUL"), (huge, "1,000,000,000,000 runs"), (product, "9,000,000 runs")]
    for path, word in cases:
        rc, out, err = run_cli(["sweep", str(path), "--out", str(tmp_path / "o.zarr"), "--quiet"])
        assert rc == 2, (path, err)
        lines = [ln for ln in err.strip().splitlines() if ln]
        assert len(lines) == 1 and word in lines[0] and "Traceback" not in err, (path, err)
    pf = tmp_path / "p.toml"
    pf.write_bytes(b"\xff\xfe[\x00p\x00")
    rc, _, err = run_cli(["sweep", str(_sweep_file(tmp_path)), "--out", str(tmp_path / "o.zarr"), "--params", str(pf)])
    assert rc == 2 and "parameter file" in err and "UTF-8" in err and len(err.strip().splitlines()) == 1, err


def test_bad_paths_and_files(tmp_path, capsys):
    good = _sweep_file(tmp_path)
    cases = [
        (["sweep", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "a.zarr")], "does not exist"),
        (["sweep", str(good), "--out", "/proc/forbidden/a.zarr"], "cannot be written"),
        (["sweep", str(good), "--out", str(tmp_path / "b.zarr"), "--params", str(tmp_path / "nope.toml")],
         "does not exist"),
        (["plot", str(tmp_path / "none.zarr")], "no sweep results"),
        (["simulate", "--steps", "0"], "--steps"),
        (["simulate", "--push-force", "nan"], "--push-force"),
        (["simulate", "--push-duration", "-1"], "--push-duration"),
        (["simulate", "--variant", "leap", "--out", str(tmp_path / "sim0")], "unknown compensator variant"),
        (["sweep", str(good), "--out", str(tmp_path / "c.zarr"), "--coordinator", "127.0.0.1:1"], "--num-processes"),
    ]
    pf = tmp_path / "p.toml"
    pf.write_text('[params]\n"comp.dd0" = 0.03\n')
    cases.append((["sweep", str(good), "--out", str(tmp_path / "d.zarr"), "--params", str(pf)], "comp.dd0"))
    pf2 = tmp_path / "p2.toml"
    pf2.write_text('"comp.d0" = 0.03\n')
    cases.append((["sweep", str(good), "--out", str(tmp_path / "e.zarr"), "--params", str(pf2)], "[params]"))
    pf3 = tmp_path / "p3.toml"
    pf3.write_text('[params]\n"comp.d0" = 0.5\n')
    cases.append((["simulate", "--params", str(pf3), "--out", str(tmp_path / "sim")], "half sole"))
    cases.append((["reproduce", "--params", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "rep")],
                  "does not exist"))
    for argv, word in cases:
        rc, err = _run_cli(argv, capsys)
        assert rc == 2, (argv, err)
        assert "Traceback" not in err and word in err, (argv, err)
        assert len(err.strip().splitlines()) == 1, (argv, err)


@pytest.mark.slow
def test_existing_output_resume_mismatch_and_lock(tmp_path, capsys):
    f = _sweep_file(tmp_path)
    out = tmp_path / "o.zarr"
    assert _run_cli(["sweep", str(f), "--out", str(out), "--quiet", "--no-plot"], capsys)[0] == 0
    rc, err = _run_cli(["sweep", str(f), "--out", str(out), "--quiet"], capsys)
    assert rc == 2 and "--resume" in err
    f2 = tmp_path / "s2.toml"
    f2.write_text(GOOD.format(defaults='"comp.d0" = 0.03', extra=""))
    rc, err = _run_cli(["sweep", str(f2), "--out", str(out), "--resume", "--quiet"], capsys)
    assert rc == 2 and "different sweep file" in err
    # a live writer holds the lock: a second sweep into the same output is refused
    out2 = tmp_path / "o2.zarr"
    spec = specs.load_spec(f)
    runner.run_sweep(spec, out2, progress=False, max_chunks=0)
    lock = out2.with_name(out2.name + ".lock")
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        lock.write_text(str(holder.pid))
        rc, err = _run_cli(["sweep", str(f), "--out", str(out2), "--resume", "--quiet"], capsys)
        assert rc == 2 and "being written by another sweep" in err
    finally:
        holder.kill()
        holder.wait()
    # the holder is dead: its lock is stale and the resume proceeds
    rc, err = _run_cli(["sweep", str(f), "--out", str(out2), "--resume", "--quiet", "--no-plot"], capsys)
    assert rc == 0, err
    assert not lock.exists()


def test_injected_divergence_is_flagged_and_isolated():
    """One run of a batch gets an absurd ground stiffness (bypassing validation, which would refuse it): it is
    flagged diverged (not fell), and its neighbours equal a clean batch exactly."""
    params = pipeline.canonical(dataclasses.replace(pipeline.default_params(), walk_steps=jnp.asarray(1.0)),
                                jnp.float64)
    cfg = pipeline.Config(n_steps=1500, record_every=1)
    n = 4
    batch = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), params)
    batch = dataclasses.replace(batch, push=dataclasses.replace(
        batch.push, force=jnp.array([0.0, 10.0, 20.0, 5.0]), start=jnp.full(n, 1.2)))
    bad = dataclasses.replace(batch, ground=dataclasses.replace(
        batch.ground, k_n=batch.ground.k_n.at[1].set(1e13), c_n=batch.ground.c_n.at[1].set(0.0)))
    f = jax.jit(jax.vmap(lambda p: metrics.evaluate_from_params(cfg, p)))
    clean, dirty = f(batch), f(bad)
    assert bool(dirty.diverged[1]) and not bool(dirty.fell[1])
    assert np.isfinite(float(dirty.t_fall[1]))
    assert not np.asarray(clean.diverged).any()
    for name in metrics.Metrics._fields:
        a, b = np.asarray(getattr(clean, name)), np.asarray(getattr(dirty, name))
        np.testing.assert_array_equal(a[[0, 2, 3]], b[[0, 2, 3]], err_msg=name)


KILL_SPEC = """
[sweep]
duration = 1.5
cycle_step = 0
chunk_size = 1
seed = 11
[defaults]
walk_steps = 1
"push.start" = 1.2
[[axis]]
name = "push.force"
values = [0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0]
[ensemble]
n = 1
[ensemble.perturb]
"push.phase" = {normal = 0.01}
"""


@pytest.mark.slow
def test_sigkill_then_resume_equals_uninterrupted(tmp_path):
    f = tmp_path / "k.toml"
    f.write_text(KILL_SPEC)
    spec = specs.load_spec(f)
    # Every run in a fresh CLI process, as a user runs them: this test process has x64 enabled, under which
    # XLA compiles the same float32 program with 64-bit indices and may fuse (and round) differently.
    cli = [sys.executable, "-m", "jaxbiped", "sweep", str(f), "--quiet", "--no-plot", "--out"]
    subprocess.run(cli + [str(tmp_path / "ref.zarr")], check=True, capture_output=True)
    ref = store.open_results(tmp_path / "ref.zarr")
    out = tmp_path / "killed.zarr"
    proc = subprocess.Popen([sys.executable, "-m", "jaxbiped", "sweep", str(f), "--out", str(out), "--quiet",
                             "--no-plot"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t0 = time.time()
    n_done = 0
    while time.time() - t0 < 240:
        if (out / "runs" / "done").exists():
            try:
                n_done = int(store.Store(out, spec, resume=True).done().sum())
            except Exception:  # noqa: BLE001 - the store may be mid-write: try again
                n_done = 0
            if n_done >= 1:
                break
        if proc.poll() is not None:
            break
        time.sleep(0.005)
    assert proc.poll() is None, "the sweep finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done = store.Store(out, spec, resume=True).done()
    assert 1 <= done.sum() < len(done)
    subprocess.run(cli + [str(out), "--resume"], check=True, capture_output=True)
    resumed = store.open_results(out)
    for m in runner.FIELDS:
        np.testing.assert_array_equal(np.asarray(resumed[m].values), np.asarray(ref[m].values), err_msg=m)
    # Ctrl-C after the first chunk, with the map worker process running: one line, exit 130, no traceback from
    # either process (SIGINT as a terminal sends it: to the process group)
    out2 = tmp_path / "interrupted.zarr"
    proc = subprocess.Popen([sys.executable, "-m", "jaxbiped", "sweep", str(f), "--out", str(out2)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    t0 = time.time()
    while time.time() - t0 < 240 and proc.poll() is None:
        try:
            if (out2 / "runs" / "done").exists() and store.Store(out2, spec, resume=True).done().sum() >= 1:
                break
        except Exception:  # noqa: BLE001 - mid-write: try again
            pass
        time.sleep(0.01)
    assert proc.poll() is None, "the sweep finished before it could be interrupted"
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "interrupted" in err and "Traceback" not in err, err[-2000:]


AGREE_SPEC = """
[sweep]
duration = 4.0
cycle_step = 0
chunk_size = 64
dtype = "{dtype}"
[defaults]
walk_steps = 3
[[axis]]
name = "comp.variant"
values = ["none", "quintic"]
[[axis]]
name = "push.force"
linspace = [24.0, 36.0, 5]
[[axis]]
name = "push.phase"
values = [0.0, 0.2, 0.45, 0.7]
"""


def test_float32_float64_agree_on_a_reduced_map(tmp_path):
    res = {}
    for dtype in ("float32", "float64"):
        f = tmp_path / f"{dtype}.toml"
        f.write_text(AGREE_SPEC.format(dtype=dtype))
        res[dtype] = runner.run_sweep(specs.load_spec(f), tmp_path / f"{dtype}.zarr", progress=False)
    s32, s64 = (np.asarray(res[d]["success"].values) for d in ("float32", "float64"))
    agree = np.mean(s32 == s64)
    # 40 walks: at most one disagreement allowed, and only next to the boundary (a neighbour in force
    # differs in outcome)
    assert agree >= 1 - 1.5 / s32.size, agree
    for idx in zip(*np.nonzero(s32 != s64)):
        v, i, j, m = idx
        col = s64[v, :, j, m]
        assert (i > 0 and col[i - 1] != col[i]) or (i + 1 < len(col) and col[i + 1] != col[i])
    # both maps have survivors and falls (the check is not vacuous)
    assert 0 < s64.mean() < 1
