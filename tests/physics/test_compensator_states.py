"""The compensator's state machine (docs/compensator.md section 5), step by step on hand-made inputs: idle,
acting, returning, each trigger, the gate, ref. [9]'s exact cancelling acceleration."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbiped.params import TRIGGERS, default_compensator, initial_comp_state
from jaxbiped.physics.compensator import comp_update, f_of_d
from jaxbiped.physics.polynomials import return_eval

DT = 1e-3
M0 = 10.0  # base mass [kg]
SF = 140.0  # total vertical ground force [N]
X0 = 0.0  # base-mass x [m]; the support sole's centre is at 0 too


def _comp(kind="paper", **kw):
    c = default_compensator(kind)
    return dataclasses.replace(c, **{k: jnp.asarray(float(v)) for k, v in kw.items()})


@jax.jit
def _step(c, cs, t, d, enable, x0):
    """One update with the total ZMP at the support foot's (x_zmp = d, SM = d SF)."""
    return comp_update(c, cs, t, DT, d, jnp.asarray(True), 0.0, x0, SF, d * SF, M0, enable=enable)


def _run(c, ds, enable=None, cs=None, x0=X0):
    """Feed the sequence of d values; returns the list of states after each step."""
    cs = initial_comp_state(jnp.float64) if cs is None else cs
    enable = [True] * len(ds) if enable is None else enable
    out = []
    for k, (d, e) in enumerate(zip(ds, enable)):
        cs = _step(c, cs, jnp.asarray(k * DT), jnp.asarray(d), jnp.asarray(e), jnp.asarray(x0))
        out.append(jax.tree_util.tree_map(np.asarray, cs))
    return out


def test_idle_inside_the_dead_zone_and_without_a_compensator():
    for s in _run(_comp(), [0.0, 0.03, -0.039, 0.0399]):
        assert s.mode == 0 and s.u == 0 and s.udd == 0
    for s in _run(_comp("none"), [0.08] * 5):  # kind none never acts
        assert s.mode == 0 and s.u == 0


def test_acting_integrates_f_of_d_with_the_sign_rule():
    c = _comp(trigger=TRIGGERS["zmp"])
    states = _run(c, [0.06] * 3)
    f = float(f_of_d(0.06, c.d0, c.ds, c.amax))
    # x0 SF - SM = -0.06 SF < 0 and d > 0: the command lifts the base (+f), pulling the ZMP back toward x0
    ud = u = 0.0
    for s in states:
        ud += DT * f
        u += DT * ud  # semi-implicit Euler
        assert s.mode == 1 and s.udd == pytest.approx(f) and s.ud == pytest.approx(ud) and s.u == pytest.approx(u)
    # toward the heel: lifting still pulls the ZMP toward the base (x0 = 0, the sole's centre): +f again
    assert _run(c, [-0.06])[0].udd == pytest.approx(f)
    # the base 10 cm ahead of the ZMP: lifting would push the ZMP further toward the toe, so it lowers (-f)
    s = _run(c, [0.06], x0=0.1)[0]
    assert s.mode == 1 and s.udd == pytest.approx(-f)


def test_zmp_trigger_starts_a_c2_quintic_return_that_ends_idle():
    c = _comp(trigger=TRIGGERS["zmp"], order=5.0)
    states = _run(c, [0.07] * 50 + [0.02] * 450)
    acting, first_ret = states[49], states[50]
    assert acting.mode == 1 and first_ret.mode == 2
    assert first_ret.t_trig == pytest.approx(50 * DT)
    # the path starts where the acting phase left off: u0 = the offset integrated at the trigger step, v0 its
    # rate, a0 = the command then (f(0.02) = 0: inside the dead zone), and it is C2 at its start
    ud0 = acting.ud
    u0 = acting.u + DT * ud0
    np.testing.assert_allclose(first_ret.coeffs[:3], [u0, ud0, 0.0], atol=1e-15)
    u, ud, udd = return_eval(first_ret.coeffs, 0.0, c.t_return)
    assert (float(u), float(ud), float(udd)) == pytest.approx((float(u0), float(ud0), 0.0), abs=1e-15)
    end = states[50 + int(round(float(c.t_return) / DT))]
    assert end.mode == 0 and end.u == 0 and end.ud == 0 and end.udd == 0
    assert all(s.mode == 2 for s in states[50:50 + int(round(float(c.t_return) / DT))])


def test_height_trigger_starts_the_return_at_h_max():
    c = _comp(trigger=TRIGGERS["height"], amax=3.0, h_max=0.002)
    states = _run(c, [0.08] * 200)
    k = next(i for i, s in enumerate(states) if s.mode == 2)
    assert abs(states[k - 1].u) < 0.002 <= abs(states[k - 1].u + DT * (states[k - 1].ud + DT * states[k - 1].udd))
    assert all(s.mode == 1 for s in states[:k])


