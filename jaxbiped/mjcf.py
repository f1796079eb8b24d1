"""Export of the planar biped as a MuJoCo MJCF model: an independent cross-check and a benchmark baseline.

MuJoCo is an optional extra (``pip install jaxbiped[test]``): nothing in the simulator needs it, this module only
imports it inside :func:`load_model`. The exported model is used to

* cross-check ``jaxbiped.dynamics.mass_matrix`` / ``bias_forces`` and ``jaxbiped.kinematics`` against MuJoCo's
  own multibody algorithms (``tests/physics/test_mujoco.py``), and
* benchmark MuJoCo's rollout (with its own contact model and, with ``actuators="position"``, its own PD servos).

Units are SI throughout, as in ``jaxbiped.params``: m, kg, kg m^2, s, rad, N, N m, N m s/rad.

The model has exactly the coordinates of ``jaxbiped.params``: ``qpos == q`` and ``qvel == qd``, joints in the order
x (slide, axis 1 0 0), z (slide, axis 0 0 1), pitch (hinge, axis 0 1 0), all three on the base body at its origin,
then hip, knee, ankle of the left leg and of the right leg (hinges about +y; MuJoCo's hinge sign is the package's
sign). The planar vectors (x, z) of the package become (x, 0, z). Every body has an explicit ``inertial`` (the
compiler does not derive inertia from geoms); its diaginertia is (I, I, I) with the pitch inertia I as the y
entry (x and z are irrelevant in the plane). Joints have no limits, no armature, and the damping of
``robot.joint_damping``; MuJoCo's Euler integrator treats joint damping implicitly, like the package.

Collision: only the sole contact spheres (``n_contacts`` per foot, radius ``contact_radius``, their bottoms at
``jaxbiped.kinematics.sole_points_local``) collide, and only with the floor plane (contype/conaffinity bits:
spheres 1/2, floor 2/1). The segment geoms are visual only (contype = conaffinity = 0, massless).
Of a ``Ground`` only ``mu`` (friction) and ``slope`` (a tilted plane through the world origin) are exported;
MuJoCo uses its own soft-contact model (default solref/solimp), and steps and bumps are not exported.
"""
from __future__ import annotations

import numpy as np

from jaxbiped.physics import kinematics
from jaxbiped.params import Ground, Robot

LEG_NAMES = ("L", "R")
JOINT_NAMES = ("x", "z", "pitch") + tuple(f"{j}_{s}" for s in LEG_NAMES for j in ("hip", "knee", "ankle"))
CONTACT_RADIUS = 1e-3


def _num(x) -> str:
    """Shortest round-tripping decimal of a float (repr precision)."""
    v = float(x)
    if not np.isfinite(v):
        raise ValueError(f"non-finite value {v!r} in the robot model")
    return repr(v)


def _vec(*xs) -> str:
    return " ".join(_num(x) for x in xs)


def _per_joint(v, name):
    a = np.broadcast_to(np.asarray(v, dtype=float), (6,))
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite")
    return a


