"""The package's controller on MuJoCo's physics (``jaxbiped transfer``): the nominal walk at the exported
contact settings on a short horizon (two support switches), its records and their assertions; the one-line
errors."""

import json

import jax
import numpy as np
import pytest

from jaxbiped import cli
from jaxbiped.physics import kinematics
from jaxbiped.study import transfer

mujoco = pytest.importorskip("mujoco")
T_TEST = 2.4  # [s]: standing, the start, step 0 and the switch into step 1 (1.2 s and 2.2 s)


@pytest.fixture(scope="module")
def walk():
    was = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    try:
        p = transfer.case_rows(["nominal"])["nominal"]
        w = transfer.MujocoWalk(p)
        cfg, out = w.walk(p, T_TEST)
        yield p, w, cfg, out
    finally:
        jax.config.update("jax_enable_x64", was)


def test_contact_forces_are_read_in_the_package_convention(walk):
    p, w, cfg, out = walk
    # standing at rest before the walk starts: the ground carries the weight, pushing up, on both feet, shared
    # by the lever rule about the centre of mass (both feet held, docs/controller.md section 11): the front
    # foot (right, at x = 0) carries (x_com + S) / S of it, the rear one (left, at -S) the rest
    k = int(0.7 / cfg.step.dt)
    weight = float(p.robot.total_mass * p.robot.gravity)
    assert out.fz[k].sum() == pytest.approx(weight, rel=0.02)
    x_com, S = float(kinematics.com(p.robot, out.q[k])[0]), float(p.gait.S)
    assert out.fz[k][1] == pytest.approx(weight * (x_com + S) / S, abs=0.03 * weight)
    assert np.all(out.fz[k] > 0.1 * weight)
    # the foot wrenches are the readings of those forces (contact.readings): F_z per foot is fz
    np.testing.assert_allclose(out.wrench[:, :, 1], out.fz, atol=1e-9)


def test_nominal_walk_on_mujoco_meets_the_targets(walk):
    p, w, cfg, out = walk
    assert len(out.t) == cfg.n_steps  # no fall cut the walk short
    rec = transfer.outcome_record("nominal", "mujoco", p, out, cfg)
    assert not rec["fell"] and not rec["diverged"]
    assert rec["steps_completed"] == 1  # step 0 (1.2-2.2 s) completed
    switches = np.flatnonzero(np.diff(out.cmd.support) != 0)
    assert len(switches) == 2 and np.allclose(out.t[switches], [1.2, 2.2], atol=0.02)
    assert rec["max_sole_tilt_rad"] < 0.05
    assert rec["max_slide_m"] < 0.005
    assert rec["zmp_on_edge_s"] <= 0.005
    assert rec["peak_normal_force_N"] < 3.0 * rec["body_weight_N"]
    assert rec["infeasible_share"] == 0.0
    # the base follows its reference on MuJoCo's physics too
    assert np.max(np.abs(out.q[:, 0] - out.cmd.base_ref[:, 0])) < 0.01


def test_transfer_errors_are_one_line(tmp_path, capsys, monkeypatch):
    assert cli.main(["transfer", "--out", str(tmp_path), "--forces", "10"]) == 2
    assert "needs both --forces and --phases" in capsys.readouterr().err
    assert cli.main(["transfer", "--out", str(tmp_path), "--forces", "10", "--phases", "1.5"]) == 2
    assert "--phases must lie in [0, 1)" in capsys.readouterr().err
    assert cli.main(["transfer", "--out", str(tmp_path), "--cases", "nominal,flying"]) == 2
    assert "unknown case 'flying'" in capsys.readouterr().err
    assert cli.main(["transfer", "--out", str(tmp_path), "--variants", "step"]) == 2
    assert "--variants needs the grid mode" in capsys.readouterr().err
    assert cli.main(["transfer", "--out", str(tmp_path), "--forces", "10", "--phases", "0", "--variants", "leap"]) == 2
    assert "unknown variant 'leap'" in capsys.readouterr().err

    def missing():
        raise transfer.SpecError("the mujoco engine needs the optional package 'mujoco'")

    monkeypatch.setattr(transfer, "require_mujoco", missing)
    assert cli.main(["transfer", "--out", str(tmp_path), "--cases", "nominal"]) == 2
    err = capsys.readouterr().err
    assert "optional package 'mujoco'" in err and len(err.strip().splitlines()) == 1


def test_any_variant_walks_on_both_engines_in_grid_mode(tmp_path, capsys):
    """``--variants`` runs the named variants' walks of the push grid on both engines (here the step timing on
    a short horizon, its push not yet started): one record per walk and engine, named by the variant."""
    rc = cli.main(["transfer", "--out", str(tmp_path), "--forces", "30", "--phases", "0", "--variants", "step_timing",
                   "--t-end", "0.3", "--quiet"])
    assert rc == 0, capsys.readouterr().err
    doc = json.loads((tmp_path / "transfer.json").read_text())
    assert doc["meta"]["variants"] == ["step_timing"] and doc["meta"]["mode"] == "grid"
    recs = {(r["engine"], r["case"]) for r in doc["records"]}
    assert recs == {("jaxbiped", "step_timing_F30_ph0"), ("mujoco", "step_timing_F30_ph0")}
    assert not any(r["fell"] for r in doc["records"])  # standing still for 0.3 s on either engine