def test_braking_trigger_keeps_the_return_below_h_max():
    """trigger 3 (brake): the return starts when the path started now would peak at h_max, so the offset peaks
    there; the height trigger (1) starts it at h_max and the still rising base overshoots. Default gains
    (amax 1 m/s^2, h_max 1.5 cm, Tr 0.4 s), the ZMP held beyond the dead zone. (From a large acceleration,
    amax = 3 with h_max = 4 mm, even an immediate quintic return peaks at twice h_max: C2 continues it.)"""
    for order in (3.0, 5.0):
        peaks = {}
        for name in ("height", "brake"):
            c = _comp(trigger=TRIGGERS[name], order=order)
            states = _run(c, [0.08] * 700)
            k = next(i for i, s in enumerate(states) if s.mode == 2)
            end = k + int(round(float(c.t_return) / DT))  # the first return's end (then it acts again: d stays)
            assert all(s.mode == 2 for s in states[k:end - 1])
            peaks[name] = (k, max(abs(float(s.u)) for s in states[:end]))
        (k_h, peak_h), (k_b, peak_b) = peaks["height"], peaks["brake"]
        h_max = float(_comp().h_max)
        assert k_b < k_h and peak_h > 1.4 * h_max, (order, peaks)
        # within 1 %: the 12 samples of the path and one step's delay
        assert h_max <= peak_b <= 1.01 * h_max, (order, peaks)


def test_return_peak_against_a_dense_sampling():
    from jaxbiped.physics.polynomials import return_coeffs, return_peak

    rng = np.random.default_rng(1)
    for u0, v0, a0 in rng.normal(0, [0.01, 0.05, 1.0], size=(20, 3)):
        c = return_coeffs(u0, v0, a0, 0.4, 5.0)
        dense = float(np.max(np.abs(np.asarray(return_eval(c, jnp.linspace(0, 0.4, 2001), 0.4)[0]))))
        assert float(return_peak(c, 0.4)) == pytest.approx(dense, rel=0.03)


def test_the_gate_closing_starts_the_return_unless_only_the_height_triggers():
    ds = [0.07] * 20 + [0.07] * 5
    gate = [True] * 20 + [False] * 5
    either = _run(_comp(trigger=TRIGGERS["either"]), ds, gate)
    assert either[19].mode == 1 and either[20].mode == 2
    # the quintic starts from the acceleration last applied (the gate just closed, the command is 0)
    assert either[20].coeffs[2] == pytest.approx(0.5 * either[19].udd)
    height = _run(_comp(trigger=TRIGGERS["height"]), ds, gate)
    # height trigger only: the closed gate zeroes the command and the offset keeps its rate until h_max
    assert all(s.mode == 1 and s.udd == 0 for s in height[20:])
    assert height[24].ud == pytest.approx(height[19].ud)


def test_cubic_return_is_c1():
    c = _comp(trigger=TRIGGERS["zmp"], order=3.0)
    states = _run(c, [0.07] * 30 + [0.02])
    co = np.asarray(states[-1].coeffs)
    assert co[4] == 0 and co[5] == 0  # a cubic
    T = float(c.t_return)
    powers = T ** np.arange(6)
    assert co @ powers == pytest.approx(0.0, abs=1e-15)  # u(Tr) = 0
    assert co[1:] @ (np.arange(1, 6) * powers[:5]) == pytest.approx(0.0, abs=1e-14)  # u'(Tr) = 0
    assert abs(2 * co[2] + 6 * co[3] * T) > 1e-3  # its acceleration jumps to 0 at the end (C1, not C2)


def test_ref9_acts_beyond_its_boundary_with_the_exact_cancelling_acceleration():
    c = _comp("ref9", a_cancel_max=100.0)
    assert _run(c, [0.07])[0].mode == 0  # inside the boundary (8 cm): idle
    d = 0.09
    s = _run(c, [d])[0]
    assert s.mode == 1
    a = s.udd
    x_star = float(c.d_boundary)  # the boundary point on d's side (sole centre 0)
    # the base's extra vertical force m0 a moves the ZMP exactly onto the boundary: SM'/SF' = x_star
    assert (d * SF + M0 * a * X0) / (SF + M0 * a) == pytest.approx(x_star, rel=1e-12)
    # bounded where it would be huge (near-singular: the base above the boundary point)
    assert a == pytest.approx(1.75)
    assert _run(_comp("ref9", a_cancel_max=1.0), [d])[0].udd == pytest.approx(1.0)
