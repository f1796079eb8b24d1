"""The critical-push search (jaxbiped.study.boundary): bisection on a synthetic evaluator with known
thresholds, its interval, and on the simulator against a fine force grid through the same compiled
evaluator (which compiles once)."""
import json
import math

import numpy as np
import pytest

from jaxbiped import cli, pipeline
from jaxbiped.physics import kinematics
from jaxbiped.errors import SpecError
from jaxbiped.study import boundary, runner, spec as specs

SYNTH = """
[[axis]]
name = "push.phase"
linspace = [0.1, 0.7, 4]
[ensemble]
n = {n}
[boundary]
name = "push.force"
range = [5.0, 45.0]
tolerance = 0.25
"""


def _spec(tmp_path, text):
    f = tmp_path / "b.toml"
    f.write_text(text)
    return specs.load_spec(f)


def test_bisection_finds_known_thresholds_to_the_tolerance(tmp_path):
    spec = _spec(tmp_path, SYNTH.format(n=40))
    true = np.array([12.3, 20.0, 31.7, 44.0])
    calls = []

    def probe(v):  # each member survives below its own threshold, true +- 1 N: the 50 % crossing is `true`
        calls.append(v.copy())
        thr = true[:, None] + np.linspace(-1.0, 1.0, 40)[None, :]
        k = (v[:, None] < thr).sum(-1)
        return k.astype(float), np.full(4, 40.0)

    res = boundary.search(spec, probe, progress=False)
    n_it = boundary.n_iterations(5.0, 45.0, 0.25)
    assert n_it == 8 and len(calls) == 2 + n_it  # 40 / 2^8 = 0.156 <= 0.25
    assert np.all(np.abs(res["force_50"] - true) <= 0.25 / 2 + 1e-9), res["force_50"]
    assert res["bracket"].tolist() == ["ok"] * 4 and res["monotone"].all()
    assert np.all(res["n_runs"] == 40 * (2 + n_it))
    # the interval holds the true crossing and F50, and its ends are probes (confident ones)
    assert np.all(res["ci_low"] <= true) and np.all(true <= res["ci_high"])
    assert np.all(res["ci_low"] <= res["force_50"]) and np.all(res["force_50"] <= res["ci_high"])
    for i in range(4):
        assert res["ci_low"][i] in res["probes"][i][:, 0] and res["ci_high"][i] in res["probes"][i][:, 0]
    # outside the range: reported, not searched (only the two bracket probes)
    thresholds = np.array([3.0, 20.0, 50.0, 20.0])
    out = boundary.search(spec, lambda v: (np.where(v < thresholds, 40.0, 0.0), np.full(4, 40.0)), progress=False)
    assert out["bracket"].tolist() == ["below", "ok", "above", "ok"]
    assert out["force_50"][0] == 5.0 and out["ci_low"][0] == -math.inf
    assert out["force_50"][2] == 45.0 and out["ci_high"][2] == math.inf
    assert out["n_runs"].tolist() == [80, 40 * (2 + n_it), 80, 40 * (2 + n_it)]


def test_bisection_is_the_same_in_any_order_of_completion():
    """Each point's probes depend only on its own decisions: probes finished one at a time in a random order
    (as lane compaction finishes them), some decided before they end (most runs fallen), give the rounds'
    result exactly."""
    true = np.array([12.3, 20.0, 31.7, 44.0, 3.0, 50.0])
    thr = true[:, None] + np.linspace(-1.0, 1.0, 10)[None, :]

    def result(p, v):
        return float((v < thr[p]).sum()), 10.0

    ref = boundary.Bisection(6, 5.0, 45.0, 0.25)
    while not ref.finished():  # in rounds: every queued probe, then the next ones
        for p, j, v in ref.take():
            ref.done(p, j, v, *result(p, v))
    rng = np.random.default_rng(1)
    bis, flying, decided = boundary.Bisection(6, 5.0, 45.0, 0.25), [], set()
    while not bis.finished():
        flying += bis.take()
        p, j, v = job = flying.pop(int(rng.integers(len(flying))))
        k, n = result(p, v)
        if 2 * k < n and job not in decided and rng.random() < 0.7:  # decided early, its last runs still going
            bis.decide(p, j, v, False)
            decided.add(job)
            flying.append(job)
        else:
            bis.done(p, j, v, k, n)
    a, b = ref.result(), bis.result()
    for key in ("force_50", "ci_low", "ci_high", "n_runs", "monotone"):
        np.testing.assert_array_equal(a[key], b[key])
    assert a["bracket"].tolist() == ["ok"] * 4 + ["below", "above"]
    for pa, pb in zip(a["probes"], b["probes"]):
        np.testing.assert_array_equal(pa, pb)


def test_certain_fall():
    # 8 runs: 5 falls decide it (even if the 3 left survive, 3 / 8 < 50 %); 4 do not (4 / 8)
    assert boundary.certain_fall(8, 5, 0) and not boundary.certain_fall(8, 4, 0)
    # a diverged run leaves n = 7: 4 falls with 3 left decide it (3 / 7); 3 falls with 4 left do not
    assert boundary.certain_fall(8, 4, 1) and not boundary.certain_fall(8, 3, 1)
    assert not boundary.certain_fall(8, 0, 8)  # every run diverged: not decided by falls (n = 0)


