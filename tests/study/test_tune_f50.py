"""Tuning the critical push (docs/studies.md "Tuning the critical push"): CMA-ES on a synthetic quadratic with
its walk count; the whole `jaxbiped tune` of an F50 spec on the simulator in a small form (both methods, the
held-out evaluation, the files); the margin's forward-mode derivatives against central differences where it
is smooth. The bisection and the implicit gradient on a synthetic boundary: tests/study/test_critical.py."""
import json
import tomllib

import jax.numpy as jnp
import numpy as np

from jaxbiped.study.tune import critical, f50, parse_tune_spec
from jaxbiped.study.tune.spec import initial_z


def test_cmaes_reaches_a_quadratics_optimum_and_counts_its_walks():
    target = np.array([0.7, -1.2, 0.3])
    spent = []

    def objective(Z):
        spent.append(len(Z) * 11)  # 11 walks per gain point
        return -np.sum((Z - target) ** 2, axis=1), int(np.sum(spent))

    z, hist = f50.cmaes_search(objective, np.zeros(3), 0.5, 3000, seed=0, log=lambda m: None)
    np.testing.assert_allclose(z, target, atol=0.02)
    lam = f50.population(3)
    assert hist[0]["walks"] == 11 and all(h["walks"] == 11 + 11 * lam * h["iteration"] for h in hist)
    assert hist[-1]["walks"] >= 3000 > hist[-2]["walks"]


SPEC = {"tune": {"name": "f50_small", "dtype": "float32", "dt": 1e-3, "cycle_step": 2, "lead": 0.02,
                 "window": 1.5, "chunk": 50, "learning_rate": 0.2, "iterations": 1},
        "defaults": {"walk_steps": 6, "push.duration": 0.2, "push.angle": 0.0, "comp.footstep": 1,
                     "comp.timing": 1},
        "params": {"comp.t_min": {"range": [0.12, 0.3]}, "comp.t_shift": {"range": [0.2, 0.9]}},
        "objective": {"kind": "f50", "range": [40.0, 120.0], "tolerance": 5.0, "directions": 1,
                      "cmaes_walks": 60},
        "train": {"phases": [0.15], "members": 2, "seed": 0},
        "heldout": {"phases": [0.2, 0.65], "members": 2, "seed": 1, "angles": [0.0, np.pi]}}


def test_f50_tuning_end_to_end(tmp_path):
    """Both methods on 1 phase x 2 members: the walks are those of the bisections (2 + 4 probes per run and
    gain point), the kept gains are the best iterate's, the parameter file holds them, and evaluation.json
    pairs the held-out F50s, here of 2 phases from behind and 2 from the front."""
    spec = parse_tune_spec(SPEC)
    doc, files = f50.run(spec, tmp_path / "grad", "gradient", check=False, log=lambda m: None)
    probes = 2 + critical.n_probes(40.0, 120.0, 5.0)
    assert doc["walks"] == f50.gradient_walks(spec) == 2 * 3 * 2 * probes
    ev = json.loads(files["evaluation"].read_text())
    for k in ("method", "objective", "walks", "wall_s", "heldout", "gradient_check"):
        assert k in ev
    h = ev["heldout"]
    assert h["phases"] == [0.2, 0.65, 0.2, 0.65] and h["angles"] == [0.0, 0.0, np.pi, np.pi]  # 2 directions
    d, t = np.asarray(h["default_f50_N"]), np.asarray(h["tuned_f50_N"])
    np.testing.assert_allclose(h["mean_gain_N"], np.mean(t - d), rtol=1e-6)
    assert h["worst_phase_gain_N"] == min(t - d) and 0.0 < h["p"] <= 1.0
    assert np.all((d >= 40.0) & (d <= 120.0))
    tuned = tomllib.loads(files["params"].read_text())["params"]
    assert tuned["comp.timing"] == 1.0 and abs(tuned["comp.t_min"] - ev["tuned_gains"]["comp.t_min"]) < 1e-9
    best = max(json.loads(files["history"].read_text())["history"], key=lambda r: r["J"])
    assert best["gains"] == ev["tuned_gains"]
    doc, _ = f50.run(spec, tmp_path / "cma", "cmaes", check=False, log=lambda m: None)
    lam = f50.population(2)
    assert doc["walks"] == 2 * probes * (1 + lam * int(np.ceil((60 - 2 * probes) / (2 * probes * lam))))


def test_margin_derivatives_match_central_differences_where_it_is_smooth():
    """Well below a run's critical push the fall margin is smooth: its forward-mode derivatives in the force
    and in the gains (``critical.make_ift``'s dG/dF and -dF*/dz dG/dF) against central differences, float64."""
    spec = parse_tune_spec({**SPEC, "tune": {**SPEC["tune"], "dtype": "float64", "window": 0.6}})
    r = critical.runs(spec, [0.15], 1, 0, 1 / 30)
    z = jnp.asarray(initial_z(spec))
    Z, F = z[None], jnp.asarray([30.0])
    dF, dG_dF, G = (np.asarray(a) for a in critical.make_ift(spec, r.params)(Z, F, r.params, r.states))
    margins = critical.make_margins(spec, r.params)

    def g(zz, f):
        return float(margins(jnp.asarray(zz)[None], jnp.asarray([f]), r.params, r.states)[0])

    assert 0.0 < G[0] < 1.0 and float(G[0]) == g(z, 30.0)
    np.testing.assert_allclose(dG_dF[0], (g(z, 30.0 + 1e-5) - g(z, 30.0 - 1e-5)) / 2e-5, rtol=1e-4, atol=1e-9)
    for i in range(2):
        e = np.eye(2)[i] * 1e-5
        fd = (g(z + e, 30.0) - g(z - e, 30.0)) / 2e-5
        np.testing.assert_allclose(-dF[0, i] * dG_dF[0], fd, rtol=1e-4, atol=1e-8)
