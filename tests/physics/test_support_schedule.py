"""Specification tests of the controller's load sharing and support schedule (docs/controller.md sections
5-6): ``pressing_force`` and ``scheduled_support`` on hand-picked inputs."""
import jax
import jax.numpy as jnp
import pytest

from jaxbiped.params import default_gait, default_impedance
from jaxbiped.physics.controller import lever_share, pressing_force, scheduled_support

IMP = default_impedance()
W = 140.0  # weight [N]
press = jax.jit(pressing_force)
sched = jax.jit(scheduled_support)


def _press(walking, in_ds, u_ds=0.0, tau=None, w_min=None, x_c=0.0, x_u=0.1, p_ref=0.0):
    return float(press(IMP, W, jnp.asarray(walking), jnp.asarray(in_ds), u_ds, x_c, x_u, p_ref, tau, w_min))


def test_double_support_ramps_from_w_t_to_the_transfer_share():
    w_t, f_tr, win = float(IMP.w_t), float(IMP.f_transfer), float(IMP.transfer_window)
    assert _press(True, True, 0.0) == pytest.approx(w_t)  # touch-down: the paper's w_t
    assert _press(True, True, 1.0 - win) == pytest.approx(w_t)  # the ramp starts in the last window
    assert _press(True, True, 1.0 - 0.5 * win) == pytest.approx(w_t + 0.5 * (f_tr * W - w_t))  # C1 midpoint
    assert _press(True, True, 1.0) == pytest.approx(f_tr * W)  # end of double support


def test_single_support_releases_the_rest_of_the_load():
    f_tr, t_rel = float(IMP.f_transfer), float(IMP.t_release)
    assert _press(True, False, tau=0.0) == pytest.approx((1.0 - f_tr) * W)  # right after the switch
    assert _press(True, False, tau=0.5 * t_rel) == pytest.approx(0.5 * (1.0 - f_tr) * W)
    assert _press(True, False, tau=t_rel) == pytest.approx(0.0)  # the swing foot is free


def test_standing_presses_with_the_lever_share_above_a_floor():
    # the reference ZMP at 30 % of the way from the constrained to the unconstrained foot: 30 % of the weight
    assert _press(False, True, p_ref=0.03) == pytest.approx(0.3 * W)
    assert _press(False, True, p_ref=-0.05) == pytest.approx(float(IMP.w_t))  # behind: floor w_t
    assert _press(False, True, p_ref=-0.05, w_min=0.0) == pytest.approx(0.0)  # the stop's floor
    assert _press(False, True, p_ref=0.5) == pytest.approx(W)  # clipped at the whole weight
    assert float(lever_share(W, 0.2, 0.2, 0.3)) == pytest.approx(W)  # feet side by side: no 0/0


@pytest.mark.parametrize("t, expected", [(0.0, 0.0), (1.1, 0.0), (1.25, 1.0), (2.1, 1.0), (2.3, 0.0), (3.5, 1.0),
                                         (4.9, 0.0), (5.3, 1.0), (9.0, 1.0)])
def test_schedule_without_reference_zmp(t, expected):
    """Rear (left) foot before walking (t0 = t_hold + t_start = 1.2 s); step k's support foot is the right one
    for even k; after 4 steps the front (right) foot."""
    assert float(sched(default_gait(), jnp.asarray(t), 4.0)) == expected


def test_stop_keeps_the_rear_foot_until_the_reference_zmp_passes_the_midpoint():
    gp = default_gait()
    t = jnp.asarray(5.25)  # in the stop transition after 4 steps; last footprints at 3 S (left), 4 S (right)
    assert float(sched(gp, t, 4.0, jnp.asarray(0.34))) == 0.0  # before the midpoint 3.5 S: still the left foot
    assert float(sched(gp, t, 4.0, jnp.asarray(0.36))) == 1.0  # past it: the front (right) foot
    assert float(sched(gp, jnp.asarray(1.25), 0.0, jnp.asarray(0.0))) == 1.0  # no steps: the front foot at once
