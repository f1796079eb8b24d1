"""The impedance controller realizes its commands exactly for the model (float64)."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbiped.physics import wrench, controller
from jaxbiped.physics import dynamics
from jaxbiped.physics import kinematics
from jaxbiped import metrics, pipeline
from jaxbiped import params as jparams
import reference


def _state(seed):
    rng = np.random.default_rng(seed)
    robot = jparams.default_robot()
    q = kinematics.standing_pose(robot, 0.58, x=0.1, dx_feet=(-0.06, 0.05))
    q = q + jnp.array(rng.normal(0, 0.05, 9))
    qd = jnp.array(rng.normal(0, 0.3, 9))
    return robot, q, qd, rng


def _full_wrench_force(robot, q, qd, h):
    """Generalized force (9,) of foot wrenches h (2, 3) at the foot reference points."""
    feet = kinematics.feet(robot, q, qd)
    return sum(reference.leg_jacobian_to_full(feet.J[l], l).T @ h[l] for l in (0, 1))


@pytest.mark.parametrize("support", [0.0, 1.0])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_support_leg_realizes_commanded_base_acceleration(support, seed):
    """With the support foot on the ground (it receives the wrench the controller requires and stays still),
    forward dynamics returns the commanded base acceleration and the commanded swing-foot acceleration."""
    robot, q, qd, rng = _state(seed)
    imp = jparams.default_impedance()
    h_meas = jnp.array(rng.normal(0, 10, (2, 3))).at[:, 1].add(40.0)
    base_ref = (q[:3] + jnp.array(rng.normal(0, 0.01, 3)), jnp.array(rng.normal(0, 0.1, 3)), jnp.array(rng.normal(0, 1, 3)))
    foot_ref = tuple(jnp.array(rng.normal(0, s, (2, 3))) for s in (0.3, 0.3, 1.0))
    tau, a0, sup = controller.impedance_control(robot, imp, q, qd, jnp.array(support), h_meas, base_ref, foot_ref,
                                           jnp.array(0.0))
    c = int(support)
    u = 1 - c
    feet = kinematics.feet(robot, q, qd)
    # the support foot is commanded to damp its own velocity (it is on the ground): xdd_c = -D xd_c
    xdd_c = -imp.foot_damping * feet.xd[c]
    qdd_c = reference.solve3(feet.J[c][:, 3:], xdd_c - feet.J[c][:, :3] @ a0 - feet.Jdqd[c])
    h = jnp.zeros((2, 3)).at[u].set(h_meas[u])

    # Independently of the controller: find the support wrench for which the support foot moves as commanded.
    def foot_acc(hc):
        hh = h.at[c].set(hc)
        Q = jnp.zeros(9).at[3:].set(tau) + _full_wrench_force(robot, q, qd, hh)
        qdd = dynamics.forward_dynamics(robot, q, qd, Q)
        Jc = reference.leg_jacobian_to_full(feet.J[c], c)
        return Jc @ qdd + feet.Jdqd[c] - xdd_c, qdd

    A = jax.jacfwd(lambda hc: foot_acc(hc)[0])(jnp.zeros(3))
    hc_true = jnp.linalg.solve(A, -foot_acc(jnp.zeros(3))[0])
    _, qdd = foot_acc(hc_true)
    np.testing.assert_allclose(qdd[:3], a0, atol=1e-9)
    np.testing.assert_allclose(qdd[jparams.LEG_SLICES[c]], qdd_c, atol=1e-9)
    # that wrench is the one the controller asks for, and it lies in the contact wrench cone
    np.testing.assert_allclose(hc_true, sup.h_req, atol=1e-8)
    rows = controller.sole_cone(imp, robot)
    assert float(wrench.violation(list(sup.h_req), rows)) <= 1e-7
    if float(wrench.violation(list(sup.h_free), rows)) <= 0.0:  # feasible: the base keeps its command
        np.testing.assert_allclose(sup.h_req, sup.h_free, atol=1e-9)
    # the swing foot accelerates as its impedance law says (Eq. (4)); in the air here (h_u passed as measured)
    x_u, xd_u = feet.x[u], feet.xd[u]
    e, ed = x_u - foot_ref[0][u], xd_u - foot_ref[1][u]
    pressed = jnp.clip(h_meas[u][1] / imp.f_pressed, 0.0, 1.0)
    f0 = pressed * jnp.array([0.0, 0.0 + imp.Ku[1] * jnp.maximum(-e[1], 0.0), 0.0])
    xdd_u = foot_ref[2][u] + (h_meas[u] - f0 - imp.Bu * ed - imp.Ku * e) / imp.Mu
    Ju = reference.leg_jacobian_to_full(feet.J[u], u)
    np.testing.assert_allclose(Ju @ qdd + feet.Jdqd[u], xdd_u, atol=1e-8)


@pytest.mark.parametrize("support", [0.0, 1.0])
def test_eq7_with_measured_wrench_is_exact(support):
    """The paper's Eq. (7) literally: given the measured h, forward dynamics returns a0 = a0_des."""
    robot, q, qd, rng = _state(5)
    part = reference.partition(robot, q, qd, support)
    a0 = jnp.array(rng.normal(0, 1, 3))
    qdd_u = jnp.array(rng.normal(0, 1, 3))
    h = jnp.array(rng.normal(0, 10, (2, 3)))
    c, u = int(support), 1 - int(support)
    tau_u = part.H_u @ qdd_u + part.G_u @ a0 + part.D_u @ h[u] + part.n_u
    tau_c = reference.support_torque_measured(part, a0, qdd_u, h[c], h[u])
    tau = jnp.zeros(6).at[3 * c:3 * c + 3].set(tau_c).at[3 * u:3 * u + 3].set(tau_u)
    Q = jnp.zeros(9).at[3:].set(tau) + _full_wrench_force(robot, q, qd, h)
    qdd = dynamics.forward_dynamics(robot, q, qd, Q)
    np.testing.assert_allclose(qdd[:3], a0, atol=1e-10)
    np.testing.assert_allclose(qdd[jparams.LEG_SLICES[u]], qdd_u, atol=1e-10)


