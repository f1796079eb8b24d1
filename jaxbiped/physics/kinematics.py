"""Planar kinematics: joint positions, body poses, points, Jacobians and their velocity-product terms.

Conventions are in ``jaxbiped.params``. Everything is closed form for the planar chain. Positions are computed
relative to the base origin first and the base position is added last (docs/physics.md section 2: relative to the world
origin the float rounding grows with the distance walked).

A leg's "local" Jacobians have 6 columns, over [x, z, pitch, hip, knee, ankle] of that leg; the other leg's
columns are zero by construction and are never formed in the hot path.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from jaxbiped.physics import algebra as alg
from jaxbiped.physics import elementary as el
from jaxbiped.params import LEFT, LEG_SLICES, N_Q, RIGHT, X, Z, Robot


def rot(phi, r):
    """R(phi) r for angle(s) phi (...) and vectors r (..., 2); see ``jaxbiped.params``."""
    s, c = el.sin_cos(phi)
    return jnp.stack([c * r[..., 0] + s * r[..., 1], -s * r[..., 0] + c * r[..., 1]], axis=-1)


class LegKin(NamedTuple):
    """Kinematics of both legs (leading axis 2: left, right).

    joints_rel: (2, 4, 2) base origin (zeros), hip, knee, ankle, relative to the base origin [m]
    phi: (2, 4) absolute angles of base, thigh, shank, foot [rad]
    omega: (2, 4) their angular velocities [rad/s] (zeros when qd is None)
    """

    joints_rel: jnp.ndarray
    phi: jnp.ndarray
    omega: jnp.ndarray


def leg_angles(q):
    """(2, 3) joint angles [hip, knee, ankle] of the left and right leg."""
    return jnp.stack([q[LEG_SLICES[0]], q[LEG_SLICES[1]]])


def legs(robot: Robot, q, qd=None) -> LegKin:
    pitch = q[2]
    qa = leg_angles(q)
    phi = pitch + jnp.concatenate([jnp.zeros((2, 1), qa.dtype), jnp.cumsum(qa, axis=-1)], axis=-1)
    if qd is None:
        omega = jnp.zeros_like(phi)
    else:
        qda = leg_angles(qd)
        omega = qd[2] + jnp.concatenate([jnp.zeros((2, 1), qda.dtype), jnp.cumsum(qda, axis=-1)], axis=-1)
    hip = rot(pitch, robot.p_hip)
    seg = jnp.stack([jnp.zeros_like(robot.l_thigh), -robot.l_thigh])
    knee = hip[None] + rot(phi[:, 1], seg[None])
    seg = jnp.stack([jnp.zeros_like(robot.l_shank), -robot.l_shank])
    ankle = knee + rot(phi[:, 2], seg[None])
    zero = jnp.zeros_like(knee)
    joints_rel = jnp.stack([zero, jnp.broadcast_to(hip, knee.shape), knee, ankle], axis=1)
    return LegKin(joints_rel, phi, omega)


# ------------------------------------------------ the same, entry by entry (see jaxbiped.physics.algebra)
def leg_scalars(robot: Robot, q, qd):
    """Per-leg kinematic scalars of the planar chain: for each leg a dict with the absolute angles' cosines and
    sines ``cs`` [(c, s)] * 4 (base, thigh, shank, foot), the angles ``phi`` (4) [rad], angular rates ``om``
    (4) [rad/s], joint positions ``joints`` [(x, z)] * 4 (base origin, hip, knee, ankle) relative to the base
    origin [m], and ``qd`` (6) the leg's local velocities over [x, z, pitch, hip, knee, ankle]."""
    pitch = q[2]
    phis = []
    for sl in LEG_SLICES:
        phi = [pitch]
        for k in range(sl.start, sl.stop):
            phi.append(phi[-1] + q[k])
        phis.append(phi)
    # the 7 absolute angles' sines and cosines, in one vectorized call on their stack, staged
    # (jaxbiped.physics.algebra): every position, Jacobian and mass-matrix entry reads them, and a stage
    # holding those would compute them again for each
    s, c = alg.stage(el.sin_cos(jnp.stack([pitch] + phis[0][1:] + phis[1][1:])))
    trig = [[c[i], s[i]] for i in range(7)]
    cb, sb = trig[0]
    hip = alg.rot(cb, sb, robot.p_hip[0], robot.p_hip[1])
    out = []
    for leg, sl in enumerate(LEG_SLICES):
        qda = [qd[i] for i in range(sl.start, sl.stop)]
        phi, om = phis[leg], [qd[2]]
        for k in range(3):
            om.append(om[-1] + qda[k])
        cs = [(cb, sb)] + [tuple(trig[1 + 3 * leg + j]) for j in range(3)]
        dk = alg.rot(*cs[1], 0.0, -robot.l_thigh)
        knee = (hip[0] + dk[0], hip[1] + dk[1])
        da = alg.rot(*cs[2], 0.0, -robot.l_shank)
        ankle = (knee[0] + da[0], knee[1] + da[1])
        out.append(dict(cs=cs, phi=phi, om=om, joints=[(0.0, 0.0), hip, knee, ankle], qd=[qd[0], qd[1], qd[2]] + qda))
    return out


