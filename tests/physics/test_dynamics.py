"""Dynamics against an independent reference: the Lagrangian, derived with autodiff from positions only."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbiped.physics import dynamics
from jaxbiped.physics import integrator
from jaxbiped.physics import kinematics
from jaxbiped import params as jparams
import reference


def _robot_variant():
    r = jparams.default_robot()
    return jparams.Robot(**{**r.__dict__,
                          "c_base": jnp.array([0.03, 0.08]), "p_hip": jnp.array([0.01, -0.05]),
                          "m_seg": jnp.array([1.1, 0.6, 0.5]), "c_seg": jnp.array([[0.01, -0.1], [-0.02, -0.15], [0.03, -0.02]]),
                          "l_thigh": jnp.array(0.3), "ankle_x": jnp.array(0.02)})


def _lagrangian_parts(robot, q, qd):
    """Kinetic and potential energy from body positions and angles only (jvp gives the velocities): an
    independent route to M and b that shares nothing with dynamics.py's Jacobians."""

    def positions(q):
        kin = kinematics.legs(robot, q)
        pb = q[:2] + kinematics.rot(q[2], robot.c_base)
        ps = jnp.stack([q[None, :2] + kinematics.segment_points(kin, s, robot.c_seg[s][None])[:, 0] for s in range(3)])
        return pb, ps, kin.phi

    (pb, ps, _), (vb, vs, w) = jax.jvp(positions, (q,), (qd,))
    T = 0.5 * robot.m_base * jnp.sum(vb**2) + 0.5 * robot.I_base * w[0, 0] ** 2
    T = T + 0.5 * jnp.sum(robot.m_seg[:, None] * jnp.sum(vs**2, -1)) + 0.5 * jnp.sum(robot.I_seg[None] * w[:, 1:] ** 2)
    V = robot.gravity * (robot.m_base * pb[1] + jnp.sum(robot.m_seg[:, None] * ps[..., 1]))
    return T, V


def _states(n, seed=0):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-1.5, 1.5, size=(n, 9))
    q[:, :2] = rng.uniform(-3, 3, size=(n, 2))
    return jnp.array(q), jnp.array(rng.normal(0, 2, size=(n, 9)))


@pytest.mark.parametrize("robot", [jparams.default_robot(), _robot_variant()], ids=["default", "variant"])
def test_mass_matrix_is_hessian_of_kinetic_energy_and_spd(robot):
    qs, qds = _states(50)
    M = jax.jit(jax.vmap(lambda q: dynamics.mass_matrix(robot, q)))(qs)
    Mh = jax.jit(jax.vmap(lambda q, qd: jax.hessian(lambda v: _lagrangian_parts(robot, q, v)[0])(qd)))(qs, qds)
    np.testing.assert_allclose(M, Mh, atol=1e-12 * float(jnp.abs(M).max()))
    np.testing.assert_allclose(M, jnp.swapaxes(M, 1, 2), atol=0)
    assert float(jnp.linalg.eigvalsh(M).min()) > 0


@pytest.mark.parametrize("robot", [jparams.default_robot(), _robot_variant()], ids=["default", "variant"])
def test_bias_forces_match_lagrange_equations(robot):
    """b = Mdot qd - dL/dq with L = T - V."""
    qs, qds = _states(50, seed=1)
    L = lambda q, qd: _lagrangian_parts(robot, q, qd)[0] - _lagrangian_parts(robot, q, qd)[1]

    def b_ref(q, qd):
        mdot_qd = jax.jvp(lambda qq: jax.grad(L, 1)(qq, qd), (q,), (qd,))[1]
        return mdot_qd - jax.grad(L, 0)(q, qd)

    ref = jax.jit(jax.vmap(b_ref))(qs, qds)
    b = jax.jit(jax.vmap(lambda q, qd: dynamics.bias_forces(robot, q, qd)))(qs, qds)
    for i in range(len(qs)):
        np.testing.assert_allclose(b[i], ref[i], atol=1e-11 * float(jnp.abs(ref[i]).max()))


def test_block_solve_matches_dense_solve_with_damping():
    robot = jparams.default_robot()
    qs, qds = _states(10, seed=2)
    rng = np.random.default_rng(3)
    for q, qd in zip(qs, qds):
        Q = jnp.array(rng.normal(size=9) * 10)
        d = jnp.array(rng.uniform(0, 2, size=9))
        qdd = dynamics.forward_dynamics(robot, q, qd, Q, d)
        M = dynamics.mass_matrix(robot, q)
        b = dynamics.bias_forces(robot, q, qd)
        ref = jnp.linalg.solve(M + jnp.diag(d), Q - b)
        np.testing.assert_allclose(qdd, ref, rtol=1e-9, atol=1e-9)


