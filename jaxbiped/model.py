"""The robot and ground models: physical parameters as pytrees of arrays.

Conventions (the one place they are written down)
-------------------------------------------------
World frame W: x forward, z up, the robot moves in the x-z plane. Every angle is a rotation about +y
(right-hand rule, as MuJoCo's hinge with axis (0, 1, 0)): a positive angle turns +x toward -z. The planar
rotation of a body-frame vector r = (r_x, r_z) by angle phi is

    R(phi) r = (cos(phi) r_x + sin(phi) r_z,  -sin(phi) r_x + cos(phi) r_z).

So a positive hip angle swings the leg backward, a positive knee angle is knee flexion (shank backward), and
a positive base pitch tips the base's nose down.

Generalized coordinates (9), in this order everywhere in the package::

    q = [x, z, pitch, hip_L, knee_L, ankle_L, hip_R, knee_R, ankle_R]
         0  1  2      3      4       5        6      7       8

(x, z) is the base frame's origin in W [m] (the hip joint; the base's centre of mass sits at ``c_base`` from it),
pitch is the base's angle [rad], the joint angles are relative angles [rad] (parent to child). With all angles
zero the legs hang straight down and the soles are horizontal.

Bodies (7): base; per leg thigh, shank, foot. Each segment frame has its origin at its proximal joint and the
segment extends along its -z axis: the knee sits at (0, -l_thigh) in the thigh frame, the ankle at
(0, -l_shank) in the shank frame. The sole is the segment z = -ankle_height of the foot frame, from the heel at
x = -sole_length/2 - ankle_x to the toe at x = sole_length/2 - ankle_x (``ankle_x`` is where the ankle sits,
measured forward from the sole's centre).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

# Index layout of q (see the module docstring).
X, Z, PITCH = 0, 1, 2
LEG_SLICES = (slice(3, 6), slice(6, 9))  # left, right
LEFT, RIGHT = 0, 1
N_Q = 9


def _pytree_dataclass(cls):
    """Frozen dataclass whose every field is a traced pytree leaf."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    return jax.tree_util.register_dataclass(cls, data_fields=names, meta_fields=[])


def _f(x):
    """A float array in the default float dtype (float32, or float64 with jax_enable_x64)."""
    return jnp.asarray(x, dtype=jnp.result_type(float))


@_pytree_dataclass
class Robot:
    """Physical parameters of the planar biped. Both legs share the segment parameters.

    Fields (shape, unit):
      m_base: () base mass [kg]
      I_base: () base pitch inertia about its centre of mass [kg m^2]
      c_base: (2,) base centre of mass in the base frame [m]
      p_hip: (2,) hip joint (both legs) in the base frame [m]
      m_seg: (3,) masses of thigh, shank, foot [kg]
      I_seg: (3,) inertias about their centres of mass [kg m^2]
      c_seg: (3, 2) centres of mass in the segment frames [m]
      l_thigh, l_shank: () segment lengths, joint to joint [m]
      ankle_height: () height of the ankle above the sole [m]
      sole_length: () length of the sole [m]
      ankle_x: () ankle position along the sole, forward from the sole's centre [m]
      joint_damping: (6,) passive viscous damping of the 6 leg joints [N m s/rad], integrated implicitly
      torque_limit: (6,) actuator torque limits of the leg joints [N m]
      gravity: () [m/s^2]
    """

    m_base: jax.Array
    I_base: jax.Array
    c_base: jax.Array
    p_hip: jax.Array
    m_seg: jax.Array
    I_seg: jax.Array
    c_seg: jax.Array
    l_thigh: jax.Array
    l_shank: jax.Array
    ankle_height: jax.Array
    sole_length: jax.Array
    ankle_x: jax.Array
    joint_damping: jax.Array
    torque_limit: jax.Array
    gravity: jax.Array

    @property
    def total_mass(self):
        # entry by entry over m_seg's first axis (not jnp.sum, which would also sum a batch axis of a
        # batch-last step, see jaxbiped.soa.batch_last)
        return self.m_base + 2.0 * (self.m_seg[0] + self.m_seg[1] + self.m_seg[2])


