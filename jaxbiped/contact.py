"""Compliant ground contact: the paper's "nonlinear and linear compliant contact models".

Each sole carries ``n`` contact points from heel to toe. At each point, with penetration delta along the ground
normal and its rate delta_dot:

    normal (Hunt-Crossley):  F_n = max(0, delta^p (k_n + c_n delta_dot))            delta > 0, else 0
    tangential (linear):     F_t = clip(-k_t s - c_t v_t, -mu F_n, mu F_n)

where s is the tangential displacement from an anchor placed where contact began. The anchor is state: it
follows the point while out of contact, stays put while sticking, and is dragged along while slipping so that
the spring carries exactly the friction limit (stick/slip). The ground is a height profile h(x) (slope, a
smoothed step, a raised-cosine bump; see ``jaxbiped.model.Ground``).
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from jaxbiped import kinematics as kin_
from jaxbiped.model import Ground, Robot


def _smoothstep(u):
    """C1 step 0 -> 1 on u in [0, 1], and its derivative."""
    u = jnp.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u), 6.0 * u * (1.0 - u)


def ground_height(ground: Ground, x):
    """Ground height h(x) [m] and slope dh/dx at horizontal positions x (...) [m]."""
    tan_s = jnp.tan(ground.slope)
    st, dst = _smoothstep((x - ground.step_x) / ground.step_width + 0.5)
    u = (x - ground.bump_x) / ground.bump_width
    inside = jnp.abs(u) < 1.0
    bump = jnp.where(inside, 0.5 * (1.0 + jnp.cos(jnp.pi * u)), 0.0)
    dbump = jnp.where(inside, -0.5 * jnp.pi * jnp.sin(jnp.pi * u), 0.0)
    h = tan_s * x + ground.step_height * st + ground.bump_height * bump
    dh = tan_s + ground.step_height * dst / ground.step_width + ground.bump_height * dbump / ground.bump_width
    return h, dh


def safe_pow(delta, p):
    """delta^p for delta > 0, 0 otherwise, with finite gradients everywhere.

    The derivative of delta^p (p < 2) is infinite or undefined at 0, and jnp.where alone would still propagate
    NaN from the unused branch into the gradient; so the base is replaced by 1 where delta <= 0 before the
    power (the "double where" trick)."""
    pos = delta > 0.0
    safe = jnp.where(pos, delta, 1.0)
    return jnp.where(pos, safe**p, 0.0)


class ContactPoints(NamedTuple):
    """Sole contact points of both feet (leading axes (2, n)).

    p: (2, n, 2) positions in W [m]; v: (2, n, 2) velocities [m/s]; J: (2, n, 2, 6) local Jacobians.
    """

    p: jnp.ndarray
    v: jnp.ndarray
    J: jnp.ndarray


def sole_points(robot: Robot, q, qd, kin: kin_.LegKin, n: int) -> ContactPoints:
    r = kin_.sole_points_local(robot, n)
    p_rel = kin_.segment_points(kin, 2, r)
    J = kin_.segment_point_jacobian(kin, 2, p_rel)
    v = jnp.einsum("lnij,lj->lni", J, kin_.leg_qd_local(qd))
    return ContactPoints(q[None, None, :2] + p_rel, v, J)


class ContactForces(NamedTuple):
    """Result of the ground model.

    f: (2, n, 2) force on each point in W [N]; f_n: (2, n) normal force magnitude [N];
    anchor: (2, n, 2) updated anchors [m]; active: (2, n) in contact (1.0) or not (0.0);
    C: (2, n, 2, 2) the force's derivative with respect to the point's velocity, -df/dv [N s/m] (symmetric,
    positive semi-definite), for implicit integration of the contact damping (see ``damping_matrix``).
    """

    f: jnp.ndarray
    f_n: jnp.ndarray
    anchor: jnp.ndarray
    active: jnp.ndarray
    C: jnp.ndarray


def forces(ground: Ground, pts: ContactPoints, anchor) -> ContactForces:
    """Contact forces at the points and the anchors' update (see module docstring)."""
    x, z = pts.p[..., 0], pts.p[..., 1]
    h, dh = ground_height(ground, x)
    inv = 1.0 / jnp.sqrt(1.0 + dh * dh)
    n = jnp.stack([-dh * inv, inv], axis=-1)
    t = jnp.stack([inv, dh * inv], axis=-1)
    delta = (h - z) * inv  # distance below the tangent line, along the normal
    delta_dot = -jnp.sum(pts.v * n, axis=-1)
    f_n = jnp.maximum(safe_pow(delta, ground.p) * (ground.k_n + ground.c_n * delta_dot), 0.0)
    active = delta > 0.0
    s = jnp.sum((pts.p - anchor) * t, axis=-1)
    v_t = jnp.sum(pts.v * t, axis=-1)
    f_trial = -ground.k_t * s - ground.c_t * v_t
    limit = ground.mu * f_n
    f_t = jnp.clip(f_trial, -limit, limit)
    f_t = jnp.where(active, f_t, 0.0)
    # Slip: move the anchor so that the spring alone carries the friction force (s = -f_t / k_t).
    slipping = jnp.abs(f_trial) > limit
    dragged = pts.p + (f_t / ground.k_t)[..., None] * t
    anchor = jnp.where((active & ~slipping)[..., None], anchor, dragged)
    f = f_n[..., None] * n + f_t[..., None] * t
    # Velocity derivative of the force (for implicit damping): the normal damper c_n delta^p where the normal
    # force is not clipped at 0, the tangential damper c_t where the point sticks (a sliding point's friction
    # mu f_n does not depend on v_t). Both are zero in the air.
    c_nn = jnp.where(f_n > 0.0, ground.c_n * safe_pow(delta, ground.p), 0.0)
    c_tt = jnp.where(active & ~slipping, ground.c_t, 0.0)
    C = (c_nn[..., None, None] * n[..., :, None] * n[..., None, :]
         + c_tt[..., None, None] * t[..., :, None] * t[..., None, :])
    return ContactForces(f, f_n, anchor, active.astype(f.dtype), C)


