"""The shipped sweep and boundary specs (sweeps/, analysis/specs/) parse, and the model-error study's nominal
twin draws the same pushes as it (the paired comparison of analysis/uncertainty_pairs.py)."""
from pathlib import Path

import numpy as np
import pytest

from jaxbiped.study import spec as sweep_spec

ROOT = Path(__file__).resolve().parents[2]
SWEEPS = sorted(p for p in (ROOT / "sweeps").glob("*.toml") if not p.name.startswith(("tune", "mfpt")))
ANALYSIS = sorted((ROOT / "analysis" / "specs").glob("*.toml"))


@pytest.mark.parametrize("path", SWEEPS + [p for p in ANALYSIS if "[sweep]" in p.read_text()],
                         ids=lambda p: p.name)
def test_shipped_specs_parse(path):
    s = sweep_spec.load_spec(path)
    assert s.n_runs > 0


def test_uncertainty_twin_draws_the_same_pushes():
    err = sweep_spec.point_table(sweep_spec.load_spec(ROOT / "sweeps" / "uncertainty.toml"))
    nom = sweep_spec.point_table(sweep_spec.load_spec(ROOT / "sweeps" / "uncertainty_nominal.toml"))
    assert set(nom["__perturb__"]) == {"push.force", "push.phase"}
    assert {"robot.m_base", "ground.k_n", "ground.mu"} <= set(err["__perturb__"])
    for p in ("push.force", "push.phase"):
        np.testing.assert_array_equal(err["__perturb__"][p], nom["__perturb__"][p])
        np.testing.assert_array_equal(err[p], nom[p])
