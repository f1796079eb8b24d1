"""The paper's study (`jaxbiped reproduce`): one vmapped batch of five cases, on a short horizon (push at
1.8-2.0 s, return over 0.4 s, end at T_TEST), float32 as the command runs by default."""
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbiped import cli
from jaxbiped import pipeline
from jaxbiped.physics import gait
from jaxbiped.study import contact_quality, paper as reproduce
from jaxbiped.plots import paper as paper_plots

T_TEST = 2.6  # [s]: past the push (1.8-2.0 s) and the return (2.0-2.4 s)


@pytest.fixture(scope="module")
def study():
    return reproduce.run_study(t_end=T_TEST)


def test_no_infeasible_wrench_is_requested_and_contact_stays_clean(study):
    """Through the push and two support switches, in every case: the controller never asks the support foot
    (nor, with both feet held in double support, the other foot) for a wrench the ground cannot give (F_z <= 0
    or the centre of pressure off the sole), although the rigid-foot law alone would have at switches; and the
    contact stays within these limits: loaded soles tilt < 0.05 rad, support ZMP within 2 mm of a sole end
    <= 5 ms per stance, slide < 5 mm per stance, peak normal force < 3 body weights."""
    robot = jax.tree_util.tree_map(lambda x: x[0], study["params"].robot)
    out = study["out"]
    free_bad = 0
    for i, name in enumerate(reproduce.CASES):
        o = jax.tree_util.tree_map(lambda x: x[i], out)
        assert not np.any(contact_quality.infeasible(o.cmd.h_req, robot)), name
        held = np.asarray(o.cmd.both) > 0.5  # both feet held in double support: the other foot's share too
        assert held.sum() > 100, name
        assert not np.any(contact_quality.infeasible(o.cmd.h_u_req[held], robot)), name
        free_bad += int(np.sum(contact_quality.infeasible(o.cmd.h_free[~held], robot)))
        q = contact_quality.summary(contact_quality.from_stepout(o), robot)
        assert not study["metrics"].fell[i], name
        assert q["max_sole_tilt_rad"] < 0.05 and q["zmp_on_edge_s"] <= 0.005 and q["max_slide_m"] < 0.005, (name, q)
        assert q["peak_normal_force_N"] < 3.0 * q["body_weight_N"], (name, q)
    assert free_bad > 10  # the projection had work to do


def test_swing_foot_leaves_flat(study):
    """In the 100 ms after each support switch the new swing foot rises at most 2 mm above its reference
    height and its sole tilts less than 0.02 rad (measured: 0.4 mm, 0.006 rad; the support law that asked
    for infeasible wrenches threw it 28-39 mm up, its sole at 0.29-0.40 rad)."""
    p = jax.tree_util.tree_map(lambda x: x[0], study["params"])
    out, feet = study["out"], study["feet"]
    for i, name in enumerate(reproduce.CASES):
        t, sup = out.t[i], out.cmd.support[i]
        ref = jax.vmap(lambda tt: gait.walk_reference(p.gait, tt, p.walk_steps))(jnp.asarray(t))
        switches = np.flatnonzero(np.diff(sup) != 0) + 1
        assert len(switches) == 2, name  # 1.2 s and 2.2 s
        for k in switches:
            u = 0 if sup[k] > 0.5 else 1
            z_ref = np.asarray(ref.left.z if u == 0 else ref.right.z)[k:k + 100]
            assert np.max(feet[i][k:k + 100, u, 1] - z_ref) < 0.002, (name, t[k])
            assert np.max(np.abs(out.sole_angle[i][k:k + 100, u])) < 0.02, (name, t[k])