def default_robot() -> Robot:
    """The proposed robot of gcipm-notes section 9 (the paper gives no numbers).

    Base 10 kg; per leg thigh 0.9 kg, shank 0.7 kg, foot 0.4 kg (14 kg in all); thigh and shank 0.30 m
    (the notes' 0.28 m leaves the knee within 1.7 cm of full extension at the end of single support, so the
    compensator's 1.5 cm base rise drove the knee into its singularity and the robot fell; 0.30 m leaves
    5.8 cm);
    ankle 0.06 m above a 0.20 m sole, at its centre. Inertias are those of uniform bars (thigh, shank), a
    0.20 x 0.06 m plate (foot), and a 0.3 x 0.2 m block rounded to 0.1 kg m^2 (base). The base's centre of
    mass is at the hip, so the base height of the gait (Hz = 0.6 m) is the hip height.
    """
    m_seg = jnp.array([0.9, 0.7, 0.4])
    l = 0.30
    return Robot(
        m_base=_f(10.0),
        I_base=_f(0.1),
        c_base=_f([0.0, 0.0]),
        p_hip=_f([0.0, 0.0]),
        m_seg=_f(m_seg),
        I_seg=_f([0.9 * l**2 / 12, 0.7 * l**2 / 12, 0.4 * (0.2**2 + 0.06**2) / 12]),
        c_seg=_f([[0.0, -0.12], [0.0, -0.12], [0.0, -0.03]]),
        l_thigh=_f(l),
        l_shank=_f(l),
        ankle_height=_f(0.06),
        sole_length=_f(0.20),
        ankle_x=_f(0.0),
        joint_damping=_f([0.0] * 6),
        torque_limit=_f([60.0, 60.0, 40.0] * 2),
        gravity=_f(9.81),
    )


@_pytree_dataclass
class Ground:
    """Compliant ground: Hunt-Crossley normal force, linear tangential spring-damper with Coulomb friction,
    and a height profile h(x) = tan(slope) x + step_height * s((x - step_x)/step_width)
    + bump_height * b((x - bump_x)/bump_width), s a smooth step from 0 to 1, b a raised-cosine bump.

    Fields (shape, unit):
      k_n: () normal stiffness [N/m^p]
      c_n: () normal damping [N s/m^(p+1)]: F_n = max(0, delta^p (k_n + c_n delta_dot))
      p: () exponent of the penetration (1.5: Hertzian)
      k_t: () tangential stiffness per contact point [N/m]
      c_t: () tangential damping per contact point [N s/m]
      mu: () Coulomb friction coefficient
      slope: () ground slope [rad], positive uphill in +x
      step_height, step_x, step_width: () a smoothed step [m]
      bump_height, bump_x, bump_width: () a raised-cosine bump [m]
    """

    k_n: jax.Array
    c_n: jax.Array
    p: jax.Array
    k_t: jax.Array
    c_t: jax.Array
    mu: jax.Array
    slope: jax.Array
    step_height: jax.Array
    step_x: jax.Array
    step_width: jax.Array
    bump_height: jax.Array
    bump_x: jax.Array
    bump_width: jax.Array


def default_ground() -> Ground:
    """Flat ground. k_n = 2e6 N/m^1.5 (the notes' 4e6 halved: sinkage ~0.7 mm per point under the robot's
    weight on one foot; stable at dt = 1 ms with the controller). Damping is integrated implicitly
    (``jaxbiped.integrator``), so it is chosen for the physics, not for the explicit stability bound:
    c_n = 4e7 N s/m^2.5 gives c_n delta^1.5 ~ 700 N s/m per point at that sinkage, about critical damping of
    the robot bouncing on one foot (with the earlier explicit c_n = 2e6 the support foot rocked heel-to-toe
    at ~50 Hz after every touch-down and the whole robot hopped off the ground after each support switch);
    c_t = 1e3 N s/m per point (the notes' value).
    """
    return Ground(
        k_n=_f(2e6),
        c_n=_f(4e7),
        p=_f(1.5),
        k_t=_f(1e5),
        c_t=_f(1000.0),
        mu=_f(0.8),
        slope=_f(0.0),
        step_height=_f(0.0),
        step_x=_f(10.0),
        step_width=_f(0.01),
        bump_height=_f(0.0),
        bump_x=_f(10.0),
        bump_width=_f(0.1),
    )


def standing_pose(robot: Robot, height=0.6, x=0.0, dx_feet=(0.0, 0.0)):
    """q (9,) of a symmetric standing pose with the hip at ``height`` [m] above flat ground and both ankles
    below the hip (offset horizontally by ``dx_feet`` [m], left and right), soles flat, base upright."""
    from jaxbiped import kinematics

    q = jnp.zeros(N_Q, dtype=jnp.result_type(robot.m_base)).at[X].set(x).at[Z].set(height)  # robot's dtype
    for leg, dx in zip((LEFT, RIGHT), dx_feet):
        p_hip_to_ankle = jnp.array([dx, -(height - robot.ankle_height)]) - robot.p_hip
        q = q.at[LEG_SLICES[leg]].set(kinematics.leg_ik(robot, p_hip_to_ankle, 0.0, 0.0))
    return q
