"""The ground model against analytic cases: static sinkage, ZMP of a static pose, Coulomb sliding."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxbiped.physics import contact
from jaxbiped.physics import kinematics
from jaxbiped import pipeline
from jaxbiped import params as jparams
import reference


def _straight_stance(cfg, params, lift=0.0):
    """Straight legs, every centre of mass on one vertical line through the ankles: each sole point carries
    the same load, so the sinkage has a closed form."""
    robot = params.robot
    q0 = jnp.zeros(9).at[1].set(robot.l_thigh + robot.l_shank + robot.ankle_height + lift)
    pd = jparams.PDGains(jnp.full(6, 400.0), jnp.full(6, 8.0), jnp.zeros(6))
    return dataclasses.replace(params, pd=pd), pipeline.initial_state(cfg, params, q0)


def test_standing_robot_settles_at_analytic_sinkage():
    cfg = pipeline.Config(pipeline.StepConfig(n_contacts=4, controller="pd"), n_steps=3000, record_every=100)
    params, s0 = _straight_stance(cfg, pipeline.default_params(), lift=0.0)
    sf, out = pipeline.rollout(cfg, params, s0)
    r, g = params.robot, params.ground
    load = float(r.total_mass * r.gravity) / (2 * cfg.step.n_contacts)
    delta = (load / float(g.k_n)) ** (1.0 / float(g.p))
    pts = contact.sole_points(r, sf.q, sf.qd, None, cfg.step.n_contacts)
    np.testing.assert_allclose(-pts.p[..., 1], delta, rtol=1e-3)
    np.testing.assert_allclose(float(jnp.sum(out.fz[-1])), float(r.total_mass * r.gravity), rtol=1e-6)
    assert abs(float(sf.q[1]) - (float(r.l_thigh + r.l_shank + r.ankle_height) - delta)) < 1e-6


def test_zmp_of_a_static_pose_is_the_com_ground_projection():
    """A bent-knee, leaning pose held by stiff joint servos: once at rest, ZMP == CoM x within 1 mm."""
    cfg = pipeline.Config(pipeline.StepConfig(controller="pd"), n_steps=3000, record_every=100)
    params = pipeline.default_params()
    r = params.robot
    q0 = kinematics.standing_pose(r, 0.58, x=0.3, dx_feet=(-0.04, 0.05))
    params = dataclasses.replace(params, pd=jparams.PDGains(jnp.full(6, 400.0), jnp.full(6, 8.0), q0[3:]))
    sf, out = pipeline.rollout(cfg, params, pipeline.initial_state(cfg, params, q0))
    assert float(jnp.abs(sf.qd).max()) < 1e-3  # at rest
    x_com = float(kinematics.com(r, sf.q)[0])
    assert abs(float(out.zmp[-1]) - x_com) < 1e-3
    assert abs(x_com - 0.3) > 1e-3  # the pose is not trivially centred


def test_sliding_robot_decelerates_at_mu_g():
    """Stance on low-friction ground, launched forward at 1 m/s: Coulomb friction decelerates the CoM at mu g."""
    cfg = pipeline.Config(pipeline.StepConfig(controller="pd"), n_steps=400, record_every=1)
    params = pipeline.default_params()
    mu = 0.05  # low enough that the friction moment cannot tip the robot onto its toes
    params = dataclasses.replace(params, ground=dataclasses.replace(params.ground, mu=jnp.array(mu)))
    params, s0 = _straight_stance(cfg, params)
    r, g = params.robot, params.ground
    delta = (float(r.total_mass * r.gravity) / 8 / float(g.k_n)) ** (1 / 1.5)
    q0 = s0.q.at[1].add(-delta)  # start at the static sinkage: no vertical transient
    s0 = pipeline.initial_state(cfg, params, q0, jnp.zeros(9).at[0].set(1.0))
    _, out = pipeline.rollout(cfg, params, s0)
    v_com = jax.vmap(lambda q, qd: jax.jvp(lambda qq: kinematics.com(r, qq), (q,), (qd,))[1])(out.q, out.qd)[:, 0]
    t = np.asarray(out.t)
    sel = (t > 0.05) & (t < 0.35)
    slope = np.polyfit(t[sel], np.asarray(v_com)[sel], 1)[0]
    np.testing.assert_allclose(slope, -mu * float(r.gravity), rtol=0.01)


def test_contact_force_gradient_is_finite_at_zero_penetration():
    ground = jparams.default_ground()
    pts = lambda z: contact.ContactPoints(jnp.stack([jnp.zeros(2), z], -1)[None], jnp.zeros((1, 2, 2)),
                                          jnp.zeros((1, 2, 2, 6)))

    def total_fn(z):
        cf = contact.forces(ground, pts(z), jnp.zeros((1, 2, 2)))
        return jnp.sum(cf.f)

    for z in (jnp.array([0.0, 0.0]), jnp.array([1e-4, -1e-4]), jnp.array([-1e-12, 1e-3])):
        gr = jax.grad(total_fn)(z)
        assert bool(jnp.all(jnp.isfinite(gr)))


def test_flat_ground_option_gives_the_full_models_forces():
    """``StepConfig.terrain`` False takes the ground as flat (h = 0, no shape evaluated): on flat ground its
    forces, anchors and dampers equal the full ground model's, value for value, over penetrating, lifted,
    sticking and sliding points; ``runner.uses_terrain`` says when a batch may use it."""
    from jaxbiped.study import runner
    rng = np.random.default_rng(3)
    g = jparams.default_ground()
    n = 256
    pts = contact.ContactPoints(jnp.asarray(np.stack([rng.uniform(-0.2, 0.2, (n, 2, 4)),
                                                      rng.uniform(-2e-3, 1e-3, (n, 2, 4))], -1)),
                                jnp.asarray(rng.normal(0.0, 0.3, (n, 2, 4, 2))), jnp.zeros((n, 2, 4, 2, 6)))
    anchor = pts.p + jnp.asarray(rng.normal(0.0, 2e-4, (n, 2, 4, 2)))
    full, flat = (jax.jit(jax.vmap(lambda p, v, a, t=t: contact.forces(
        g, contact.ContactPoints(p, v, jnp.zeros((2, 4, 2, 6))), a, terrain=t)))(pts.p, pts.v, anchor)
        for t in (True, False))
    for a, b in zip(full, flat):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert 0.2 < float(jnp.mean(full.active)) < 0.9 and float(jnp.max(full.f_n)) > 10.0
    p = pipeline.default_params()
    assert not runner.uses_terrain(p)
    for field in ("slope", "step_height", "bump_height"):
        shaped = dataclasses.replace(p, ground=dataclasses.replace(p.ground, **{field: jnp.asarray(0.01)}))
        assert runner.uses_terrain(shaped)
    assert runner.step_options(p)["terrain"] is False


def test_ground_profile_slope_step_and_bump():
    g = dataclasses.replace(jparams.default_ground(), slope=jnp.array(0.1), step_height=jnp.array(0.02),
                            step_x=jnp.array(1.0), step_width=jnp.array(0.02), bump_height=jnp.array(0.01),
                            bump_x=jnp.array(2.0), bump_width=jnp.array(0.1))
    h, dh = contact.ground_height(g, jnp.array([0.0, 0.5, 1.5, 2.0, 2.05]))
    t = np.tan(0.1)
    np.testing.assert_allclose(h, [0.0, 0.5 * t, 1.5 * t + 0.02, 2 * t + 0.03, 2.05 * t + 0.02 + 0.005], atol=1e-12)
    x = jnp.linspace(0.9, 2.2, 101)
    np.testing.assert_allclose(jax.vmap(jax.grad(lambda x: contact.ground_height(g, x)[0]))(x),
                               contact.ground_height(g, x)[1], atol=1e-9)


def test_foot_frame_contact_equals_per_point_jacobians():
    """The hot path's sole points, generalized forces, foot wrench and damping matrix through the feet's
    Jacobians (contact.sole_frame_s & co.) equal the per-point Jacobian sums (sum_i J_i^T f_i,
    sum_i J_i^T C_i J_i) at a random pose and velocity, with random forces and damping matrices."""
    from jaxbiped.physics import algebra as alg

    r = pipeline.default_params().robot
    rng = np.random.default_rng(0)
    q = jnp.asarray(kinematics.standing_pose(r, 0.58, x=1.7, dx_feet=(-0.04, 0.05)) + 0.1 * rng.normal(size=9))
    qd = jnp.asarray(rng.normal(size=9))
    legs = kinematics.leg_scalars(r, q, qd)
    feet = kinematics.feet_s(r, q, qd, legs)
    n = 4
    ref = contact.sole_points_s(r, q, qd, legs, n)
    pts, R = contact.sole_frame_s(r, q, legs, feet, n)
    A = lambda x: np.asarray(alg.stack(x, q[0]))  # noqa: E731
    np.testing.assert_allclose(A(pts.p), A(ref.p), rtol=0, atol=1e-12)
    np.testing.assert_allclose(A(pts.v), A(ref.v), rtol=0, atol=1e-12)
    f = [[[jnp.asarray(rng.normal()), jnp.asarray(rng.normal())] for _ in range(n)] for _ in range(2)]
    C = []
    for _ in range(2):
        Cl = []
        for _ in range(n):
            a, b, c = (jnp.asarray(v) for v in rng.normal(size=3))
            Cl.append([[a, b], [b, c]])
        C.append(Cl)
    W = contact.foot_wrench_offsets_s(R, f)
    np.testing.assert_allclose(A(W), A(contact.foot_wrench_s(ref, f, [feet.x[leg][:2] for leg in range(2)])),
                               rtol=0, atol=1e-12)
    np.testing.assert_allclose(A(contact.wrench_generalized_forces_s(feet.J, W)),
                               A(reference.generalized_forces_s(ref, f)), rtol=0, atol=1e-12)
    np.testing.assert_allclose(A(contact.damping_matrix_feet_s(feet.J, R, C)), A(reference.damping_matrix_s(ref, C)),
                               rtol=0, atol=1e-12)
