"""Independent cross-check of the package's kinematics and dynamics against MuJoCo (an optional extra)."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from jaxbiped.params import default_ground
from jaxbiped.params import default_robot
from jaxbiped.physics import contact, dynamics
from jaxbiped.physics import kinematics
from jaxbiped import mjcf  # noqa: E402

N_STATES = 60
N_CONTACTS = 4
RTOL = 1e-9


def pkg(f):
    """jit of a package function (traced under the conftest's float64 / rank-promotion settings)."""
    return jax.jit(f)


def _a(x):
    return jnp.asarray(np.asarray(x, dtype=float))


def perturbed_robot():
    """Every parameter moved off its default, so hard-coded defaults in the export would show."""
    r = default_robot()
    return dataclasses.replace(
        r,
        m_base=_a(8.3),
        I_base=_a(0.137),
        c_base=_a([0.031, 0.074]),
        p_hip=_a([-0.023, -0.061]),
        m_seg=_a([1.13, 0.61, 0.47]),
        I_seg=_a([0.0071, 0.0049, 0.0023]),
        c_seg=_a([[0.013, -0.137], [-0.008, -0.109], [0.027, -0.041]]),
        l_thigh=_a(0.31),
        l_shank=_a(0.265),
        ankle_height=_a(0.072),
        sole_length=_a(0.23),
        ankle_x=_a(0.037),
        joint_damping=_a([0.0] * 6),
        gravity=_a(9.79),
    )


ROBOTS = {"default": default_robot, "perturbed": perturbed_robot}


def random_states(seed, n=N_STATES):
    rng = np.random.default_rng(seed)
    q = np.empty((n, 9))
    q[:, :2] = rng.uniform(-3.0, 3.0, (n, 2))
    q[:, 2:] = rng.uniform(-1.5, 1.5, (n, 7))
    qd = rng.normal(0.0, 2.0, (n, 9))
    return q, qd


def full_mass_matrix(m, d):
    M = np.zeros((m.nv, m.nv))
    try:  # mujoco >= 3.x (recent): mj_fullM(m, d, dst)
        mujoco.mj_fullM(m, d, M)
    except TypeError:  # older: mj_fullM(m, dst, qM)
        mujoco.mj_fullM(m, M, d.qM)
    return M


def no_contact_model(robot, **kw):
    m = mjcf.load_model(robot, n_contacts=N_CONTACTS, **kw)
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    return m


def rel_err(a, b):
    return np.max(np.abs(a - b)) / np.max(np.abs(b))


@pytest.fixture(scope="module", params=list(ROBOTS))
def robot(request):
    return ROBOTS[request.param]()


@pytest.fixture(scope="module")
def package_fns():
    return (
        pkg(jax.vmap(dynamics.mass_matrix, (None, 0))),
        pkg(jax.vmap(dynamics.bias_forces, (None, 0, 0))),
        pkg(jax.vmap(lambda r, q, qd, Q: dynamics.forward_dynamics(r, q, qd, Q), (None, 0, 0, 0))),
    )


def test_mass_matrix_and_bias_match_mujoco(robot, package_fns):
    mass_matrix, bias_forces, _ = package_fns
    m = no_contact_model(robot)
    d = mujoco.MjData(m)
    qs, qds = random_states(0)
    Ms = np.asarray(mass_matrix(robot, jnp.asarray(qs)))
    bs = np.asarray(bias_forces(robot, jnp.asarray(qs), jnp.asarray(qds)))
    err_M, err_b = [], []
    for q, qd, M, b in zip(qs, qds, Ms, bs):
        d.qpos[:], d.qvel[:] = q, qd
        mujoco.mj_forward(m, d)
        assert d.ncon == 0
        err_M.append(rel_err(M, full_mass_matrix(m, d)))
        err_b.append(rel_err(b, d.qfrc_bias))
    print(f"max rel err M {max(err_M):.2e}, b {max(err_b):.2e}")
    assert max(err_M) <= RTOL, err_M
    assert max(err_b) <= RTOL, err_b


def test_forward_dynamics_matches_mujoco(robot, package_fns):
    """qacc under a random generalized force (MuJoCo's qacc from mj_forward has no implicit damping term)."""
    _, _, fd = package_fns
    m = no_contact_model(robot)
    d = mujoco.MjData(m)
    qs, qds = random_states(1, n=20)
    Qs = np.random.default_rng(2).normal(0.0, 20.0, qs.shape)
    qdds = np.asarray(fd(robot, jnp.asarray(qs), jnp.asarray(qds), jnp.asarray(Qs)))
    for q, qd, Q, qdd in zip(qs, qds, Qs, qdds):
        d.qpos[:], d.qvel[:], d.qfrc_applied[:] = q, qd, Q
        mujoco.mj_forward(m, d)
        assert rel_err(qdd, d.qacc) <= RTOL


def test_joint_damping_exported():
    r = dataclasses.replace(default_robot(), joint_damping=jnp.asarray([0.5, 0.4, 0.3, 0.6, 0.7, 0.2]))
    m = no_contact_model(r)
    np.testing.assert_array_equal(m.dof_damping, np.concatenate([np.zeros(3), np.asarray(r.joint_damping)]))
    d = mujoco.MjData(m)
    d.qvel[:] = np.arange(1.0, 10.0)
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.qfrc_passive, -m.dof_damping * d.qvel, rtol=0, atol=1e-14)