def point_jacobian_scalars(leg, seg, p):
    """Local Jacobian of the point p = (x, z) (relative to the base origin) on segment ``seg`` (static):
    rows (Jx, Jz), each 6 scalars over [x, z, pitch, hip, knee, ankle]."""
    Jx, Jz = [1.0, 0.0], [0.0, 1.0]
    for k in range(4):
        if k <= seg + 1:  # the joints proximal to the segment move the point: perp(p - joint_k)
            jx, jz = leg["joints"][k]
            Jx.append(p[1] - jz)
            Jz.append(-(p[0] - jx))
        else:
            Jx.append(0.0)
            Jz.append(0.0)
    return Jx, Jz


def point_vp_accel_scalars(leg, seg, off):
    """Jdot qd of a point on segment ``seg`` at offset ``off`` from the segment's proximal joint: each link of
    the chain contributes -omega^2 times its span (planar chain)."""
    ax, az = 0.0, 0.0
    j = leg["joints"]
    om = leg["om"]
    for k in range(seg + 1):
        w2 = om[k] * om[k]
        ax = ax - w2 * (j[k + 1][0] - j[k][0])
        az = az - w2 * (j[k + 1][1] - j[k][1])
    w2 = om[seg + 1] * om[seg + 1]
    return ax - w2 * off[0], az - w2 * off[1]


def segment_point_scalars(leg, seg, r0, r1):
    """A point fixed on segment ``seg`` at (r0, r1) in the segment frame: (p_rel (x, z) relative to the base
    origin, its offset from the segment's proximal joint)."""
    off = alg.rot(*leg["cs"][seg + 1], r0, r1)
    j = leg["joints"][seg + 1]
    return (j[0] + off[0], j[1] + off[1]), off


def segment_points(kin: LegKin, seg: int, r_local):
    """Points fixed on segment ``seg`` (0 thigh, 1 shank, 2 foot; static) of both legs.

    r_local: (n, 2) points in the segment frame. Returns p_rel (2, n, 2) relative to the base origin.
    """
    return kin.joints_rel[:, seg + 1, None, :] + rot(kin.phi[:, seg + 1, None], r_local[None])


def sole_x_local(robot: Robot, n: int):
    """x [m] of the n contact points from heel to toe in the foot frame (n static, >= 2), as n scalars
    (elementwise in the robot's parameters: also for a batch-last step,
    ``jaxbiped.pipeline.simulate(batch_last=True)``)."""
    # heel to toe at fractions k/(n-1) - 1/2, computed in the robot's dtype (jnp.linspace would compute in
    # float64 when x64 is enabled and round, so a float32 run would depend on the global x64 flag)
    dt = robot.sole_length.dtype
    return [(jnp.asarray(k, dt) / (n - 1) - 0.5) * robot.sole_length - robot.ankle_x for k in range(n)]


def sole_points_local(robot: Robot, n: int):
    """(n, 2) contact points from heel to toe in the foot frame (n static, >= 2); z = -ankle_height."""
    x = jnp.stack(sole_x_local(robot, n))
    return jnp.stack([x, jnp.broadcast_to(-robot.ankle_height, x.shape)], axis=-1)


def foot_ref_local(robot: Robot):
    """(1, 2) the foot's reference point: on the sole, directly below the ankle."""
    return jnp.stack([jnp.zeros_like(robot.ankle_height), -robot.ankle_height])[None]


class FootState(NamedTuple):
    """Pose, velocity, Jacobian and Jdot qd of both feet (leading axis 2), task coords (x, z, angle).

    x: (2, 3) [m, m, rad]; xd: (2, 3); J: (2, 3, 6) local over [x, z, pitch, hip, knee, ankle];
    Jdqd: (2, 3) velocity-product acceleration.
    """

    x: jnp.ndarray
    xd: jnp.ndarray
    J: jnp.ndarray
    Jdqd: jnp.ndarray


