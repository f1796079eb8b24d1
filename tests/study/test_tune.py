"""Tuning the compensator's gains by gradients through the closed-loop walk (jaxbiped.study.tune).

One compile of the jitted tuning update (float64, conftest enables x64) serves the whole gradient test: a few
optimizer iterations, then forward-mode gradients against central finite differences of the same objective,
for a smooth window (single support, the compensator acting, no touch-down) and a contact-rich one (the swing
foot's touch-down, the single-support gate closing and the return starting inside the window)."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxbiped.study import tune
from jaxbiped.study import paths
from jaxbiped.errors import SpecError

# walk starts at 1.2 s; step 0's single support is [1.2, 2.0) s, the left foot touches down at ~2.0 s
SMOOTH_START, CONTACT_START = 1.50, 1.88


def tiny_spec(grad_h_max="ad", baselines=False, **tune_fields):
    d = {
        "tune": {"name": "test", "dtype": "float64", "lead": 0.02, "window": 0.2, "chunk": 50,
                 "learning_rate": 0.1, "iterations": 3, "clip_run": 1e6, "clip_norm": 1e6, **tune_fields},
        "defaults": {"walk_steps": 2, "push.duration": 0.2, "comp.kind": "paper", "comp.order": "quintic"},
        "params": {"comp.d0": {"range": [0.025, 0.08], "init": 0.03}, "comp.ds": {"gap": [0.005, 0.1]},
                   "comp.amax": {"range": [0.05, 6.0]}, "comp.t_return": {"range": [0.1, 1.2]},
                   "comp.h_max": {"range": [0.004, 0.05], "grad": grad_h_max}},
        "objective": {"zmp_safe": 0.03, "rise_safe": 0.005},
        "train": {"push.force": [14.0], "push.start": [SMOOTH_START, CONTACT_START]},
        "heldout": {"push.force": [10.0]},
    }
    if baselines:  # the DCM feedback and the capture step on as well, their gains tuned with the paper's
        d["defaults"].update({"comp.dcm": 1, "comp.footstep": 1})
        d["params"].update({"comp.k_dcm": {"range": [20.0, 400.0]}, "comp.step_dead": {"range": [0.001, 0.05]},
                            "comp.step_fwd": {"range": [0.02, 0.3]}})
    return tune.parse_tune_spec(d)


def test_spec_errors():
    with pytest.raises(SpecError, match="tunable parameters"):
        tune.parse_tune_spec({"defaults": {"comp.kind": "paper"}, "params": {"comp.f_min": {"range": [0, 1]}},
                              "train": {"push.force": [1.0]}, "heldout": {"push.force": [1.0]}})
    with pytest.raises(SpecError, match="not inside"):
        tune.parse_tune_spec({"defaults": {"comp.kind": "paper"}, "params": {"comp.d0": {"range": [0.05, 0.08]}},
                              "train": {"push.force": [1.0]}, "heldout": {"push.force": [1.0]}})
    with pytest.raises(SpecError, match="paper"):
        tune.parse_tune_spec({"params": {"comp.d0": {"range": [0.02, 0.08]}},
                              "train": {"push.force": [1.0]}, "heldout": {"push.force": [1.0]}})
    with pytest.raises(SpecError, match="multiple of tune.chunk"):
        tiny_spec(window=0.125)
    spec = tune.load_tune_spec("sweeps/tune.toml")  # the shipped specs parse
    assert {p.path for p in spec.params} == set(tune.PAPER_GAINS)
    shipped = {"tune_dcm": {"comp.k_dcm"}, "tune_step": {"comp.step_fwd", "comp.step_dead", "comp.t_lock",
                                                         "comp.t_shift"},
               "tune_x_step": {"comp.d0", "comp.ds", "comp.amax", "comp.step_fwd"}}
    for name, gains in shipped.items():
        assert {p.path for p in tune.load_tune_spec(f"sweeps/{name}.toml").params} == gains, name
    with pytest.raises(SpecError, match="comp.footstep"):  # a tuned gain whose strategy is off
        tune.parse_tune_spec({"params": {"comp.step_dead": {"range": [0.005, 0.05]}},
                              "train": {"push.force": [1.0]}, "heldout": {"push.force": [1.0]}})


def test_reparametrization_keeps_ranges():
    spec = tiny_spec()
    z0 = tune.initial_z(spec)
    g0 = tune.gains(spec, z0)
    assert g0["comp.d0"] == pytest.approx(0.03) and g0["comp.ds"] == pytest.approx(0.09)
    assert g0["comp.amax"] == pytest.approx(1.0) and g0["comp.h_max"] == pytest.approx(0.015)
    for z in (np.full_like(z0, -30.0), np.full_like(z0, 30.0), np.random.default_rng(0).normal(0, 5, z0.shape)):
        g = tune.gains(spec, z)
        assert 0.025 <= g["comp.d0"] <= 0.08 and g["comp.ds"] > g["comp.d0"]
        assert 0.05 <= g["comp.amax"] <= 6.0 and 0.1 <= g["comp.t_return"] <= 1.2


def test_params_file_roundtrip(tmp_path):
    """What `jaxbiped tune` writes (tune.write_tuned_params -> paths.write_params_file) is what --params reads."""
    spec = tiny_spec()
    z = tune.initial_z(spec) + np.array([0.3, -0.2, 0.5, 0.1, -0.4])
    gains = tune.gains(spec, z)
    meta = dict(tool="jaxbiped tune", best_iteration=3, objective_best=1.25, gradients={"comp.d0": "ad"})
    path = tune.write_tuned_params(tmp_path / "tuned_params.toml", spec, gains, meta)
    back = paths.load_params_file(path)
    assert set(back) == {"comp.kind", "comp.order", *tune.PAPER_GAINS}
    assert back["comp.kind"] == 1.0 and back["comp.order"] == 5.0
    for k, v in gains.items():
        assert back[k] == v  # repr round trip: exact
    # and it is what --params applies under a sweep's [defaults]
    from jaxbiped import pipeline

    p = paths.apply_overrides(pipeline.default_params(), back)
    assert float(p.comp.amax) == pytest.approx(gains["comp.amax"])
    assert float(p.comp.ds) > float(p.comp.d0)


def test_tuning_compiles_once_reduces_objective_and_gradients_match_fd():
    """Forward-mode gradients (d0, ds, amax, t_return and the baselines' gains) and the central difference
    inside the update (h_max, ``grad = "fd"``) in one program; the gradients against central differences
    along random directions (as ``jax.test_util.check_grads`` does), one per group of gains."""
    spec = tiny_spec(grad_h_max="fd", baselines=True)
    logs = []
    res = tune.tune(spec, log=logs.append)
    hist = res.history
    # the window starts are computed once without gradients, with the compensator idle
    assert res.d_prefix_max < 0.025
    # a few Adam steps reduce the objective; one compile for all of them
    assert hist[-1]["J"] < hist[0]["J"] - 1e-3, [h["J"] for h in hist]
    assert res.step_fn._cache_size() == 1
    assert not any(h["fell"] for h in hist)

    # gradients at the start point: forward mode vs central differences of the same objective (float64)
    z0 = jnp.asarray(tune.initial_z(spec), jnp.float64)
    st = res.opt.init(z0)
    step = res.step_fn

    def J_runs(z):
        return np.asarray(step(z, st, res.params, res.states)[2].J_runs)

    g_ad = np.asarray(step(z0, st, res.params, res.states)[2].run_grads)  # (2 runs, 8 params)
    paper = [0, 1, 2, 3]  # d0, ds (its gap), amax, t_return
    new = [i for i, p in enumerate(spec.params) if p.path in tune.DCM_GAINS + tune.STEP_GAINS]
    rng = np.random.default_rng(0)

    def directional(idx, h):
        """The central difference of each run's objective along a random unit direction in the gains idx,
        against the gradient's projection on it, relative to the gradient's norm in those gains: (2,)."""
        v = np.zeros(len(z0))
        v[idx] = rng.normal(size=len(idx))
        v /= np.linalg.norm(v)
        e = jnp.asarray(h * v)
        fd = (J_runs(z0 + e) - J_runs(z0 - e)) / (2 * h)
        return np.abs(fd - g_ad @ v) / np.linalg.norm(g_ad[:, idx], axis=1)

    smooth, contact = 0, 1
    # smooth window: d0, ds and amax act (the return does not start inside it: t_return's gradient is 0);
    # contact-rich window: the touch-down and the return (t_return acts) inside it
    assert np.all(np.abs(g_ad[smooth, :3]) > 1e-4) and abs(g_ad[contact, 3]) > 1e-5, g_ad
    err = directional(paper, 1e-4)
    assert err[smooth] < 1e-3 and err[contact] < 1e-2, (err, g_ad)
    # the baselines' gains (docs/compensator.md sections 9-10): the DCM gain and the capture step's dead zone
    # act (the dead zone before the lock: in the smooth window), and their gradient agrees with the central
    # difference
    k_dcm, dead = (new[[spec.params[i].path for i in new].index(n)] for n in ("comp.k_dcm", "comp.step_dead"))
    assert np.all(np.abs(g_ad[:, k_dcm]) > 1e-5) and abs(g_ad[smooth, dead]) > 1e-5, g_ad[:, new]
    err_n = directional(new, 1e-4)
    assert np.all(err_n < 1e-3), (err_n, g_ad[:, new])
    # h_max (grad = "fd"): the update's central difference (z step fd_step) is that of separate calls
    e = jnp.zeros_like(z0).at[4].set(spec.fd_step)
    np.testing.assert_allclose(g_ad[:, 4], (J_runs(z0 + e) - J_runs(z0 - e)) / (2 * spec.fd_step),
                               rtol=1e-7, atol=1e-9)
    assert step._cache_size() == 1
    err_s, err_c = err
    print(f"gradient check: smooth rel err {err_s:.2e}, contact-rich rel err {err_c:.2e}")


def test_with_grad_sets_every_gain_but_h_max():
    """``--grad fd`` (``tune.with_grad``): every tuned gain by central differences; ``--grad ad`` every gain but
    h_max, whose automatic gradient is 0 (it only enters a comparison). The all-"fd" update is the forward
    walk at the 2k perturbed points only (no tangents; its central differences are the ones checked in the
    mixed update above)."""
    spec = tiny_spec(grad_h_max="fd")
    assert all(p.grad == "fd" for p in tune.with_grad(spec, "fd").params)
    assert [p.grad for p in tune.with_grad(spec, "ad").params] == ["ad"] * 4 + ["fd"]


def test_cli_errors(tmp_path, capsys):
    from jaxbiped import cli

    assert cli.main(["tune", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "o")]) == 2
    assert "does not exist" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text('[tune]\noptimizer = "newton"\n')
    assert cli.main(["tune", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "tune.optimizer" in capsys.readouterr().err


def test_heldout_summary_has_intervals_and_a_paired_test():
    """The held-out evaluation (tune.summarize, tune.paired_heldout) on hand-made results: 2 forces x 5 phases,
    the tuned gains save 3 pushes and lose 1; one pair with a diverged run is left out of the test."""
    import xarray as xr

    from jaxbiped.study import stats

    dims = ("push.force", "push.phase")
    coords = {"push.force": [20.0, 30.0], "push.phase": np.linspace(0, 0.8, 5)}
    a = np.array([[1, 1, 1, 1, 0], [0, 0, 0, 1, 1]], bool)
    b = np.array([[1, 1, 1, 0, 1], [1, 1, 0, 1, 1]], bool)
    div = np.zeros_like(a)
    div[1, 2] = True  # diverged with the default gains (its success is False)

    def ds(ok, diverged):
        ok = ok & ~diverged
        return xr.Dataset({"success": (dims, ok), "diverged": (dims, diverged),
                           "min_margin_m": (dims, np.where(ok, 0.01, np.nan)),
                           "base_rise_max_m": (dims, np.full(ok.shape, 0.002))}, coords=coords)

    d_a, d_b = ds(a, div), ds(b, np.zeros_like(div))
    s = tune.summarize(d_a)
    # the diverged run leaves n
    assert s["n_runs"] == 9 and s["n_diverged"] == 1 and s["success_fraction"] == pytest.approx(6 / 9)
    _, lo, hi = stats.wilson(6, 9)
    assert s["success_ci95"] == pytest.approx([float(lo), float(hi)])
    assert s["success_by_force"] == {"20": pytest.approx(0.8), "30": pytest.approx(0.5)}
    pr = tune.paired_heldout(d_a, d_b)
    assert (pr["n_pairs"], pr["only_default"], pr["only_tuned"]) == (9, 1, 3)
    assert pr["mcnemar_p"] == pytest.approx(0.625)  # 2 P(X <= 1), X ~ Bin(4, 1/2) = 2 * 5/16
    assert pr["difference"] == pytest.approx(2 / 9)