def test_total_mass_and_com(robot):
    m = no_contact_model(robot)
    assert np.sum(m.body_mass) == pytest.approx(float(robot.total_mass), rel=1e-14)
    assert m.body_subtreemass[0] == pytest.approx(float(robot.total_mass), rel=1e-14)
    d = mujoco.MjData(m)
    qs = random_states(3, n=10)[0]
    coms = np.asarray(pkg(jax.vmap(kinematics.com, (None, 0)))(robot, jnp.asarray(qs)))
    for q, c in zip(qs, coms):
        d.qpos[:] = q
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(d.subtree_com[1][[0, 2]], c, rtol=0, atol=1e-12)


def test_coordinates_and_sole_points(robot):
    m = no_contact_model(robot)
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(m.njnt)]
    assert tuple(names) == mjcf.JOINT_NAMES
    assert m.nq == m.nv == 9
    np.testing.assert_array_equal(m.jnt_qposadr, np.arange(9))
    np.testing.assert_array_equal(m.jnt_dofadr, np.arange(9))
    assert not np.any(m.jnt_limited)
    np.testing.assert_array_equal(m.dof_armature, np.zeros(9))

    sole_local = kinematics.sole_points_local(robot, N_CONTACTS)
    gid = np.array(
        [[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"sole_{s}_{k}") for k in range(N_CONTACTS)]
         for s in mjcf.LEG_NAMES]
    )
    assert np.all(gid >= 0)
    radius = m.geom_size[gid[0, 0], 0]

    @pkg
    @jax.vmap
    def soles(q):
        kin = kinematics.legs(robot, q)
        return kinematics.segment_points(kin, 2, sole_local), kin.phi[:, 3]

    d = mujoco.MjData(m)
    qs = random_states(4, n=20)[0]
    p_rels, phis = (np.asarray(a) for a in soles(jnp.asarray(qs)))
    for q, p_rel, phi in zip(qs, p_rels, phis):
        d.qpos[:] = q
        mujoco.mj_forward(m, d)
        p = p_rel + q[None, None, :2]  # (2, n, 2)
        centre = d.geom_xpos[gid]  # (2, n, 3)
        np.testing.assert_allclose(centre[..., 1], 0.0, rtol=0, atol=1e-15)
        # centre = sole point + R(phi_foot) (0, radius)
        offset = np.stack([np.sin(phi) * radius, np.cos(phi) * radius], axis=-1)[:, None, :]
        np.testing.assert_allclose(centre[..., [0, 2]] - offset, p, rtol=0, atol=1e-12)