@pytest.mark.parametrize("support", [0.0, 1.0])
@pytest.mark.parametrize("seed", [0, 3])
def test_both_feet_held_realize_their_shares(support, seed):
    """Both feet held (the walk's double support): given the two wrenches the controller asks for, forward
    dynamics returns its (given-way) base acceleration and both feet move as commanded (their velocities
    damped out). Each wrench lies in its sole's cone, the foot's share of the forces lies in the bounds, and
    together they are the pair's projected wrench (the rigid-foot law's own where that was feasible)."""
    robot, q, qd, rng = _state(seed)
    imp = jparams.default_impedance()
    h_meas = jnp.array(rng.normal(0, 10, (2, 3))).at[:, 1].add(60.0)
    base_ref = (q[:3] + jnp.array(rng.normal(0, 0.01, 3)), jnp.array(rng.normal(0, 0.1, 3)), jnp.array(rng.normal(0, 1, 3)))
    foot_ref = tuple(jnp.array(rng.normal(0, s, (2, 3))) for s in (0.3, 0.3, 1.0))
    lo, hi = 0.3, 0.9
    tau, a0, sup = controller.impedance_control(robot, imp, q, qd, jnp.array(support), h_meas, base_ref, foot_ref,
                                                jnp.array(0.0), both=jnp.array(True), bounds=(lo, hi, 0.5))
    c = int(support)
    u = 1 - c
    feet = kinematics.feet(robot, q, qd)
    h = jnp.zeros((2, 3)).at[c].set(sup.h_req).at[u].set(sup.h_u_req)
    Q = jnp.zeros(9).at[3:].set(tau) + _full_wrench_force(robot, q, qd, h)
    qdd = dynamics.forward_dynamics(robot, q, qd, Q)
    np.testing.assert_allclose(qdd[:3], a0, atol=1e-9)
    for leg in (c, u):
        J = reference.leg_jacobian_to_full(feet.J[leg], leg)
        np.testing.assert_allclose(J @ qdd + feet.Jdqd[leg], -imp.foot_damping * feet.xd[leg], atol=1e-8)
    rows = controller.sole_cone(imp, robot)
    for w in (sup.h_req, sup.h_u_req):
        assert float(wrench.violation(list(w), rows)) <= 1e-7
    share = float(sup.h_u_req[1] / (sup.h_u_req[1] + sup.h_req[1]))
    assert lo - 1e-9 <= share <= hi + 1e-9
    # the two wrenches add up to the pair's wrench about the support foot's reference point
    r = feet.x[u][:2] - feet.x[c][:2]
    total = np.asarray(sup.h_req) + np.asarray(wrench.transport(list(sup.h_u_req), list(r)))
    _, l_heel, l_toe, f_min = controller.sole_limits(imp, robot)
    pair = wrench.pair_cone_rows(imp.mu_c, l_heel, l_toe, f_min, r[0], lo, hi, r[1], 0.5)
    assert float(wrench.violation(list(total), pair)) <= 1e-7
    # the projection moves the rigid-foot law's wrench only if it has to: a feasible one is kept exactly with
    # no active cone constraint, an infeasible one is moved onto at least one
    if float(wrench.violation(list(sup.h_free), pair)) <= 0.0:
        np.testing.assert_allclose(total, sup.h_free, atol=1e-8)
        assert int(sup.active) == 0
    else:
        assert int(sup.active) >= 1


