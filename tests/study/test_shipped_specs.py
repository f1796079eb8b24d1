"""The shipped sweep and boundary specs (sweeps/, analysis/specs/) parse, and the model-error study's nominal
twin draws the same pushes as it (the paired comparison of analysis/scripts/uncertainty_pairs.py); every
shipped spec has its kind (``spec.file_kind``), and a spec given to the wrong command is answered with the right one."""
from pathlib import Path

import numpy as np
import pytest

from jaxbiped.study import spec as sweep_spec
from jaxbiped.study.tune import load_tune_spec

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


TUNES = sorted((ROOT / "sweeps").glob("tune*.toml"))


@pytest.mark.parametrize("path", TUNES, ids=lambda p: p.name)
def test_shipped_tune_specs_parse(path):
    """Every shipped tuning spec parses; the critical-push ones have disjoint training and held-out members."""
    s = load_tune_spec(path)
    assert s.params
    if s.critical is not None:
        assert s.critical.train.seed != s.critical.heldout.seed and s.critical.lo < s.critical.hi


KIND_OF = {"boundary.toml": "boundary", "strategies.toml": "boundary", "mfpt.toml": "mfpt", "tune.toml": "tune",
           "tune_dcm.toml": "tune", "default.toml": "sweep", "strategies_map.toml": "sweep",
           "standing.toml": "boundary", "strategies_front.toml": "boundary", "tune_f50.toml": "tune",
           "tune_f50_step_timing.toml": "tune"}


@pytest.mark.parametrize("name", sorted(KIND_OF))
def test_shipped_specs_have_their_kind(name):
    assert sweep_spec.file_kind(ROOT / "sweeps" / name) == KIND_OF[name]


def test_unreadable_or_unmarked_files_have_no_kind(tmp_path):
    assert sweep_spec.file_kind(tmp_path / "missing.toml") is None
    (tmp_path / "bad.toml").write_text("[sweep\n")
    assert sweep_spec.file_kind(tmp_path / "bad.toml") is None
    (tmp_path / "defaults.toml").write_text('[defaults]\n"push.force" = 1.0\n')
    assert sweep_spec.file_kind(tmp_path / "defaults.toml") is None


# (spec file, command given) -> what the one-line error must say
WRONG_COMMAND = [
    ("mfpt.toml", "sweep", "is an mfpt spec: run it with `jaxbiped mfpt {path} --out DIR`"),
    ("tune.toml", "sweep", "is a tune spec: run it with `jaxbiped tune {path} --out DIR`"),
    ("boundary.toml", "sweep", "is a boundary spec: run it with `jaxbiped boundary {path} --out DIR`"),
    ("default.toml", "boundary", "is a sweep spec (no [boundary] table): run it with `jaxbiped sweep {path} --out "
                                 "STORE`; a boundary search needs a [boundary] table"),
    ("mfpt.toml", "boundary", "is an mfpt spec: run it with `jaxbiped mfpt {path} --out DIR`"),
    ("tune.toml", "boundary", "is a tune spec: run it with `jaxbiped tune {path} --out DIR`"),
    ("default.toml", "mfpt", "is a sweep spec (no [mfpt] table): run it with `jaxbiped sweep {path} --out STORE`; "
                             "an mfpt study needs an [mfpt] table"),
    ("boundary.toml", "mfpt", "is a boundary spec: run it with `jaxbiped boundary {path} --out DIR`"),
    ("tune.toml", "mfpt", "is a tune spec: run it with `jaxbiped tune {path} --out DIR`"),
    ("default.toml", "tune", "is a sweep spec (no [tune] table): run it with `jaxbiped sweep {path} --out STORE`; "
                             "a tuning spec has [tune], [params], [train] and [heldout] tables"),
    ("boundary.toml", "tune", "is a boundary spec: run it with `jaxbiped boundary {path} --out DIR`"),
    ("mfpt.toml", "tune", "is an mfpt spec: run it with `jaxbiped mfpt {path} --out DIR`"),
]


@pytest.mark.parametrize("name, command, says", WRONG_COMMAND, ids=lambda x: str(x)[:14])
def test_a_spec_given_to_the_wrong_command_names_the_right_one(name, command, says, tmp_path, run_cli):
    """Before anything is simulated or written: one line, exit status 2, naming the command that runs it."""
    path = ROOT / "sweeps" / name
    rc, out, err = run_cli([command, str(path), "--out", str(tmp_path / "o")])
    assert rc == 2 and out == ""
    assert err.startswith(f"jaxbiped {command}: error: {path} " + says.format(path=path)), err
    assert err.count("\n") == 1 and not (tmp_path / "o").exists()


def test_bench_names_the_command_of_an_mfpt_or_tune_study(run_cli):
    for name, kind in (("mfpt.toml", "mfpt"), ("tune.toml", "tune")):
        path = ROOT / "sweeps" / name
        rc, _, err = run_cli(["bench", "--studies", str(path)])
        assert rc == 2 and f"run it with `jaxbiped {kind} {path} --out DIR`" in err, err