def test_hot_path_sole_points_match_mujoco_contact_spheres(robot):
    """The step's own sole points (``contact.sole_frame_s``, from the feet's frames, as ``contact.measure``
    computes them every step) against the centres of MuJoCo's contact spheres on the exported model."""
    m = no_contact_model(robot)
    gid = np.array([[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"sole_{s}_{k}") for k in range(N_CONTACTS)]
                    for s in mjcf.LEG_NAMES])
    radius = m.geom_size[gid[0, 0], 0]

    @pkg
    @jax.vmap
    def hot(q, qd):
        legs = kinematics.leg_scalars(robot, q, qd)
        feet = kinematics.feet_s(robot, q, qd, legs)
        pts, _ = contact.sole_frame_s(robot, q, legs, feet, N_CONTACTS)
        return jnp.asarray(pts.p), jnp.asarray(pts.v), legs[0]["phi"][3], legs[1]["phi"][3]

    d = mujoco.MjData(m)
    qs, qds = random_states(5, n=20)
    p_all, v_all, phi_l, phi_r = (np.asarray(a) for a in hot(jnp.asarray(qs), jnp.asarray(qds)))
    for q, qd, p, v, phis in zip(qs, qds, p_all, v_all, np.stack([phi_l, phi_r], 1)):
        d.qpos[:], d.qvel[:] = q, qd
        mujoco.mj_forward(m, d)
        offset = np.stack([np.sin(phis) * radius, np.cos(phis) * radius], axis=-1)[:, None, :]
        centre = d.geom_xpos[gid][..., [0, 2]]
        np.testing.assert_allclose(centre - offset, p, rtol=0, atol=1e-12)
        # velocities: MuJoCo's velocity of each sphere centre minus omega x (its offset from the sole point)
        for leg in range(2):
            for k in range(N_CONTACTS):
                vel = np.zeros(6)
                mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_GEOM, gid[leg, k], vel, 0)
                om = vel[1]  # angular velocity about +y in W
                rx, rz = offset[leg, 0]
                # v_centre = v_point + omega_y x (rx, rz) in the x-z plane: (om * rz, -om * rx)
                np.testing.assert_allclose(vel[[3, 5]] - [om * rz, -om * rx], v[leg, k], rtol=0, atol=1e-10)


def test_only_soles_collide_with_floor():
    r = default_robot()
    m = mjcf.load_model(r, ground=default_ground(), n_contacts=N_CONTACTS)
    floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    assert m.geom_friction[floor, 0] == pytest.approx(float(default_ground().mu))
    d = mujoco.MjData(m)
    # Straight legs with the soles 0.5 mm deep, then a crumpled pose with every segment through the floor.
    z_stand = float(r.l_thigh + r.l_shank + r.ankle_height) - 0.0005
    for q in (np.array([0.0, z_stand] + [0.0] * 7), np.array([0.0, 0.05, 0.3, 1.2, 1.4, -0.9, -1.0, 1.5, 1.2])):
        d.qpos[:] = q
        mujoco.mj_forward(m, d)
        assert d.ncon > 0
        for c in d.contact[: d.ncon]:
            pair = {int(c.geom1), int(c.geom2)}
            assert floor in pair
            other = (pair - {floor}).pop()
            assert mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, other).startswith("sole_")


@pytest.mark.parametrize("kind", ["motor", "position"])
def test_actuators(kind):
    r = default_robot()
    m = mjcf.load_model(r, actuators=kind, kp=150.0, kv=5.0)
    assert m.nu == 6
    np.testing.assert_array_equal(m.actuator_trnid[:, 0], np.arange(3, 9))
    d = mujoco.MjData(m)
    mujoco.mj_step(m, d)
    lim = np.asarray(r.torque_limit)
    if kind == "motor":
        np.testing.assert_array_equal(m.actuator_ctrlrange, np.stack([-lim, lim], axis=1))
        np.testing.assert_array_equal(m.actuator_gear[:, 0], np.ones(6))
    else:
        np.testing.assert_array_equal(m.actuator_gainprm[:, 0], np.full(6, 150.0))
        np.testing.assert_array_equal(m.actuator_biasprm[:, 1:3], np.tile([-150.0, -5.0], (6, 1)))
        np.testing.assert_array_equal(m.actuator_forcerange, np.stack([-lim, lim], axis=1))


def test_options():
    m = mjcf.load_model(default_robot(), dt=0.002)
    assert m.opt.timestep == 0.002
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    np.testing.assert_array_equal(m.opt.gravity, [0.0, 0.0, -9.81])
    with pytest.raises(ValueError):
        mjcf.to_mjcf(default_robot(), actuators="velocity")