def to_mjcf(
    robot: Robot,
    ground: Ground | None = None,
    n_contacts: int = 4,
    dt: float = 0.001,
    actuators: str = "motor",
    kp=200.0,
    kv=10.0,
    contact_radius: float = CONTACT_RADIUS,
    model_name: str = "jaxbiped",
    solref=None,
) -> str:
    """The robot as an MJCF string (see the module docstring for the conventions).

    robot, ground: the package's pytrees (leaves are read with ``float``; build them in float64 for a
      cross-check at round-off level). ground None: friction mu = 1, flat floor.
    n_contacts: contact spheres per foot, heel to toe (>= 2), as ``kinematics.sole_points_local``.
    dt: ``<option timestep>`` [s], integrator Euler.
    actuators: "motor": one torque motor per leg joint (gear 1, ctrl = torque [N m], ctrlrange
      +-robot.torque_limit); "position": MuJoCo position servos on the 6 leg joints, force = kp (ctrl - q)
      - kv qd, clamped to +-robot.torque_limit (forcerange); ctrl = target angle [rad], unbounded.
    kp [N m/rad], kv [N m s/rad]: servo gains, scalar or one per leg joint (ignored for "motor").
    contact_radius: sphere radius [m]; each centre sits ``contact_radius`` above its sole point (foot frame).
    solref: None (MuJoCo's default, timeconst 0.02 s, dampratio 1) or (timeconst [s], dampratio) of the sole
      and floor geoms' contact.
    """
    if actuators not in ("motor", "position"):
        raise ValueError(f"actuators must be 'motor' or 'position', got {actuators!r}")
    n_contacts = int(n_contacts)
    if n_contacts < 2:
        raise ValueError("n_contacts must be >= 2")
    r_c = float(contact_radius)
    if not r_c > 0:
        raise ValueError("contact_radius must be positive")

    m_base, I_base = float(robot.m_base), float(robot.I_base)
    c_base = np.asarray(robot.c_base, dtype=float)
    p_hip = np.asarray(robot.p_hip, dtype=float)
    m_seg = np.asarray(robot.m_seg, dtype=float)
    I_seg = np.asarray(robot.I_seg, dtype=float)
    c_seg = np.asarray(robot.c_seg, dtype=float)
    l_thigh, l_shank = float(robot.l_thigh), float(robot.l_shank)
    h_ankle, l_sole, ankle_x = float(robot.ankle_height), float(robot.sole_length), float(robot.ankle_x)
    damping = _per_joint(robot.joint_damping, "joint_damping")
    tau_max = _per_joint(robot.torque_limit, "torque_limit")
    g = float(robot.gravity)
    soles = np.asarray(kinematics.sole_points_local(robot, n_contacts), dtype=float)  # (n, 2)
    mu = 1.0 if ground is None else float(ground.mu)
    if solref is not None:
        tc, dr = (float(x) for x in solref)
        if not (tc > 0 and dr > 0):
            raise ValueError("solref timeconst and dampratio must be positive")
    sr = "" if solref is None else f' solref="{_vec(tc, dr)}"'

    slope = 0.0 if ground is None else float(ground.slope)

    # Visual sizes (do not affect dynamics).
    w_seg = 0.025
    base_half = (0.1, 0.08, 0.1)

    out = []
    w = out.append
    w(f'<mujoco model="{model_name}">')
    w('  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>')
    w(f'  <option timestep="{_num(dt)}" integrator="Euler" gravity="0 0 {_num(-g)}"/>')
    w('  <visual><global offwidth="1280" offheight="720"/></visual>')
    w("  <asset>")
    w('    <texture name="grid" type="2d" builtin="checker" rgb1="0.2 0.3 0.4" rgb2="0.3 0.4 0.5"'
      ' width="256" height="256"/>')
    w('    <material name="grid" texture="grid" texrepeat="1 1" texuniform="true"/>')
    w("  </asset>")
    w("  <default>")
    w('    <joint armature="0" damping="0" limited="false" stiffness="0" frictionloss="0"/>')
    w('    <default class="visual">')
    w('      <geom contype="0" conaffinity="0" group="1" mass="0" density="0"/>')
    w("    </default>")
    w('    <default class="contact">')
    w(f'      <geom type="sphere" size="{_num(r_c)}" contype="1" conaffinity="2" condim="3" group="3"'
      f' mass="0" density="0" friction="{_vec(mu, 0.005, 0.0001)}"{sr} rgba="1 0.2 0.2 1"/>')
    w("    </default>")
    w("  </default>")
    w("  <worldbody>")
    w('    <light name="sun" pos="0 -2 4" dir="0 0.5 -1" directional="true"/>')
    # A slope s (uphill in +x): the plane's +x axis turned toward +z, i.e. rotated by -s about +y.
    w(f'    <geom name="floor" type="plane" size="0 0 0.05" material="grid" contype="2" conaffinity="1"'
      f' condim="3" friction="{_vec(mu, 0.005, 0.0001)}"{sr}'
      f' quat="{_vec(np.cos(-slope / 2), 0.0, np.sin(-slope / 2), 0.0)}"/>')
    w('    <body name="base" pos="0 0 0">')
    w('      <camera name="track" mode="trackcom" pos="0 -2.5 0.3" xyaxes="1 0 0 0 0 1"/>')
    w('      <joint name="x" type="slide" pos="0 0 0" axis="1 0 0"/>')
    w('      <joint name="z" type="slide" pos="0 0 0" axis="0 0 1"/>')
    w('      <joint name="pitch" type="hinge" pos="0 0 0" axis="0 1 0"/>')
    w(f'      <inertial pos="{_vec(c_base[0], 0.0, c_base[1])}" mass="{_num(m_base)}"'
      f' diaginertia="{_vec(I_base, I_base, I_base)}"/>')
    w(f'      <geom name="base_vis" class="visual" type="box" size="{_vec(*base_half)}"'
      f' pos="{_vec(c_base[0], 0.0, c_base[1])}" rgba="0.5 0.5 0.7 1"/>')
    for leg, s in enumerate(LEG_NAMES):
        y_vis = (0.1 if leg == 0 else -0.1)  # visual offset only: geoms do not affect dynamics
        rgba = "0.8 0.6 0.3 1" if leg == 0 else "0.3 0.6 0.8 1"
        jd = damping[3 * leg: 3 * leg + 3]
        ind = "      "
        # thigh
        w(f'{ind}<body name="thigh_{s}" pos="{_vec(p_hip[0], 0.0, p_hip[1])}">')
        w(f'{ind}  <joint name="hip_{s}" type="hinge" pos="0 0 0" axis="0 1 0" damping="{_num(jd[0])}"/>')
        w(f'{ind}  <inertial pos="{_vec(c_seg[0, 0], 0.0, c_seg[0, 1])}" mass="{_num(m_seg[0])}"'
          f' diaginertia="{_vec(I_seg[0], I_seg[0], I_seg[0])}"/>')
        w(f'{ind}  <geom name="thigh_{s}_vis" class="visual" type="capsule" size="{_num(w_seg)}"'
          f' fromto="{_vec(0.0, y_vis, 0.0, 0.0, y_vis, -l_thigh)}" rgba="{rgba}"/>')
        # shank
        w(f'{ind}  <body name="shank_{s}" pos="{_vec(0.0, 0.0, -l_thigh)}">')
        w(f'{ind}    <joint name="knee_{s}" type="hinge" pos="0 0 0" axis="0 1 0" damping="{_num(jd[1])}"/>')
        w(f'{ind}    <inertial pos="{_vec(c_seg[1, 0], 0.0, c_seg[1, 1])}" mass="{_num(m_seg[1])}"'
          f' diaginertia="{_vec(I_seg[1], I_seg[1], I_seg[1])}"/>')
        w(f'{ind}    <geom name="shank_{s}_vis" class="visual" type="capsule" size="{_num(0.8 * w_seg)}"'
          f' fromto="{_vec(0.0, y_vis, 0.0, 0.0, y_vis, -l_shank)}" rgba="{rgba}"/>')
        # foot
        w(f'{ind}    <body name="foot_{s}" pos="{_vec(0.0, 0.0, -l_shank)}">')
        w(f'{ind}      <joint name="ankle_{s}" type="hinge" pos="0 0 0" axis="0 1 0"'
          f' damping="{_num(jd[2])}"/>')
        w(f'{ind}      <inertial pos="{_vec(c_seg[2, 0], 0.0, c_seg[2, 1])}" mass="{_num(m_seg[2])}"'
          f' diaginertia="{_vec(I_seg[2], I_seg[2], I_seg[2])}"/>')
        half_h = 0.5 * h_ankle if h_ankle > 0 else 0.01
        w(f'{ind}      <geom name="foot_{s}_vis" class="visual" type="box"'
          f' size="{_vec(max(0.5 * l_sole, 0.01), 0.04, max(half_h, 0.005))}"'
          f' pos="{_vec(-ankle_x, y_vis, -0.5 * h_ankle)}" rgba="{rgba}"/>')
        for k, (sx, sz) in enumerate(soles):
            w(f'{ind}      <geom name="sole_{s}_{k}" class="contact" pos="{_vec(sx, 0.0, sz + r_c)}"/>')
        w(f"{ind}    </body>")
        w(f"{ind}  </body>")
        w(f"{ind}</body>")
    w("    </body>")
    w("  </worldbody>")
    w('  <contact><exclude body1="foot_L" body2="foot_R"/></contact>')
    w("  <actuator>")
    leg_joints = JOINT_NAMES[3:]
    if actuators == "motor":
        for j, lim in zip(leg_joints, tau_max):
            w(f'    <motor name="{j}" joint="{j}" gear="1" ctrllimited="true" ctrlrange="{_vec(-lim, lim)}"/>')
    else:
        kp_a, kv_a = _per_joint(kp, "kp"), _per_joint(kv, "kv")
        for j, lim, p, d in zip(leg_joints, tau_max, kp_a, kv_a):
            w(f'    <position name="{j}" joint="{j}" kp="{_num(p)}" kv="{_num(d)}" ctrllimited="false"'
              f' forcelimited="true" forcerange="{_vec(-lim, lim)}"/>')
    w("  </actuator>")
    w("</mujoco>")
    return "\n".join(out) + "\n"


def load_model(robot: Robot, **kw):
    """``mujoco.MjModel`` of :func:`to_mjcf` ``(robot, **kw)``. Needs the optional ``mujoco`` package."""
    import mujoco  # optional dependency, imported lazily

    return mujoco.MjModel.from_xml_string(to_mjcf(robot, **kw))