def test_partition_reassembles_equations_of_motion():
    """Eqs. (1)-(3): with qdd from forward dynamics under foot wrenches h, each partitioned row balances."""
    robot = jparams.default_robot()
    qs, qds = _states(6, seed=4)
    rng = np.random.default_rng(5)
    for q, qd in zip(qs, qds):
        tau = jnp.array(rng.normal(size=6) * 5)
        h = jnp.array(rng.normal(size=(2, 3)) * 20)  # (F_x, F_z, M_y) on left and right foot ref points
        feet = kinematics.feet(robot, q, qd)
        Q = jnp.zeros(9).at[3:].set(tau)
        for leg in (0, 1):
            Q = Q + reference.leg_jacobian_to_full(feet.J[leg], leg).T @ h[leg]
        qdd = dynamics.forward_dynamics(robot, q, qd, Q)
        for support in (0, 1):
            p = reference.partition(robot, q, qd, support)
            c, u = (support, 1 - support)
            sl_c, sl_u = jparams.LEG_SLICES[c], jparams.LEG_SLICES[u]
            a0 = qdd[:3]
            r1 = p.H_c @ qdd[sl_c] + p.G_c @ a0 + p.D_c @ h[c] + p.n_c - tau[3 * c:3 * c + 3]
            r2 = p.H_u @ qdd[sl_u] + p.G_u @ a0 + p.D_u @ h[u] + p.n_u - tau[3 * u:3 * u + 3]
            r3 = p.Q_c @ qdd[sl_c] + p.Q_u @ qdd[sl_u] + p.R @ a0 + p.P_c @ h[c] + p.P_u @ h[u] + p.g
            for r in (r1, r2, r3):
                np.testing.assert_allclose(r, 0.0, atol=1e-10)


def test_feet_jacobian_and_jdot_against_autodiff():
    robot = _robot_variant()
    qs, qds = _states(5, seed=6)

    def x_feet(q):
        return kinematics.feet(robot, q, jnp.zeros_like(q)).x

    for q, qd in zip(qs, qds):
        fs = kinematics.feet(robot, q, qd)
        Jfull = jax.jacfwd(x_feet)(q)  # (2, 3, 9)
        for leg in (0, 1):
            np.testing.assert_allclose(reference.leg_jacobian_to_full(fs.J[leg], leg), Jfull[leg], atol=1e-12)
        # Jdot qd = d/dt (J qd) at fixed qd = second directional derivative of x along qd
        acc = jax.jvp(lambda qq: jax.jvp(x_feet, (qq,), (qd,))[1], (q,), (qd,))[1]
        np.testing.assert_allclose(fs.Jdqd, acc, atol=1e-11)


def test_leg_ik_round_trips_through_forward_kinematics():
    robot = _robot_variant()
    rng = np.random.default_rng(7)
    for _ in range(20):
        target = jnp.array([rng.uniform(-0.15, 0.15), -rng.uniform(0.35, 0.5)])
        pitch, foot_angle = rng.uniform(-0.3, 0.3, size=2)
        angles = kinematics.leg_ik(robot, target, pitch, foot_angle)
        q = jnp.zeros(9).at[2].set(pitch).at[3:6].set(angles)
        kin = kinematics.legs(robot, q)
        hip_to_ankle = kin.joints_rel[0, 3] - kin.joints_rel[0, 1]
        np.testing.assert_allclose(hip_to_ankle, target, atol=1e-12)
        np.testing.assert_allclose(kin.phi[0, 3], foot_angle, atol=1e-12)
        assert float(angles[1]) >= 0.0


def test_energy_helper_matches_lagrangian():
    robot = jparams.default_robot()
    qs, qds = _states(3, seed=8)
    for q, qd in zip(qs, qds):
        T, V = integrator.energy(robot, q, qd)
        T2, V2 = _lagrangian_parts(robot, q, qd)
        np.testing.assert_allclose([T, V], [T2, V2], rtol=1e-12)


def test_foot_velocities_are_the_derivative_of_the_foot_poses(robot, random_states):
    """The hot path's foot velocities (``kinematics.feet_s``, J qd) against central differences of the foot
    poses along qd, and its Jdot qd against the second difference, at random states (float64)."""
    q, qd = random_states
    h = 1e-5
    pose = jax.jit(jax.vmap(lambda q: jnp.asarray(kinematics.feet_s(robot, q, jnp.zeros_like(q)).x)))
    hot = jax.jit(jax.vmap(lambda q, qd: (jnp.asarray(kinematics.feet_s(robot, q, qd).xd),
                                          jnp.asarray(kinematics.feet_s(robot, q, qd).Jdqd))))
    xd, jdqd = hot(q, qd)
    p_plus, p0, p_minus = pose(q + h * qd), pose(q), pose(q - h * qd)
    np.testing.assert_allclose(xd, (p_plus - p_minus) / (2 * h), rtol=0, atol=1e-8)
    np.testing.assert_allclose(jdqd, (p_plus - 2 * p0 + p_minus) / h**2, rtol=0, atol=2e-4)


def test_step_reach_is_where_the_knee_reaches_its_margin(robot):
    """kinematics.step_reach (docs/compensator.md section 12): an ankle that far ahead of the hip, at the
    hip's height above the ground, bends the knee (kinematics.leg_ik) by exactly the margin; a millimetre
    further needs a straighter knee; for the default robot (legs 0.3 + 0.3 m, hip 0.6 m up, ankle 0.06 m)
    a margin of 0.3 rad leaves 0.246 m."""
    for knee_min in (0.1, 0.3, 0.6):
        d = float(kinematics.step_reach(robot, 0.6, knee_min))
        h = 0.6 + float(robot.p_hip[1]) - float(robot.ankle_height)
        for sign in (1.0, -1.0):
            q = kinematics.leg_ik(robot, jnp.array([sign * d, -h]), 0.0, 0.0)
            assert float(q[1]) == pytest.approx(knee_min, abs=1e-7)
            assert float(kinematics.leg_ik(robot, jnp.array([sign * (d + 1e-3), -h]), 0.0, 0.0)[1]) < knee_min
    assert float(kinematics.step_reach(robot, 0.6, 0.3)) == pytest.approx(0.246, abs=5e-4)
    assert float(kinematics.step_reach(robot, 0.7, 0.3)) == 0.0  # the bent leg does not reach the ground
