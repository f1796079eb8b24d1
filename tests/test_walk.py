"""Closed-loop walking: the impedance controller follows the GCIPM walk for 10 steps on compliant ground."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbiped import kinematics, pipeline


@pytest.fixture(scope="module")
def walk():
    params = pipeline.default_params()  # 10 steps
    gp = params.gait
    # Through the 10 steps and the last double support. The stop transition that follows is not yet stable
    # (the new support foot tips when the stop quintic starts; see the README's status table).
    t_end = float(gp.t_hold + gp.t_start + params.walk_steps * gp.T)
    cfg = pipeline.Config(n_steps=int(round(t_end * 1000 / 10)) * 10, record_every=10)
    s0 = pipeline.initial_state(cfg, params, pipeline.walk_initial_pose(params))
    sf, out = pipeline.rollout(cfg, params, s0)
    feet = jax.jit(jax.vmap(lambda q: kinematics.feet(params.robot, q, jnp.zeros_like(q)).x))(out.q)
    return params, cfg, sf, jax.tree_util.tree_map(np.asarray, out), np.asarray(feet)


def test_walks_ten_steps_without_falling(walk):
    params, cfg, sf, out, feet = walk
    n = int(params.walk_steps)
    assert n >= 10
    assert np.all(np.isfinite(out.q))
    # the base follows its reference: height within 5 mm, x within 5 mm, pitch within 1 degree
    assert np.max(np.abs(out.q[:, 1] - out.cmd.base_ref[:, 1])) < 5e-3
    assert np.max(np.abs(out.q[:, 0] - out.cmd.base_ref[:, 0])) < 5e-3
    assert np.max(np.abs(out.q[:, 2])) < np.radians(1.0)
    # it arrives: both feet at the final footprints, S apart (within the slip and roll of the feet)
    S = float(params.gait.S)
    np.testing.assert_allclose(sorted(feet[-1, :, 0]), [(n - 1) * S, n * S], atol=5e-3)
    assert abs(float(sf.q[0]) - float(out.cmd.base_ref[-1, 0])) < 5e-3


def test_support_foot_does_not_slip_and_zmp_stays_inside(walk):
    params, cfg, sf, out, feet = walk
    sup = out.cmd.support.astype(int)
    half = float(params.robot.sole_length) / 2
    t = out.t
    walking = (t > 0.0) & (t < t[-1])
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
    # ZMP inside the support polygon (the hull of the feet that carry load)
    loaded = out.fz > 1.0
    heel = np.where(loaded, feet[:, :, 0] - half, np.inf).min(1)
    toe = np.where(loaded, feet[:, :, 0] + half, -np.inf).max(1)
    margin = np.minimum(out.zmp - heel, toe - out.zmp)
    on_ground = out.fz.sum(1) > 0.5 * float(params.robot.total_mass * params.robot.gravity)
    # Known defect (issue note): right after each support switch the robot hops off the stiff ground for
    # 10-20 ms. Bound it so that it cannot grow unnoticed: under 3 % of the samples after settling (2.3 % measured).
    assert np.mean(~on_ground[5:]) < 0.03
    # The ZMP reaches the sole edge (margin ~ 0, -0.5 mm measured against the flat-foot bounds) when the rear
    # foot rolls onto its toe at the support switch: it is inside or on the edge, never beyond 1 mm.
    assert margin[on_ground].min() > -1e-3
    assert np.percentile(margin[on_ground], 1) > 0.005