def test_mixed_orders_in_one_batch_equal_separate_runs(study):
    # Each order alone (a batch of that case only, the same compiled program) gives exactly the rows of the
    # mixed batch at the same positions: the order is data and rows do not interact. (Rows at different
    # positions, or against an unbatched pipeline.rollout, differ by an ulp from the first step in float32:
    # XLA's vectorized loop and its scalar remainder round differently, and the contact dynamics amplify that
    # ~100x over the walk.)
    cfg, out_b = study["cfg"], study["out"]
    n = len(reproduce.CASES)
    for name in ("push_cubic", "push_quintic"):
        i = reproduce.CASES.index(name)
        alone = pipeline.canonical(reproduce.case_params(cases=(name,) * n), jnp.float32)
        out, _ = reproduce.run_batch(cfg, alone)
        assert out.q.dtype == jnp.float32
        for field in ("q", "zmp"):
            np.testing.assert_array_equal(getattr(out_b, field)[i], getattr(out, field)[i])
        for field in ("comp_u", "comp_udd", "d", "comp_mode"):
            np.testing.assert_array_equal(getattr(out_b.cmd, field)[i], getattr(out.cmd, field)[i])
    # the batch really mixed the two orders: the same until the return, then different paths
    c, q = (reproduce.CASES.index(n) for n in ("push_cubic", "push_quintic"))
    udd_c, udd_q = out_b.cmd.comp_udd[c], out_b.cmd.comp_udd[q]
    k = int(np.argmax(out_b.cmd.comp_mode[c] > 1.5))  # first sample of the return
    assert k > 0 and float(np.max(out_b.cmd.comp_mode[q])) == 2.0
    # (rows at different positions: equal to float32 round-off, amplified by the walk)
    np.testing.assert_allclose(udd_c[:k], udd_q[:k], atol=2e-3)
    assert np.max(np.abs(udd_c - udd_q)) > 0.5  # m/s^2


def test_compensator_keeps_at_least_the_uncompensated_margin(study):
    m = study["metrics"]
    i_none, i_q = reproduce.CASES.index("push_none"), reproduce.CASES.index("push_quintic")
    assert not m.fell.any() and not m.diverged.any()
    # the 15 N push moves the ZMP 8 cm toward the toe of a 10 cm half-sole (nominal: ~2 cm)
    np.testing.assert_allclose(m.zmp_max_forward_m[i_none], 0.0812, atol=0.003)
    np.testing.assert_allclose(m.min_margin_m[i_none], 0.0188, atol=0.003)
    np.testing.assert_allclose(m.min_margin_m[i_q], 0.0198, atol=0.003)
    assert m.min_margin_m[i_q] >= m.min_margin_m[i_none]
    # the quintic raises the base ~2 cm and its desired acceleration jumps less than the cubic's
    np.testing.assert_allclose(m.base_rise_max_m[i_q], 0.021, atol=0.003)
    i_c = reproduce.CASES.index("push_cubic")
    assert m.zdd_desired_max_jump[i_c] > m.zdd_desired_max_jump[i_q] > 0.0
    assert m.base_rise_max_m[i_none] < 0.002


def test_reproduce_cli_writes_metrics_report_and_figures(tmp_path, capsys):
    out = tmp_path / "rep"
    assert cli.main(["reproduce", "--out", str(out), "--t-end", str(T_TEST)]) == 0
    doc = json.loads((out / "metrics.json").read_text())
    assert set(doc["cases"]) == set(reproduce.CASES)
    fields = ("fell", "diverged", "zmp_max_forward_m", "min_margin_m", "base_rise_max_m", "zdd_desired_max_jump",
              "zmp_settle_s")
    for name, row in doc["cases"].items():
        for f in fields:
            assert f in row, (name, f)
    assert doc["cases"]["push_none"]["zmp_settle_s"] is None  # no return without a compensator
    assert doc["cases"]["push_quintic"]["zmp_settle_s"] is not None
    assert doc["config"]["t_end_s"] == pytest.approx(T_TEST)
    cl = doc["claims"]
    assert len(cl) == 7
    assert all(c["verdict"] in ("holds", "does not hold") or c["verdict"].startswith(("holds for", "inconclusive"))
               for c in cl), cl
    # the verdicts follow from their criteria on the numbers of this run (claims 1-3)
    rows = doc["cases"]
    d0, half = doc["config"]["compensator"]["d0_m"], 0.1
    expect = [rows["nominal"]["walk_ss_abs_d_max_m"] < d0,
              rows["push_none"]["zmp_max_forward_m"] / half >= 0.8,
              min(rows["push_cubic"]["min_margin_m"], rows["push_quintic"]["min_margin_m"]) > rows["push_none"]["min_margin_m"]]
    assert [c["verdict"] == "holds" for c in cl[:3]] == expect, cl[:3]
    report = (out / "report.md").read_text()
    assert "REDUCED HORIZON" in report and "| push_quintic |" in report
    assert "REDUCED HORIZON" in capsys.readouterr().out
    for f, _ in paper_plots.FIGURES:
        assert (out / f).stat().st_size > 10_000, f


def test_reproduce_cli_rejects_a_horizon_past_the_walk(tmp_path, capsys):
    assert cli.main(["reproduce", "--out", str(tmp_path), "--t-end", "6"]) == 2
    err = capsys.readouterr().err
    assert "--t-end" in err and len(err.strip().splitlines()) == 1
