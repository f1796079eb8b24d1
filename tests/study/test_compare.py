"""The paired comparison (jaxbiped.study.compare, `jaxbiped compare`) on synthetic results with known counts,
and the paired design of the ensembles (the same draws for every compensator variant)."""
import json

import numpy as np
import pytest
import xarray as xr

from jaxbiped import cli
from jaxbiped.errors import SpecError
from jaxbiped.study import compare, spec as specs, stats


def _synthetic(paired=True):
    """comp.variant (none, quintic) x push.force (3) x push.phase (2) x member (10): cell (f, ph) of none
    survives the first 5 - f members, quintic the first 5 - f + 2 f (f = force index)."""
    nf, nph, m = 3, 2, 10
    s = np.zeros((2, nf, nph, m))
    for f in range(nf):
        s[0, f, :, : 5 - f] = 1
        s[1, f, :, : 5 + f] = 1
    div = np.zeros(s.shape, bool)
    div[1, 2, 1, 9] = True  # one diverged run, out of its pair
    dims = ("comp.variant", "push.force", "push.phase", "member")
    ds = xr.Dataset({"success": (dims, s), "diverged": (dims, div), "min_margin_m": (dims, np.zeros(s.shape)),
                     "jitter_push.phase": (dims, np.zeros(s.shape))},
                    coords={"comp.variant": ["none", "quintic"], "push.force": [10.0, 15.0, 20.0],
                            "push.phase": [0.1, 0.6], "member": np.arange(m)})
    ds.attrs["paired_axes"] = json.dumps(["comp.variant"] if paired else [])
    return ds


def test_paired_difference_mcnemar_and_holm_per_cell():
    ds = _synthetic()
    c = compare.compare(ds, "comp.variant", "none", "quintic")
    assert c.cells == ("push.force", "push.phase")
    np.testing.assert_array_equal(c.b_only, [[0, 0], [2, 2], [4, 4]])  # quintic's extra survivors
    np.testing.assert_array_equal(c.a_only, np.zeros((3, 2)))
    np.testing.assert_array_equal(c.n_pairs, [[10, 10], [10, 10], [10, 9]])
    np.testing.assert_allclose(c.diff, [[0, 0], [0.2, 0.2], [0.4, 4 / 9]])
    p4 = 2 * 0.5**4  # 4 discordant pairs, all one way
    np.testing.assert_allclose(c.p[2], [p4, p4])
    # Holm over the 4 cells with a discordant pair: 4 x 0.125 ... capped at 1
    adj = stats.holm(c.p[1:].ravel())[0].reshape(2, 2)
    np.testing.assert_allclose(c.p_holm[1:], adj)
    assert np.isnan(c.p_holm[0]).all()  # no discordant pair: not a test
    assert not c.significant.any()  # 4 pairs cannot reach 0.05 after Holm
    o = c.overall
    assert o["n_pairs"] == 59 and o["b_only"] == 12 and o["a_only"] == 0
    assert o["p"] == pytest.approx(2 * 0.5**12)
    text = compare.table(c)
    assert "overall (n = 59 pairs)" in text and "+20.3 points" in text
    assert "(2 of 6 cells have no discordant pair and are not listed)" in text
    # pooled over push.phase: the cells are the forces
    c1 = compare.compare(ds, "comp.variant", "none", "quintic", keep=["push.force"])
    np.testing.assert_array_equal(c1.b_only, [0, 4, 8])
    assert c1.significant.tolist() == [False, False, True]  # 8 one-way pairs: p = 0.0078, x 2 = 0.016


def test_unpaired_axis_and_bad_values_are_one_line_errors():
    with pytest.raises(SpecError, match="not paired"):
        compare.compare(_synthetic(paired=False), "comp.variant", "none", "quintic")
    with pytest.raises(SpecError, match="not a value"):
        compare.compare(_synthetic(), "comp.variant", "none", "cubic")
    with pytest.raises(SpecError, match="not an axis"):
        compare.compare(_synthetic(), "comp.order", "3", "5")
    with pytest.raises(SpecError, match="same value"):
        compare.compare(_synthetic(), "comp.variant", "none", "none")
    # numeric axes are compared by value (but here the draws differ along push.force: not paired)
    with pytest.raises(SpecError, match="not paired"):
        compare.compare(_synthetic(), "push.force", "10", "15")