@pytest.mark.parametrize("support", [0.0, 1.0])
def test_whole_body_zmp_sensitivity(support):
    """Support.dh_dz is the change of the rigid-foot law's support wrench (F_z, M_y) per unit base vertical
    acceleration (a central difference of the command), and the compensator's whole-body lever has the sign of
    the support foot's ZMP sensitivity d(-M_y / F_z) / d zdd_0 (docs/compensator.md section 2)."""
    from jaxbiped.physics.compensator import whole_body_lever

    robot, q, qd, rng = _state(4)
    imp = jparams.default_impedance()
    h_meas = jnp.array(rng.normal(0, 10, (2, 3))).at[:, 1].add(40.0)
    foot_ref = tuple(jnp.array(rng.normal(0, s, (2, 3))) for s in (0.3, 0.3, 1.0))

    def h_free(a_z):
        base_ref = (q[:3], qd[:3], jnp.array([0.0, a_z, 0.0]))
        return controller.impedance_control(robot, imp, q, qd, jnp.array(support), h_meas, base_ref, foot_ref,
                                            jnp.array(0.0))[2]

    sup = h_free(0.0)
    eps = 1e-3
    fd = (np.asarray(h_free(eps).h_free) - np.asarray(h_free(-eps).h_free)) / (2 * eps)
    np.testing.assert_allclose(np.asarray(sup.dh_dz), fd[1:], rtol=1e-6, atol=1e-8)
    Fz, My = float(sup.h_free[1]), float(sup.h_free[2])
    zmp = lambda h: -h[2] / h[1]  # noqa: E731  (the foot's ZMP from its reference point on the sole)
    dzmp = (zmp(np.asarray(h_free(eps).h_free)) - zmp(np.asarray(h_free(-eps).h_free))) / (2 * eps)
    lever = float(whole_body_lever(sup.dh_dz, Fz, My))
    assert abs(dzmp) > 1e-5 and np.sign(lever) == np.sign(dzmp)
    assert lever / Fz ** 2 == pytest.approx(dzmp, rel=1e-5)


def test_standing_robot_holds_a_push_with_both_feet():
    """Both feet held in the standing hold too (imp.hold_both = 2, docs/controller.md section 11): at rest the
    feet share the weight by the lever rule about the centre of mass, and a 0.2 s push of 50 N from behind,
    which the front foot's fixed pressing force of the walk-only law (hold_both = 1) cannot hold (the rear
    foot's centre of pressure reaches its toe and the robot falls), is absorbed, the load moving onto the
    front foot (the rear foot down to about f_min). The fall is ``metrics.fall_test`` on the recorded steps."""
    p0 = pipeline.default_params()
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    p0 = dataclasses.replace(p0, gait=dataclasses.replace(p0.gait, t_hold=f32(3.0)),
                             push=dataclasses.replace(p0.push, force=f32(50.0), start=f32(0.3), duration=f32(0.2)))
    cfg = pipeline.Config(n_steps=1400, record_every=10)

    def run(law):
        p = dataclasses.replace(p0, imp=dataclasses.replace(p0.imp, hold_both=law))
        rec = pipeline.rollout(cfg, p, pipeline.initial_state(cfg, p))[1]
        return rec, jax.vmap(lambda o: metrics.fall_test(p, o)[0])(rec)

    rec, fell = jax.jit(jax.vmap(run))(f32([2.0, 1.0]))
    assert not np.any(fell[0]) and np.any(fell[1])
    weight = float(p0.robot.total_mass * p0.robot.gravity)
    x_com = float(kinematics.com(p0.robot, rec.q[0, 20])[0])
    S = float(p0.gait.S)
    np.testing.assert_allclose(rec.fz[0, 20], [weight * -x_com / S, weight * (x_com + S) / S], atol=0.03 * weight)
    during = slice(35, 50)  # 0.35-0.5 s
    assert np.all(rec.fz[0, during, 1] > 0.85 * weight) and np.all(rec.fz[0, during, 0] < 1.5 * float(p0.imp.f_min))
    assert np.all(np.asarray(rec.cmd.both[0]) == 1.0)
    assert abs(float(rec.qd[0, -1, 0])) < 0.05  # the base at rest again (the walk-only law fell at 0.85 s)