def test_interval_and_monotonicity_flag():
    v = np.array([[10.0, 20.0, 15.0, 12.5]])
    lo, hi, mono = boundary.interval(v, np.array([[20, 0, 10, 19]]), np.full((1, 4), 20), 5.0, 40.0)
    assert (float(lo[0]), float(hi[0]), bool(mono[0])) == (12.5, 20.0, True)  # 10/20 at 15 N is ambiguous
    # a confident survival above a confident fall: not monotone (an isolated pocket)
    _, _, mono = boundary.interval(np.array([[10.0, 20.0]]), np.array([[0, 20]]), np.full((1, 2), 20), 5.0, 40.0)
    assert not bool(mono[0])
    # one run per probe is never confident: the interval is the whole range
    lo, hi, _ = boundary.interval(v, np.array([[1, 0, 1, 1]]), np.ones((1, 4)), 5.0, 40.0)
    assert (float(lo[0]), float(hi[0])) == (5.0, 40.0)


SIM = """
[sweep]
name = "tiny-boundary"
dtype = "float64"
cycle_step = 0
warm_start = 0.05
duration = 1.0
[defaults]
walk_steps = 2
"push.duration" = 0.2
[[axis]]
name = "push.phase"
values = [0.1, 0.25, 0.35]
[boundary]
name = "push.force"
range = [6.0, 56.0]
tolerance = 1.0
"""


def test_simulator_boundary_agrees_with_a_fine_grid_and_compiles_once(tmp_path, monkeypatch):
    spec = _spec(tmp_path, SIM)
    compiles = []
    real = runner._compile_evaluator
    monkeypatch.setattr(runner, "_compile_evaluator", lambda *a: compiles.append(1) or real(*a))
    cols = specs.point_table(spec)
    cols["push.force"] = np.full(spec.n_runs, 6.0)
    ev = runner.Evaluator(spec, cols, runner.check(spec, cols), progress=False)
    probe = boundary._evaluator_probe(spec, ev, cols)
    res = boundary.search(spec, probe, progress=False)
    # every point on its own through the lane pool (the CLI's search): the same probes, bit for bit
    lanes = boundary.search_lanes(spec, ev, cols, progress=False)
    for key in ("force_50", "ci_low", "ci_high", "n_runs"):
        np.testing.assert_array_equal(lanes[key], res[key])
    for a, b in zip(lanes["probes"], res["probes"]):
        np.testing.assert_array_equal(a, b)
    grid = np.arange(6.0, 56.0 + 1e-9, 1.0)  # a grid at the tolerance, through the same compiled program
    ok = np.stack([probe(np.full(3, f))[0] > 0.5 for f in grid], 1)  # (points, forces)
    assert len(compiles) == 1
    for i in range(3):
        assert ok[i, 0] and not ok[i, -1], ok[i]
        first_fall = grid[np.argmin(ok[i])]
        grid_f50 = first_fall - 0.5  # the crossing lies in the last grid step, centred
        assert abs(res["force_50"][i] - grid_f50) <= 1.0 + 0.5, (i, res["force_50"][i], ok[i])
    # the CLI writes the records and the figure; a spec without [boundary] is a one-line error
    out = tmp_path / "cli"
    assert cli.main(["boundary", str(tmp_path / "b.toml"), "--out", str(out), "--quiet"]) == 0
    recs = json.loads((out / "boundary.json").read_text())
    assert [r["push.phase"] for r in recs] == [0.1, 0.25, 0.35]
    for r, f in zip(recs, res["force_50"]):
        assert set(r) >= {"force_50_N", "ci_low_N", "ci_high_N", "n_runs"} and r["force_50_N"] == pytest.approx(f)
    assert (out / "boundary.png").stat().st_size > 10_000


def test_boundary_spec_errors(tmp_path, capsys):
    for text, msg in [(SYNTH.format(n=2).replace("range = [5.0, 45.0]", "range = [45.0, 5.0]"), "reversed"),
                      (SYNTH.format(n=2).replace('name = "push.force"', 'name = "push.phase"'), "cannot be searched"),
                      (SYNTH.format(n=2).replace("tolerance = 0.25", "tolerance = -1"), "tolerance"),
                      (SYNTH.format(n=2).replace("tolerance = 0.25", "step = 1"), "unknown field boundary.step")]:
        with pytest.raises(SpecError, match=msg):
            _spec(tmp_path, text)
    f = tmp_path / "s.toml"
    f.write_text(SYNTH.format(n=2).split("[boundary]")[0])
    assert cli.main(["boundary", str(f), "--out", str(tmp_path / "o")]) == 2
    assert "no [boundary] table" in capsys.readouterr().err
    f.write_text(SYNTH.format(n=2))
    assert cli.main(["sweep", str(f), "--out", str(tmp_path / "o.zarr")]) == 2
    assert "jaxbiped boundary" in capsys.readouterr().err