def test_compare_cli_table_json_and_map(tmp_path, capsys):
    path = tmp_path / "s.zarr"
    _synthetic().to_zarr(str(path), consolidated=True)
    assert cli.main(["compare", str(path), "--a", "none", "--b", "quintic", "--x", "push.phase", "--y",
                     "push.force", "--out", str(tmp_path / "c")]) == 0
    out = capsys.readouterr().out
    assert "overall (n = 59 pairs)" in out
    rec = json.loads((tmp_path / "c" / "compare.json").read_text())
    assert rec["overall"]["b_only"] == 12 and len(rec["cells"]) == 6
    png = tmp_path / "c" / "compare_comp.variant_quintic_vs_none.png"
    assert png.stat().st_size > 10_000
    assert cli.main(["compare", str(path), "--a", "none", "--b", "nope"]) == 2
    assert "is not a value of comp.variant" in capsys.readouterr().err
    assert cli.main(["compare", str(tmp_path / "missing.zarr"), "--a", "none", "--b", "quintic"]) == 2


TINY_PAIRED = """
[sweep]
seed = 5
[[axis]]
name = "comp.variant"
values = ["none", "cubic", "quintic"]
[[axis]]
name = "push.force"
linspace = [10.0, 20.0, 3]
[[axis]]
name = "push.phase"
linspace = [0.0, 0.5, 6]
[ensemble]
n = 4
[ensemble.perturb]
"push.phase" = {cell = 1.0}
"push.force" = {cell = 0.5}
"robot.m_base" = {normal = 0.1}
"""


def test_ensemble_draws_are_paired_across_variants_and_within_cells(tmp_path):
    f = tmp_path / "p.toml"
    f.write_text(TINY_PAIRED)
    spec = specs.load_spec(f)
    assert spec.paired == ("comp.variant",)
    cols = specs.point_table(spec)
    shape = spec.shape  # (3, 3, 6, 4)
    for p in ("push.phase", "push.force", "robot.m_base"):
        d = cols["__perturb__"][p].reshape(shape)
        assert np.all(d == d[:1])  # every variant meets the same draws
        assert len(np.unique(d[0])) == d[0].size  # and they differ between cells and members
    ph = cols["__perturb__"]["push.phase"]
    assert np.abs(ph).max() <= 0.05 + 1e-12 and np.abs(ph).max() > 0.04  # +-half the phase step 0.1
    fo = cols["__perturb__"]["push.force"]
    assert np.abs(fo).max() <= 1.25 + 1e-12  # +-a quarter of the force step 5 N
    # not every comp axis needs to be paired; a perturbed axis cannot be
    f.write_text(TINY_PAIRED.replace("n = 4", 'n = 4\npaired = ["push.force"]'))
    with pytest.raises(SpecError, match="also perturbed"):
        specs.load_spec(f)
    f.write_text(TINY_PAIRED.replace("n = 4", 'n = 4\npaired = ["comp.d0"]'))
    with pytest.raises(SpecError, match="is not an axis"):
        specs.load_spec(f)
    f.write_text(TINY_PAIRED.replace('"robot.m_base" = {normal = 0.1}', '"robot.m_base" = {cell = 1.0}'))
    with pytest.raises(SpecError, match="numeric grid axis"):
        specs.load_spec(f)


def test_shipped_specs_load_with_their_designs():
    """Every sweep, boundary and mfpt file in sweeps/ parses (what the README runs)."""
    from jaxbiped.study import mfpt

    for name in ("default", "d0_order", "uncertainty", "boundary", "strategies", "strategies_map"):
        spec = specs.load_spec(f"sweeps/{name}.toml")
        assert (spec.boundary is not None) == (name in ("boundary", "strategies"))
        assert spec.paired == tuple(a.path for a in spec.axes if a.path.startswith("comp."))
    assert specs.load_spec("sweeps/default.toml").n_runs == 3240
    ms = mfpt.load_mfpt("sweeps/mfpt.toml")
    assert ms.spec.ensemble_n == 64 and ms.horizon_steps == 100


def test_summary_reports_each_setting_axis_paired():
    """Without a variant axis the summary pools each compensator-setting axis (here comp.d0) and compares each
    value with the first on the same pushes."""
    from jaxbiped.plots import maps

    ds = _synthetic().rename({"comp.variant": "comp.d0"}).assign_coords({"comp.d0": [0.03, 0.05]})
    ds.attrs["paired_axes"] = json.dumps(["comp.d0"])
    text = maps.summary_of(ds)
    assert "by comp.d0 (pooled over the other axes):" in text
    assert "comp.d0 = 0.05: success  61.0% " in text and "(n = 59); vs 0.03: +20.3 points (12 / 0 discordant)" in text