def damping_matrix(pts: ContactPoints, C):
    """(2, 6, 6) per leg: sum_i J_i^T C_i J_i over the leg's sole points, in the leg's local coordinates
    [x, z, pitch, hip, knee, ankle]. The contact force's velocity dependence is f(v) ~ f - C (v' - v), so
    adding dt * this matrix to the mass matrix integrates the contact damping implicitly (linearized backward
    Euler), which is stable for any damping (the explicit damper is unstable once c dt exceeds twice the
    foot's small effective mass)."""
    CJ = jnp.einsum("lnij,lnjk->lnik", C, pts.J)  # (2, n, 2, 6)
    return jnp.einsum("lnij,lnik->ljk", pts.J, CJ)


def generalized_forces(pts: ContactPoints, f):
    """(2, 6) local generalized forces sum_i J_i^T f_i of each leg."""
    return jnp.einsum("lnij,lni->lj", pts.J, f)


def foot_wrench(pts: ContactPoints, f, p_ref):
    """Per-foot contact wrench (2, 3) = (F_x, F_z, M_y) about the foot reference points p_ref (2, 2) [N, N m].

    M_y = sum (r x f)_y = sum (r_z f_x - r_x f_z), r from p_ref to each point."""
    F = jnp.sum(f, axis=1)
    r = pts.p - p_ref[:, None, :]
    My = jnp.sum(r[..., 1] * f[..., 0] - r[..., 0] * f[..., 1], axis=1)
    return jnp.concatenate([F, My[:, None]], axis=-1)


def zmp(pts: ContactPoints, f, eps=1e-6):
    """ZMP (centre of pressure) x [m] of both feet together and of each foot, from the contact forces:
    x_zmp = sum(x_i F_z,i - z_i F_x,i) / sum F_z,i (the point on the ground where the moment about y
    vanishes, for ground near z = 0). Returns (x_total (), x_feet (2,), F_z total (), F_z per foot (2,)).
    Where a vertical force is below ``eps`` [N] the ZMP is undefined and returned as nan-free 0 / the foot's
    mean point position."""
    num = pts.p[..., 0] * f[..., 1] - pts.p[..., 1] * f[..., 0]  # (2, n)
    fz_feet = jnp.sum(f[..., 1], axis=1)
    num_feet = jnp.sum(num, axis=1)
    mean_x = jnp.mean(pts.p[..., 0], axis=1)
    ok = fz_feet > eps
    x_feet = jnp.where(ok, num_feet / jnp.where(ok, fz_feet, 1.0), mean_x)
    fz = jnp.sum(fz_feet)
    ok_t = fz > eps
    x_tot = jnp.where(ok_t, jnp.sum(num_feet) / jnp.where(ok_t, fz, 1.0), jnp.mean(mean_x))
    return x_tot, x_feet, fz, fz_feet
