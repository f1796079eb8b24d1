"""Mean first-passage time (jaxbiped.study.mfpt): the estimators on synthetic censored data with a known rate,
the push sequences (seeded, shared by every setting, one push per step), and a short study on the simulator."""
import json
import math

import numpy as np
import pytest

from jaxbiped import cli, pipeline
from jaxbiped.errors import SpecError
from jaxbiped.study import mfpt, stats


def test_exponential_estimate_with_censoring_recovers_the_rate():
    rng = np.random.default_rng(3)
    true_mfpt, horizon, n = 40.0, 60.0, 4000
    t = rng.exponential(true_mfpt, n)
    fell = t < horizon
    steps = np.minimum(t, horizon)  # survivors censored at the horizon
    r = stats.mfpt(steps, fell)
    assert r["lower"] < true_mfpt < r["upper"]
    assert r["mfpt"] == pytest.approx(true_mfpt, rel=0.05)
    assert np.mean(steps) < 0.8 * true_mfpt  # the naive mean of censored times is biased low
    # Kaplan-Meier of the same data follows exp(-t / MFPT), its band holds the truth at a few points
    tk, S, lo, hi = stats.kaplan_meier(steps, fell)
    for x in (10.0, 30.0, 55.0):
        j = np.searchsorted(tk, x, side="right") - 1
        assert lo[j] <= math.exp(-x / true_mfpt) <= hi[j], (x, S[j], lo[j], hi[j])


def test_kaplan_meier_by_hand():
    # times 1 (fell), 2 (censored), 3 (fell), 3 (fell), 5 (censored): at t = 1, 5 at risk -> 4/5; at t = 3, 3 at
    # risk, 2 fall -> 4/5 * 1/3
    t, S, lo, hi = stats.kaplan_meier([1, 2, 3, 3, 5], [True, False, True, True, False])
    np.testing.assert_allclose(t, [0, 1, 3])
    np.testing.assert_allclose(S, [1, 0.8, 0.8 / 3])
    assert np.all(lo <= S) and np.all(S <= hi)


SPEC = """
[sweep]
name = "tiny-mfpt"
dtype = "float32"
seed = 4
[[axis]]
name = "comp.variant"
values = ["none", "quintic"]
[mfpt]
walks = 3
horizon_steps = 3
rate = 50.0
force = [-70.0, 70.0]
duration = [0.15, 0.2]
"""


def _parse(text):
    import tomllib

    return mfpt.parse_mfpt(tomllib.loads(text), text, pipeline.default_params())


def test_push_sequences_are_seeded_one_per_step_and_inside_it():
    ms = _parse(SPEC)
    a, b = mfpt.draws(ms, 1.0), mfpt.draws(ms, 1.0)
    for k in ("occurs", "offset", "force", "duration"):
        np.testing.assert_array_equal(a[k], b[k])
    assert a["occurs"].shape == (3, 3) and a["p_step"] == pytest.approx(1 - math.exp(-50.0))
    assert np.all(a["offset"] > 0) and np.all(a["offset"] + a["duration"] < 1.0)
    for text, msg in [(SPEC.replace("rate = 50.0", "rate = -1"), "mfpt.rate"),
                      (SPEC.replace('"comp.variant"', '"push.force"').replace('["none", "quintic"]', "[1.0]"),
                       "compensator settings"),
                      (SPEC.replace("duration = [0.15, 0.2]", "duration = [0.5, 0.99]"), "20 ms"),
                      (SPEC.replace("walks = 3", "walks = 3\nspeed = 1"), "unknown field mfpt.speed"),
                      (SPEC.split("[mfpt]")[0], "no \\[mfpt\\] table"),
                      (SPEC.replace('seed = 4', 'seed = 4\nwarm_start = 0.05'), "does not apply")]:
        with pytest.raises(SpecError, match=msg):
            _parse(text)


def test_short_study_on_the_simulator(tmp_path, monkeypatch, capsys):
    """3 walks x 3 steps per variant with a strong push almost every step: walks fall, each fall is counted
    once, at its step, and both variants met the same pushes (their records pair member by member). Killed
    after its second step's checkpoint and run again, the study goes on from there to the same result."""
    f = tmp_path / "m.toml"
    f.write_text(SPEC)
    assert cli.main(["mfpt", str(f), "--out", str(tmp_path / "o"), "--quiet"]) == 0
    res = json.loads((tmp_path / "o" / "mfpt.json").read_text())
    assert [r["comp.variant"] for r in res["settings"]] == ["none", "quintic"]
    for r in res["settings"]:
        assert r["walks"] + r["diverged"] == 3
        fell_steps = [s for s in r["steps_walked"] if s is not None and s < 3]
        assert len(fell_steps) == r["falls"] and r["falls"] >= 1  # 70 N pushes topple it
        assert all(0 <= s < 3 for s in fell_steps)
    assert "vs_first" in res["settings"][1]
    assert (tmp_path / "o" / "survival.png").stat().st_size > 10_000

    # interrupted after the checkpoint of step 2, then run again on the same folder: the same walks
    monkeypatch.setattr(mfpt, "CHECKPOINT_EVERY", 1)
    real_save = mfpt._Checkpoint.save

    def save_then_die(self, step, *a):
        real_save(self, step, *a)
        if step == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(mfpt._Checkpoint, "save", save_then_die)
    ms = mfpt.load_mfpt(f)
    with pytest.raises(KeyboardInterrupt):
        mfpt.run_mfpt(ms, tmp_path, progress=False)
    assert int(np.load(tmp_path / "mfpt_state.npz")["step"]) == 2
    monkeypatch.setattr(mfpt._Checkpoint, "save", real_save)
    capsys.readouterr()
    again = mfpt.run_mfpt(mfpt.load_mfpt(f), tmp_path, progress=True)
    assert "resuming at step 2 of 3" in capsys.readouterr().err
    for a, b in zip(res["settings"], again["settings"]):
        assert a["steps_walked"] == b["steps_walked"] and a["falls"] == b["falls"]
