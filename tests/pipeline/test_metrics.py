"""Each metric on synthetic step outputs (docs/metrics.md): the fall test's three criteria and divergence,
the support polygon and margin, the evaluation window and the gates of the accumulator."""
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbiped import metrics
from jaxbiped.params import StepOut, WalkCommand


def _out(params, t=2.0, z=None, pitch=0.0, fz=(70.0, 70.0), sole_x=(0.0, 0.1), sole_angle=(0.0, 0.0), zmp=0.05,
         qd=None, ss=1.0, d=0.0, udd=0.0, footstep=0.0, tau=None):
    q = np.zeros(9)
    q[1] = float(params.gait.Hz) if z is None else z
    q[2] = pitch
    z3 = jnp.zeros(3)
    cmd = WalkCommand(z3, z3, jnp.asarray(1.0), jnp.asarray(0.0), jnp.asarray(udd), jnp.asarray(0.0),
                      jnp.asarray(d), jnp.asarray(ss), z3, z3, z3, jnp.asarray(0.0), jnp.asarray(0.0),
                      jnp.asarray(footstep), jnp.zeros(2))
    return StepOut(jnp.asarray(t), jnp.asarray(q), jnp.zeros(9) if qd is None else jnp.asarray(qd),
                   jnp.zeros(6) if tau is None else jnp.asarray(tau),
                   jnp.zeros((2, 3)), jnp.asarray(zmp), jnp.zeros(2), jnp.asarray(fz), jnp.zeros(2),
                   jnp.asarray(sole_x), jnp.asarray(sole_angle), jnp.cos(jnp.asarray(sole_angle)), cmd)


def _fall(params, **kw):
    scale = kw.pop("scale", 1.0)
    return tuple(bool(x) for x in metrics.fall_test(params, _out(params, **kw), scale))


def test_fall_criteria(params):
    Hz = float(params.gait.Hz)
    assert _fall(params) == (False, False)
    assert _fall(params, z=Hz - 0.119) == (False, False)
    assert _fall(params, z=Hz - 0.121) == (True, False)  # the base sank by more than FALL_DZ
    assert _fall(params, z=Hz + 0.121) == (True, False)
    assert _fall(params, pitch=0.51) == (True, False)  # pitched beyond FALL_PITCH
    assert _fall(params, sole_angle=(0.0, -0.36)) == (True, False)  # a loaded sole tipped over
    # an unloaded sole may tilt (a swing foot): loaded = above 5 % of the weight (14 kg: 6.9 N)
    assert _fall(params, fz=(140.0, 6.0), sole_angle=(0.0, 0.5)) == (False, False)
    assert _fall(params, fz=(140.0, 7.5), sole_angle=(0.0, 0.5)) == (True, False)
    assert _fall(params, z=Hz - 0.2, scale=2.0) == (False, False)  # tuning's freeze: thresholds scaled


def test_divergence_is_not_a_fall(params):
    qd = np.zeros(9)
    qd[4] = 2e3
    assert _fall(params, qd=qd) == (False, True)
    assert _fall(params, z=float("nan")) == (False, True)
    assert _fall(params, z=0.0, qd=qd) == (False, True)  # diverged takes precedence


def test_support_polygon_and_margin(params):
    r = params.robot  # soles 0.2 m long
    out = _out(params, sole_x=(0.0, 0.3), zmp=0.05)
    heel, toe = metrics.support_hull(out, r)
    assert (float(heel), float(toe)) == pytest.approx((-0.1, 0.4))
    assert float(metrics.support_margin(out, r)) == pytest.approx(0.15)
    assert float(metrics.support_margin(_out(params, sole_x=(0.0, 0.3), zmp=0.45), r)) == pytest.approx(-0.05)
    one = _out(params, fz=(140.0, 1.0), sole_x=(0.0, 0.3), zmp=0.08)  # the front foot carries ~nothing
    assert float(metrics.support_margin(one, r)) == pytest.approx(0.02)
    assert bool(metrics.standing(jnp.asarray([40.0, 40.0]), r)) and not bool(metrics.standing(jnp.asarray([30.0, 30.0]), r))


def test_accumulator_window_gates_and_end(params):
    p = params  # push at 1.8 s for 0.2 s: window [1.8, 3.0] s
    acc = metrics.init(jnp.float64)
    acc = metrics.update(acc, p, _out(p, t=1.0, zmp=0.3, d=0.09, udd=5.0, footstep=0.2, tau=[50.0] * 6), 0)
    # (before the window: nothing)
    assert float(acc.m.footstep_max_m) == 0.0 and float(acc.m.tau_max_Nm) == 0.0
    assert float(acc.m.min_margin_m) == np.inf and float(acc.m.zmp_max_forward_m) == -np.inf
    acc = metrics.update(acc, p, _out(p, t=1.9, zmp=0.05, d=0.03, udd=1.0), 1)
    assert float(acc.m.min_margin_m) == pytest.approx(0.15) and float(acc.m.zmp_max_forward_m) == pytest.approx(0.03)
    assert float(acc.m.zdd_desired_max_jump) == pytest.approx(4.0)  # |1 - 5|: udd_prev from the step before
    acc = metrics.update(acc, p, _out(p, t=2.0, zmp=0.0, d=0.08, ss=0.0), 2)  # double support: margin not gated in
    assert float(acc.m.min_margin_m) == pytest.approx(0.15) and float(acc.m.zmp_max_forward_m) == pytest.approx(0.03)
    acc = metrics.update(acc, p, _out(p, t=2.1, z=float(p.gait.Hz) + 0.01, footstep=-0.04,
                                      tau=[1.0, -30.0, 2.0, 0.0, 5.0, 0.0]), 3)
    assert float(acc.m.base_rise_max_m) == pytest.approx(0.01)
    # the footstep change and the peak torque as magnitudes, over the whole window (double support too)
    assert float(acc.m.footstep_max_m) == pytest.approx(0.04) and float(acc.m.tau_max_Nm) == pytest.approx(30.0)
    acc = metrics.update(acc, p, _out(p, t=2.2, pitch=0.7), 4)  # falls
    assert bool(acc.m.fell) and not bool(acc.m.diverged) and float(acc.m.t_fall) == pytest.approx(2.2)
    assert bool(metrics.ended(acc))
    after = metrics.update(acc, p, _out(p, t=2.3, zmp=0.1, d=0.09, z=float(p.gait.Hz) + 0.05), 5)
    for a, b in zip(acc.m, after.m):  # nothing is folded in after the end
        assert float(a) == float(b)
    assert float(metrics.update(metrics.init(jnp.float64), p, _out(p, t=3.1, d=0.09), 0).m.zmp_max_forward_m) == -np.inf