def test_interrupted_search_resumes_from_its_journal(tmp_path):
    """A search killed after 4 probes, run again on the same folder, simulates only the probes it had not
    finished and gives the same result as an uninterrupted search; another spec's journal is set aside."""
    spec = _spec(tmp_path, SYNTH.format(n=10))
    true = np.array([12.3, 20.0, 31.7, 44.0])
    calls = []

    def probe(v, stop_at=None):
        if stop_at is not None and len(calls) == stop_at:
            raise KeyboardInterrupt
        calls.append(v.copy())
        return (v[:, None] < true[:, None] + np.linspace(-1, 1, 10)).sum(-1).astype(float), np.full(4, 10.0)

    ref = boundary.search(spec, probe, progress=False)
    n_total = len(calls)
    calls.clear()
    path = tmp_path / "j" / "boundary_probes.npz"
    path.parent.mkdir()
    with pytest.raises(KeyboardInterrupt):
        boundary.search(spec, lambda v: probe(v, stop_at=4), boundary.Journal(path, "spec A", False), False)
    assert len(calls) == 4
    calls.clear()
    res = boundary.search(spec, probe, boundary.Journal(path, "spec A", False), progress=False)
    assert len(calls) == n_total - 4  # only the unfinished probes are simulated
    for k in ("force_50", "ci_low", "ci_high", "n_runs"):
        np.testing.assert_array_equal(res[k], ref[k])
    calls.clear()
    boundary.search(spec, probe, boundary.Journal(path, "spec B", False), progress=False)
    assert len(calls) == n_total and (path.parent / "boundary_probes.old.npz").exists()


def test_lip_bounds_against_their_closed_forms():
    """The linear-inverted-pendulum bounds drawn beside the critical push (docs/metrics.md section 7): the
    ankle alone is (m g l / z_c) e^{wT} / (e^{wT} - 1); steps of zero reach or of an endless swing add nothing;
    as many steps as it takes is the geometric series' limit; and the default robot's 0.2 s bounds are those of
    the N-step table (1.67 l after one 0.2 s step; 53.6 N with one step, 63.4 N with as many as it takes)."""
    p = pipeline.default_params()
    m, g, zc, half = float(p.robot.total_mass), 9.81, float(p.gait.Hz), 0.5 * float(p.robot.sole_length)
    w = math.sqrt(g / zc)
    c = math.exp(0.2 * w)
    ankle, scale = boundary.lip_bound(p, 0.2)
    assert math.isclose(ankle, m * g * half / zc * c / (c - 1.0), rel_tol=1e-12)
    assert math.isclose(scale, m * w * half, rel_tol=1e-12)
    assert math.isclose(ankle, 41.3, abs_tol=0.05)
    assert boundary.lip_bound(p, 0.2, 3, reach=0.0)[0] == pytest.approx(ankle, rel=1e-12)
    assert boundary.lip_bound(p, 0.2, math.inf, swing_time=50.0)[0] == pytest.approx(ankle, rel=1e-12)
    assert boundary.lip_bound(p, 0.2, 400, 0.2)[0] == pytest.approx(boundary.lip_bound(p, 0.2, math.inf, 0.2)[0])
    one, inf = boundary.lip_bound(p, 0.2, 1, 0.2)[0], boundary.lip_bound(p, 0.2, math.inf, 0.2)[0]
    d1 = (one * zc / (m * g) - half) * (c - 1.0)  # d_1 back from the bound
    assert d1 / half == pytest.approx(1.0 + 1.5 * math.exp(-0.2 * w), rel=1e-12)
    assert round(d1 / half, 2) == 1.67 and round(one, 1) == 53.6 and round(inf, 1) == 63.4


def test_standing_lip_bound_of_the_default_stance():
    """The standing robot's bound (docs/metrics.md section 7): the default stance has its feet 0.1 m apart
    (soles from -0.2 to +0.1 m), the centre of mass at rest at x = -0.083 m, 0.517 m high, so a 0.2 s push
    at the centre of mass's height is absorbed up to m g (0.1 - x_c) / z_c e^{wT} / (e^{wT} - 1) = 83.8 N; a
    push on the base origin, z_F = 0.6 m, has z_F / z_c times the moment: 72.2 N."""
    p = pipeline.default_params()
    q0 = np.asarray(pipeline.walk_initial_pose(p))
    x_c, z_c = (float(v) for v in np.asarray(kinematics.com(p.robot, q0)))
    assert x_c == pytest.approx(-0.083, abs=5e-4) and z_c == pytest.approx(0.517, abs=5e-4)
    m, g = float(p.robot.total_mass), float(p.robot.gravity)
    c = math.exp(0.2 * math.sqrt(g / z_c))
    at_com, at_push = boundary.lip_standing_bound(p, 0.2)
    assert at_com == pytest.approx(m * g * (0.1 - x_c) / z_c * c / (c - 1.0), rel=1e-6)
    assert round(at_com, 1) == 83.8 and round(at_push, 1) == 72.2
    assert at_push / at_com == pytest.approx(z_c / 0.6, rel=1e-9)