def feet_s(robot: Robot, q, qd, legs=None) -> FootState:
    """Foot reference points (sole point below the ankle) of both legs in W, with their Jacobians, as nested
    lists of scalars (``jaxbiped.physics.algebra``; x[leg] = [x, z, angle], J[leg] = 3 rows of 6); ``legs``:
    ``leg_scalars(robot, q, qd)`` if already computed."""
    legs = leg_scalars(robot, q, qd) if legs is None else legs
    x, xd, J, Jdqd = [], [], [], []
    for leg in legs:
        p, off = segment_point_scalars(leg, 2, 0.0, -robot.ankle_height)
        Jx, Jz = point_jacobian_scalars(leg, 2, p)
        Ja = [0.0, 0.0, 1.0, 1.0, 1.0, 1.0]
        ax, az = point_vp_accel_scalars(leg, 2, off)
        x.append([q[0] + p[0], q[1] + p[1], leg["phi"][3]])
        xd.append([alg.dot(Jx, leg["qd"]), alg.dot(Jz, leg["qd"]), alg.dot(Ja, leg["qd"])])
        J.append([Jx, Jz, Ja])
        Jdqd.append([ax, az, 0.0])
    return FootState(x, xd, J, Jdqd)


def feet(robot: Robot, q, qd, legs=None) -> FootState:
    """``feet_s`` as arrays (shapes in ``FootState``)."""
    return alg.stack_fields(feet_s(robot, q, qd, legs), q[0])


def com(robot: Robot, q):
    """Whole-body centre of mass (2,) in W [m]."""
    kin = legs(robot, q)
    p_base = rot(q[2], robot.c_base)
    p_seg = jnp.stack([segment_points(kin, s, robot.c_seg[s][None])[:, 0] for s in range(3)], axis=1)
    m = robot.m_seg
    total = robot.m_base * p_base + jnp.sum(m[None, :, None] * p_seg, axis=(0, 1))
    return q[:2] + total / robot.total_mass


def leg_ik(robot: Robot, p_hip_to_ankle, thigh_plus_base_pitch_zero, foot_angle):
    """Analytic inverse kinematics of one leg with the base upright at pitch ``thigh_plus_base_pitch_zero``
    (the base pitch [rad]) and the foot at absolute angle ``foot_angle`` [rad].

    p_hip_to_ankle: (2,) ankle position relative to the hip in W [m]. Returns (3,) [hip, knee, ankle] with the
    knee flexed (knee >= 0). Reachability is the caller's business: the cosine is clipped to [-1, 1].
    """
    pitch = thigh_plus_base_pitch_zero
    l1, l2 = robot.l_thigh, robot.l_shank
    r2 = jnp.sum(p_hip_to_ankle**2)
    c_knee = jnp.clip((r2 - l1**2 - l2**2) / (2 * l1 * l2), -1.0, 1.0)
    knee = jnp.arccos(c_knee)
    # Direction of the hip-to-ankle vector as an absolute angle in our convention: a leg pointing straight
    # down has angle 0, a leg pointing backward (-x) positive: angle = atan2(-dx, -dz).
    alpha = jnp.arctan2(-p_hip_to_ankle[0], -p_hip_to_ankle[1])
    beta = jnp.arctan2(l2 * jnp.sin(knee), l1 + l2 * jnp.cos(knee))
    thigh_abs = alpha - beta
    hip = thigh_abs - pitch
    ankle = foot_angle - (thigh_abs + knee)
    return jnp.stack([hip, knee, ankle])


def step_reach(robot: Robot, hip_height, knee_min):
    """How far [m] ahead of (or behind) the hip a flat foot's ankle can be, the hip at ``hip_height`` [m] above
    the ground, with the knee bent by at least ``knee_min`` [rad] (its margin to full extension): the hip-ankle
    distance is then at most r with r^2 = l_thigh^2 + l_shank^2 + 2 l_thigh l_shank cos(knee_min), so the
    reach is sqrt(r^2 - h^2), h = hip_height + p_hip_z - ankle_height (0 where the leg cannot reach the ground
    so bent). The bound of a recovery step's landing point (docs/compensator.md section 12)."""
    l1, l2 = robot.l_thigh, robot.l_shank
    r2 = l1 * l1 + l2 * l2 + 2.0 * l1 * l2 * jnp.cos(knee_min)
    h = hip_height + robot.p_hip[1] - robot.ankle_height
    return jnp.sqrt(jnp.maximum(r2 - h * h, 0.0))


def standing_pose(robot: Robot, height=0.6, x=0.0, dx_feet=(0.0, 0.0)):
    """q (9,) of a symmetric standing pose with the hip at ``height`` [m] above flat ground and both ankles
    below the hip (offset horizontally by ``dx_feet`` [m], left and right), soles flat, base upright."""
    q = jnp.zeros(N_Q, dtype=jnp.result_type(robot.m_base)).at[X].set(x).at[Z].set(height)  # robot's dtype
    for leg, dx in zip((LEFT, RIGHT), dx_feet):
        p_hip_to_ankle = jnp.array([dx, -(height - robot.ankle_height)]) - robot.p_hip
        q = q.at[LEG_SLICES[leg]].set(leg_ik(robot, p_hip_to_ankle, 0.0, 0.0))
    return q