def test_every_command_has_a_clean_help(capsys):
    """`jaxbiped --help` and each command's --help print and exit 0 (a bare % in a help text breaks argparse's
    formatting silently)."""
    for argv in (["--help"], ["simulate", "--help"], ["sweep", "--help"], ["plot", "--help"], ["compare", "--help"],
                 ["boundary", "--help"], ["mfpt", "--help"], ["reproduce", "--help"], ["bench", "--help"],
                 ["tune", "--help"]):
        with pytest.raises(SystemExit) as e:
            cli.main(argv)
        assert e.value.code == 0
        out = capsys.readouterr().out
        assert "option_strings" not in out and "usage: jaxbiped" in out, argv


def test_strategy_summary_rows_success_paired_test_costs_and_boundary():
    """``summary.summarize`` on the synthetic sweep: per variant the success with its n and Wilson interval,
    the paired test against none (the same numbers as ``compare``), the costs over the successful runs
    (mean, normal 95 % interval of the mean, largest), and the critical push from boundary records."""
    from jaxbiped.study import summary

    ds = _synthetic()
    rng = np.random.default_rng(0)
    for m in ("base_rise_max_m", "footstep_max_m", "tau_max_Nm"):
        ds[m] = (ds["success"].dims, rng.uniform(0.0, 1.0, ds["success"].shape))
    recs = [{"comp.variant": v, "push.phase": ph, "force_50_N": f, "ci_low_N": f - 1, "ci_high_N": f + 1}
            for v, fs in (("none", (30.0, 28.0)), ("quintic", (31.0, 29.5))) for ph, f in zip((0.1, 0.6), fs)]
    s = summary.summarize(ds, "comp.variant", boundary=recs)
    none, qui = s["rows"]
    assert none["n"] == 60 and none["success"] == pytest.approx(24 / 60)  # (5 + 4 + 3) x 2 phases
    assert qui["n"] == 59 and qui["success"] == pytest.approx(36 / 59)  # (5 + 6 + 7) x 2; one failure diverged
    _, lo, hi = stats.wilson(36, 59)
    assert (qui["success_lo"], qui["success_hi"]) == (pytest.approx(float(lo)), pytest.approx(float(hi)))
    v = qui["vs_ref"]
    assert (v["only"], v["ref_only"], v["n_pairs"]) == (12, 0, 59) and v["p"] == pytest.approx(2 * 0.5**12)
    assert v["p_holm"] == pytest.approx(v["p"])  # one comparison
    ok = (ds["success"].sel({"comp.variant": "quintic"}).values > 0.5)
    x = ds["tau_max_Nm"].sel({"comp.variant": "quintic"}).values[ok]
    c = qui["tau_max_Nm"]
    assert c["n"] == 36 and c["mean"] == pytest.approx(x.mean()) and c["max"] == pytest.approx(x.max())
    assert c["hi"] - c["mean"] == pytest.approx(1.96 * x.std(ddof=1) / np.sqrt(x.size))
    assert none["boundary"]["mean_F50"] == pytest.approx(29.0) and none["boundary"]["worst_F50"] == 28.0
    assert none["boundary"]["worst_phase"] == 0.6
    text = summary.table(s)
    assert "| quintic | 30.2 | 29.5 [28.5, 30.5] | 61.0 % [" in text and "+20.3 pts (12 / 0)" in text
    with pytest.raises(SpecError, match="--ref"):
        summary.summarize(ds, "comp.variant", ref="ref9")
    with pytest.raises(SpecError, match="no 'footstep_max_m'"):
        summary.summarize(ds.drop_vars("footstep_max_m"), "comp.variant")


def test_summary_cli(tmp_path, capsys):
    ds = _synthetic()
    for m in ("base_rise_max_m", "footstep_max_m", "tau_max_Nm"):
        ds[m] = (ds["success"].dims, np.full(ds["success"].shape, 0.01))
    path = tmp_path / "s.zarr"
    ds.to_zarr(str(path), consolidated=True)
    bnd = tmp_path / "boundary.json"
    bnd.write_text(json.dumps([{"comp.variant": "none", "push.phase": 0.1, "force_50_N": 30.0, "ci_low_N": 29.0,
                                "ci_high_N": 31.0}]))
    assert cli.main(["summary", str(path), "--boundary", str(bnd), "--out", str(tmp_path / "o")]) == 0
    out = capsys.readouterr().out
    assert "| none | 30.0 | 30.0 [29.0, 31.0] | 40.0 % [" in out and "| quintic | - | - |" in out
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["rows"][1]["vs_ref"]["only"] == 12
    for argv, msg in ((["summary", str(tmp_path / "missing.zarr")], "no sweep results"),
                      (["summary", str(path), "--ref", "ref9"], "--ref 'ref9'"),
                      (["summary", str(path), "--boundary", str(path / "nope.json")], "cannot read it"),
                      (["summary", str(path), "--axis", "comp.order"], "not an axis")):
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err
        assert msg in err and "Traceback" not in err, err
