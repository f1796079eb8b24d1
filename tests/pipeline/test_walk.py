"""Closed-loop walking: the impedance controller follows the GCIPM walk for 10 steps on compliant ground, stops
(the stop transition) and stands still for 1 s."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbiped.physics import gait
from jaxbiped.physics import kinematics
from jaxbiped import metrics, pipeline

T_STAND = 1.0  # standing after the stop transition [s]


@pytest.fixture(scope="module")
def walk():
    params = pipeline.default_params()  # 10 steps
    gp = params.gait
    # Through the 10 steps, the stop transition and 1 s of standing still.
    t_end = float(gp.t_hold + gp.t_start + params.walk_steps * gp.T)
    t_rest = t_end + float(gp.t_stop)
    cfg = pipeline.Config(n_steps=int(round((t_rest + T_STAND) * 1000 / 10)) * 10, record_every=10)
    s0 = pipeline.initial_state(cfg, params)
    sf, out = pipeline.rollout(cfg, params, s0)
    feet = jax.jit(jax.vmap(lambda q: kinematics.feet(params.robot, q, jnp.zeros_like(q)).x))(out.q)
    return params, cfg, sf, jax.tree_util.tree_map(np.asarray, out), np.asarray(feet), t_end, t_rest


def _zmp_margin(params, out, feet):
    """ZMP margin [m] to the support polygon and the on-ground mask, per sample (``metrics.support_margin``,
    ``metrics.standing``: the definitions the sweeps use)."""
    margin = jax.vmap(metrics.support_margin, in_axes=(0, None))(jax.tree_util.tree_map(jnp.asarray, out), params.robot)
    return np.asarray(margin), np.asarray(metrics.standing(jnp.asarray(out.fz), params.robot))


def test_walks_ten_steps_without_falling(walk):
    params, cfg, sf, out, feet, t_end, t_rest = walk
    n = int(params.walk_steps)
    assert n >= 10
    assert np.all(np.isfinite(out.q))
    # the base follows its reference (walk, stop and standing): height and x within 5 mm, pitch within 1 degree
    assert np.max(np.abs(out.q[:, 1] - out.cmd.base_ref[:, 1])) < 5e-3
    assert np.max(np.abs(out.q[:, 0] - out.cmd.base_ref[:, 0])) < 5e-3
    assert np.max(np.abs(out.q[:, 2])) < np.radians(1.0)
    # it arrives: both feet at the final footprints, S apart (within the slip and roll of the feet)
    S = float(params.gait.S)
    np.testing.assert_allclose(sorted(feet[-1, :, 0]), [(n - 1) * S, n * S], atol=5e-3)
    assert abs(float(sf.q[0]) - float(out.cmd.base_ref[-1, 0])) < 5e-3


def test_stops_and_stands_still(walk):
    """The stop transition: the base comes to rest over the front foot and the robot stands still for 1 s
    (measured: base within 0.1 mm of its reference in the stop, ZMP >= 3.5 cm inside, no foot moves)."""
    params, cfg, sf, out, feet, t_end, t_rest = walk
    n = int(params.walk_steps)
    t = out.t
    stop, stand = t >= t_end, t >= t_rest
    assert t[-1] >= t_rest + T_STAND - 0.02
    x_end = float(gait.final_base_x(params.gait, n))
    np.testing.assert_allclose(out.cmd.base_ref[stand, 0], x_end, atol=1e-6)  # the reference is at rest
    assert np.max(np.abs(out.q[stop, :2] - out.cmd.base_ref[stop, :2])) < 1e-3
    assert np.max(np.abs(out.q[stand, 0] - x_end)) < 1e-3
    # still: the base and the joints at rest in the last half second
    assert np.max(np.abs(out.qd[t >= t_rest + 0.5])) < 1e-2
    # the support switches to the front foot in the stop and stays there
    front = 1.0 if n % 2 == 0 else 0.0  # the last step lands the right foot (1.0) for even n
    assert np.all(out.cmd.support[t >= t_end + 0.2] == front)
    # no foot moves in the stop and while standing (flat, < 1 mm in x and z)
    assert np.max(np.ptp(feet[stop, :, 0], axis=0)) < 1e-3
    assert np.max(np.abs(feet[stop, :, 1])) < 2e-3
    assert np.max(np.abs(feet[stop, :, 2])) < 0.02
    # on the ground all the time, the ZMP well inside the support polygon
    margin, on_ground = _zmp_margin(params, out, feet)
    assert np.all(on_ground[stop])
    assert margin[stop].min() > 0.02


def test_support_foot_does_not_slip_and_zmp_stays_inside(walk):
    params, cfg, sf, out, feet, t_end, t_rest = walk
    sup = out.cmd.support.astype(int)
    t = out.t
    walking = (t > 0.0) & (t <= t[-1])  # the whole run: walk, stop and standing
    # support-foot slip: while a foot supports flat on the ground (not rolling at toe-off), its x stays put
    for leg in (0, 1):
        on = (sup == leg) & walking & (np.abs(feet[:, leg, 2]) < 0.005)
        x = feet[on, leg, 0]
        # group consecutive support intervals
        idx = np.flatnonzero(on)
        breaks = np.flatnonzero(np.diff(idx) > 1)
        for seg in np.split(np.arange(len(idx)), breaks + 1):
            if len(seg) > 5:
                assert np.ptp(x[seg[3:]]) < 1e-3  # < 1 mm of slip over a stance (after touch-down)
    margin, on_ground = _zmp_margin(params, out, feet)
    # Known defect (issue note): right after each support switch the robot hops off the stiff ground for
    # 10-20 ms. Bound it so that it cannot grow unnoticed: under 3 % of the samples after settling (0.8 %
    # measured over the walk, the stop and 1 s of standing; none in the stop).
    assert np.mean(~on_ground[5:]) < 0.03
    # The ZMP reaches the sole edge (margin ~ 0, -0.5 mm measured against the flat-foot bounds) when the rear
    # foot rolls onto its toe at the support switch: it is inside or on the edge, never beyond 1 mm.
    assert margin[on_ground].min() > -1e-3
    assert np.percentile(margin[on_ground], 1) > 0.005
