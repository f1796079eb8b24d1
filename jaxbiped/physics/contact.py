"""Compliant ground contact: the paper's "nonlinear and linear compliant contact models".

Each sole carries ``n`` contact points from heel to toe. At each point, with penetration delta along the ground
normal and its rate delta_dot:

    normal (Hunt-Crossley):  F_n = max(0, delta^p (k_n + c_n delta_dot))            delta > 0, else 0
    tangential (linear):     F_t = clip(-k_t s - c_t v_t, -mu F_n, mu F_n)

where s is the tangential displacement from an anchor placed where contact began. The anchor is state: it
follows the point while out of contact, stays put while sticking, and is dragged along while slipping so that
the spring carries exactly the friction limit (stick/slip). The ground is a height profile h(x) (slope, a
smoothed step, a raised-cosine bump; see ``jaxbiped.params.Ground``).
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from jaxbiped.physics import kinematics as kin_
from jaxbiped.physics import algebra as alg
from jaxbiped.physics import elementary as el
from jaxbiped.params import Ground, Robot
from jaxbiped.physics.polynomials import smoothstep


def ground_height(ground: Ground, x):
    """Ground height h(x) [m] and slope dh/dx at horizontal positions x (...) [m]."""
    tan_s = jnp.tan(ground.slope)
    st, dst = smoothstep((x - ground.step_x) / ground.step_width + 0.5)
    u = (x - ground.bump_x) / ground.bump_width
    inside = jnp.abs(u) < 1.0
    sb, cb = el.sin_cos(jnp.pi * u)
    bump = jnp.where(inside, 0.5 * (1.0 + cb), 0.0)
    dbump = jnp.where(inside, -0.5 * jnp.pi * sb, 0.0)
    h = tan_s * x + ground.step_height * st + ground.bump_height * bump
    dh = tan_s + ground.step_height * dst / ground.step_width + ground.bump_height * dbump / ground.bump_width
    return h, dh


def safe_pow(delta, p):
    """delta^p for delta > 0, 0 otherwise, with finite gradients everywhere.

    The derivative of delta^p (p < 2) is infinite or undefined at 0, and jnp.where alone would still propagate
    NaN from the unused branch into the gradient; so the base is replaced by 1 where delta <= 0 before the
    power (the "double where" trick). Evaluated as exp(p log delta) with the vectorized ``elementary.exponential`` and
    ``elementary.logarithm`` (docs/physics.md section 11): XLA's CPU ``pow`` took 28 us per 4096 float32 values here,
    its exp and log together 6 us, and in float64 its exp and log ~19 ns per value against ~3 ns."""
    pos = delta > 0.0
    safe = jnp.where(pos, delta, 1.0)
    return jnp.where(pos, el.exponential(p * el.logarithm(safe)), 0.0)


class ContactPoints(NamedTuple):
    """Sole contact points of both feet (leading axes (2, n)).

    p: (2, n, 2) positions in W [m]; v: (2, n, 2) velocities [m/s]; J: (2, n, 2, 6) local Jacobians.
    """

    p: jnp.ndarray
    v: jnp.ndarray
    J: jnp.ndarray


def sole_points_s(robot: Robot, q, qd, legs, n: int) -> ContactPoints:
    """The n sole points of both feet (heel to toe) with velocities and Jacobians, as nested lists of scalars
    (``jaxbiped.physics.algebra``; p[leg][i] = [x, z], J[leg][i] = [Jx, Jz] rows of 6). legs:
    ``kinematics.leg_scalars(robot, q, qd)`` or None (computed here)."""
    legs = kin_.leg_scalars(robot, q, qd) if legs is None else legs
    r = kin_.sole_points_local(robot, n)
    P, V, J = [], [], []
    for leg in legs:
        Pl, Vl, Jl = [], [], []
        for i in range(n):
            p, _ = kin_.segment_point_scalars(leg, 2, r[i, 0], r[i, 1])
            Jx, Jz = kin_.point_jacobian_scalars(leg, 2, p)
            Pl.append([q[0] + p[0], q[1] + p[1]])
            Vl.append([alg.dot(Jx, leg["qd"]), alg.dot(Jz, leg["qd"])])
            Jl.append([Jx, Jz])
        P.append(Pl)
        V.append(Vl)
        J.append(Jl)
    return ContactPoints(P, V, J)


def sole_points(robot: Robot, q, qd, legs, n: int) -> ContactPoints:
    """``sole_points_s`` as arrays: p, v (2, n, 2), J (2, n, 2, 6)."""
    return alg.stack_fields(sole_points_s(robot, q, qd, legs, n), q[0])


def sole_frame_s(robot: Robot, q, legs, feet, n: int):
    """The hot path's sole points: (ContactPoints with p, v as nested lists of scalars and J None, R) where
    R[leg][i] = (r_x, r_z) is point i's offset in W from its foot's reference point (the sole point below the
    ankle) [m]. The points are rigid on the foot, so with the foot's velocity v_f and angular rate omega,
    v_i = v_f + omega (r_z, -r_x), and every point Jacobian is J_i = T(r_i) G with G the foot's 3 x 6 Jacobian
    (``kinematics.feet_s``) and T(r) = [[1, 0, r_z], [0, 1, -r_x]]: the generalized forces and the damping
    matrix then follow from G and per-foot sums (``wrench_generalized_forces_s``, ``damping_matrix_feet_s``),
    with no per-point Jacobian (same values as ``sole_points_s`` and the per-point sums, to round-off).
    legs: ``kinematics.leg_scalars``; feet: ``kinematics.feet_s`` (scalars or arrays)."""
    xs = kin_.sole_x_local(robot, n)
    P, V, R = [], [], []
    for li, leg in enumerate(legs):
        c, s = leg["cs"][3]
        pf, _ = kin_.segment_point_scalars(leg, 2, 0.0, -robot.ankle_height)  # relative to the base origin
        vx, vz, om = feet.xd[li][0], feet.xd[li][1], feet.xd[li][2]
        Pl, Vl, Rl = [], [], []
        for i in range(n):
            # all sole points lie on the line z = -ankle_height of the foot frame, as the reference point does:
            # the offset in the foot frame is (x_i, 0), in W R(phi) (x_i, 0) = x_i (c, -s)
            rx, rz = c * xs[i], -s * xs[i]
            Pl.append([q[0] + (pf[0] + rx), q[1] + (pf[1] + rz)])  # relative first (see kinematics)
            Vl.append([vx + om * rz, vz - om * rx])
            Rl.append([rx, rz])
        P.append(Pl)
        V.append(Vl)
        R.append(Rl)
    return ContactPoints(P, V, None), R


class ContactForces(NamedTuple):
    """Result of the ground model.

    f: (2, n, 2) force on each point in W [N]; f_n: (2, n) normal force magnitude [N];
    anchor: (2, n, 2) updated anchors [m]; active: (2, n) in contact (1.0) or not (0.0);
    C: (2, n, 2, 2) the force's derivative with respect to the point's velocity, -df/dv [N s/m] (symmetric,
    positive semi-definite), for implicit integration of the contact damping (see ``damping_matrix_s``).
    """

    f: jnp.ndarray
    f_n: jnp.ndarray
    anchor: jnp.ndarray
    active: jnp.ndarray
    C: jnp.ndarray


def forces_s(ground: Ground, pts: ContactPoints, anchor, terrain=True) -> ContactForces:
    """Contact forces at the points and the anchors' update (see module docstring), point by point, as nested
    lists of scalars (``jaxbiped.physics.algebra``). pts and anchor: arrays or nested lists. terrain
    (static): the ground's height and slope under each point (``ground_height``); False: a flat ground at
    h = 0, the slope's terms structural zeros (the same arithmetic where the ground is flat, without the
    shape's sines, cosines and square roots)."""
    n_pts = len(pts.p[0])
    # Staged in layers (jaxbiped.physics.algebra), each quantity for all points together (a stacked group then holds
    # the same quantity of 8 points, whose rows share nothing): the ground under each point, then the
    # penetration and its power, then the forces.
    P = [(leg, i) for leg in range(2) for i in range(n_pts)]
    if terrain:
        ground_at = [ground_height(ground, pts.p[leg][i][0]) for leg, i in P]
        h = alg.stage([g[0] for g in ground_at])
        dh = alg.stage([g[1] for g in ground_at])
        inv = alg.stage([el.inv_sqrt(1.0 + d * d) for d in dh])
        # below the tangent line, along the normal
        delta = alg.stage([(h[k] - pts.p[leg][i][1]) * inv[k] for k, (leg, i) in enumerate(P)])
    else:
        dh, inv = [0.0] * len(P), [1.0] * len(P)
        delta = alg.stage([-pts.p[leg][i][1] for leg, i in P])
    dp = alg.stage([safe_pow(d, ground.p) for d in delta])
    per = []
    for k, (leg, i) in enumerate(P):
        x, z = pts.p[leg][i][0], pts.p[leg][i][1]
        vx, vz = pts.v[leg][i][0], pts.v[leg][i][1]
        ax0, az0 = anchor[leg][i][0], anchor[leg][i][1]
        nx, nz = -alg.mul(dh[k], inv[k]), inv[k]  # ground normal and tangent
        tx, tz = inv[k], alg.mul(dh[k], inv[k])
        delta_dot = -alg.add(alg.mul(vx, nx), alg.mul(vz, nz))
        f_n = jnp.maximum(dp[k] * (ground.k_n + ground.c_n * delta_dot), 0.0)
        active = delta[k] > 0.0
        s_t = alg.add(alg.mul(x - ax0, tx), alg.mul(z - az0, tz))
        v_t = alg.add(alg.mul(vx, tx), alg.mul(vz, tz))
        f_trial = -ground.k_t * s_t - ground.c_t * v_t
        limit = ground.mu * f_n
        f_t = jnp.where(active, jnp.clip(f_trial, -limit, limit), 0.0)
        stick = active & (jnp.abs(f_trial) <= limit)
        # Velocity derivative of the force (for implicit damping): the normal damper c_n delta^p where the
        # normal force is not clipped at 0, the tangential damper c_t where the point sticks (a sliding
        # point's friction mu f_n does not depend on v_t). Both are zero in the air.
        c_nn = jnp.where(f_n > 0.0, ground.c_n * dp[k], 0.0)
        c_tt = jnp.where(stick, ground.c_t, 0.0)
        one = jnp.ones_like(f_n)
        per.append([f_n, f_t, c_nn, c_tt, jnp.where(stick, one, 0.0), jnp.where(active, one, 0.0)])
    per = alg.transpose(alg.stage(alg.transpose(per)))  # quantity-major groups
    # Stage 2: the outputs.
    out = {k: [[None] * n_pts for _ in range(2)] for k in ("f", "f_n", "anchor", "active", "C")}
    for leg in range(2):
        for i in range(n_pts):
            k = leg * n_pts + i
            f_n, f_t, c_nn, c_tt, stick, active = per[k]
            nx, nz = -alg.mul(dh[k], inv[k]), inv[k]
            tx, tz = inv[k], alg.mul(dh[k], inv[k])
            x, z = pts.p[leg][i][0], pts.p[leg][i][1]
            # Slip: move the anchor so that the spring alone carries the friction force (s = -f_t / k_t).
            back = f_t / ground.k_t
            sticks = stick > 0.5
            anc = [jnp.where(sticks, anchor[leg][i][0], alg.add(x, alg.mul(back, tx))),
                   jnp.where(sticks, anchor[leg][i][1], alg.add(z, alg.mul(back, tz)))]
            m = alg.mul
            cxz = alg.add(m(m(c_nn, nx), nz), m(m(c_tt, tx), tz))
            out["f"][leg][i] = [alg.add(m(f_n, nx), m(f_t, tx)), alg.add(m(f_n, nz), m(f_t, tz))]
            out["f_n"][leg][i] = f_n
            out["anchor"][leg][i] = anc
            out["active"][leg][i] = active
            out["C"][leg][i] = [[alg.add(m(m(c_nn, nx), nx), m(m(c_tt, tx), tx)), cxz],
                                [cxz, alg.add(m(m(c_nn, nz), nz), m(m(c_tt, tz), tz))]]
    return ContactForces(*(out[k] for k in ("f", "f_n", "anchor", "active", "C")))


def forces(ground: Ground, pts: ContactPoints, anchor, terrain=True) -> ContactForces:
    """``forces_s`` as arrays (shapes in ``ContactForces``)."""
    return alg.stack_fields(forces_s(ground, pts, anchor, terrain), pts.p[0][0][0])


def foot_wrench_s(pts: ContactPoints, f, p_ref):
    """Per-foot contact wrench [leg] = [F_x, F_z, M_y] about the foot reference points p_ref [leg] = (x, z),
    as lists of scalars [N, N m]. M_y = sum (r x f)_y = sum (r_z f_x - r_x f_z), r from p_ref to each point."""
    out = []
    for leg in range(2):
        Fx, Fz, My = 0.0, 0.0, 0.0
        for i in range(len(pts.p[0])):
            fx, fz = f[leg][i][0], f[leg][i][1]
            rx, rz = pts.p[leg][i][0] - p_ref[leg][0], pts.p[leg][i][1] - p_ref[leg][1]
            Fx, Fz, My = alg.add(Fx, fx), alg.add(Fz, fz), alg.add(My, rz * fx - rx * fz)
        out.append([Fx, Fz, My])
    return out


def foot_wrench(pts: ContactPoints, f, p_ref):
    """Per-foot contact wrench (2, 3) = (F_x, F_z, M_y) about the foot reference points p_ref (2, 2) [N, N m]
    (see ``foot_wrench_s``)."""
    return alg.stack(foot_wrench_s(pts, f, p_ref), pts.p[0][0][0])


def foot_wrench_offsets_s(R, f):
    """Per-foot contact wrench [leg] = [F_x, F_z, M_y] about the feet's reference points, from the points'
    offsets R[leg][i] = (r_x, r_z) from them (``sole_frame_s``) and the forces f[leg][i], as scalars [N, N m].
    Equals ``foot_wrench_s`` with p_ref the reference points, without the rounding of p_i - p_ref."""
    out = []
    for leg in range(2):
        Fx, Fz, My = 0.0, 0.0, 0.0
        for (rx, rz), (fx, fz) in zip(R[leg], f[leg]):
            Fx, Fz, My = alg.add(Fx, fx), alg.add(Fz, fz), alg.add(My, rz * fx - rx * fz)
        out.append([Fx, Fz, My])
    return out


def wrench_generalized_forces_s(G, W):
    """Local generalized forces of each leg from its foot wrench: G[leg]^T W[leg], with G[leg] the foot's
    Jacobian rows (x, z, angle; each 6 scalars over [x, z, pitch, hip, knee, ankle]) and W[leg] = (F_x, F_z,
    M_y) about the foot's reference point. Equals ``generalized_forces_s`` (sum_i J_i^T f_i, J_i = T(r_i) G).
    Returns lists [leg][6] of scalars [N, N m]."""
    return [[alg.dot([G[leg][r][k] for r in range(3)], W[leg]) for k in range(6)] for leg in range(2)]


def damping_matrix_feet_s(G, R, C):
    """``damping_matrix_s`` from the feet's Jacobians G[leg] (3 rows of 6) and the points' offsets R
    (``sole_frame_s``): sum_i J_i^T C_i J_i = G^T (sum_i T_i^T C_i T_i) G with T_i = [[1, 0, r_z],
    [0, 1, -r_x]], so each point adds to one symmetric 3 x 3 matrix per foot and G enters once (no
    6-column point Jacobians). Returns nested lists [leg][6][6]."""
    out = []
    for leg in range(2):
        k00 = k01 = k11 = k02 = k12 = k22 = 0.0
        for (rx, rz), Ci in zip(R[leg], C[leg]):
            cxx, cxz, czz = Ci[0][0], Ci[0][1], Ci[1][1]
            u = cxx * rz - cxz * rx  # (C T)[0][2]
            w = cxz * rz - czz * rx  # (C T)[1][2]
            k00, k01, k11 = alg.add(k00, cxx), alg.add(k01, cxz), alg.add(k11, czz)
            k02, k12, k22 = alg.add(k02, u), alg.add(k12, w), alg.add(k22, rz * u - rx * w)
        K3 = alg.stage([[k00, k01, k02], [k01, k11, k12], [k02, k12, k22]])
        g = G[leg]
        U = alg.stage([[alg.dot([K3[r][s] for s in range(3)], [g[s][k] for s in range(3)]) for k in range(6)]
                       for r in range(3)])  # K3 G
        K = [[None] * 6 for _ in range(6)]
        for j in range(6):
            for k in range(j, 6):
                K[j][k] = K[k][j] = alg.dot([g[r][j] for r in range(3)], [U[r][k] for r in range(3)])
        out.append(K)
    return out


def zmp(pts: ContactPoints, f, eps=1e-6):
    """ZMP (centre of pressure) x [m] of both feet together and of each foot, from the contact forces:
    x_zmp = sum(x_i F_z,i - z_i F_x,i) / sum F_z,i (the point on the ground where the moment about y
    vanishes, for ground near z = 0). Returns (x_total (), x_feet (2,), F_z total (), F_z per foot (2,)).
    Where a vertical force is below ``eps`` [N] the ZMP is undefined and returned as nan-free 0 / the foot's
    mean point position. pts, f: arrays or nested lists."""
    n = len(pts.p[0])
    num, fzs, mean_x = [], [], []
    for leg in range(2):
        nu, fz, mx = 0.0, 0.0, 0.0
        for i in range(n):
            x, z = pts.p[leg][i][0], pts.p[leg][i][1]
            nu = alg.add(nu, x * f[leg][i][1] - z * f[leg][i][0])
            fz = alg.add(fz, f[leg][i][1])
            mx = alg.add(mx, x)
        num.append(nu)
        fzs.append(fz)
        mean_x.append(mx / n)
    x_feet = []
    for leg in range(2):
        ok = fzs[leg] > eps
        x_feet.append(jnp.where(ok, num[leg] / jnp.where(ok, fzs[leg], 1.0), mean_x[leg]))
    fz = fzs[0] + fzs[1]
    ok_t = fz > eps
    x_tot = jnp.where(ok_t, (num[0] + num[1]) / jnp.where(ok_t, fz, 1.0), 0.5 * (mean_x[0] + mean_x[1]))
    return x_tot, jnp.stack(x_feet), fz, jnp.stack(fzs)


class ContactMeasurement(NamedTuple):
    """The ground contact at one state: what the ground does to the robot and what its sensors read.

    pts: the sole points (``sole_frame_s``: p, v as nested lists [leg][i][x, z]); R: their offsets from the
    feet's reference points [m]; forces: ``ContactForces`` as nested lists (anchors updated); W: the foot
    wrenches [leg] = (F_x, F_z, M_y) about the reference points (scalars) [N, N m]; Q: [leg][6] local
    generalized forces of the contact; wrench: W as an array (2, 3); zmp: () ZMP x of both feet [m];
    zmp_feet: (2,) each foot's; fz_total: () [N]; fz: (2,) per foot [N]; sole_x: (2,) x of each sole's centre
    [m]; sole_angle: (2,) each sole's angle to the horizontal, toe up positive [rad]; sole_cos: (2,) its
    cosine (what the fall test compares, without the angle's arc tangent: docs/metrics.md section 1)."""

    pts: ContactPoints
    R: list
    forces: ContactForces
    W: list
    Q: list
    wrench: jnp.ndarray
    zmp: jnp.ndarray
    zmp_feet: jnp.ndarray
    fz_total: jnp.ndarray
    fz: jnp.ndarray
    sole_x: jnp.ndarray
    sole_angle: jnp.ndarray
    sole_cos: jnp.ndarray


def measure(ground: Ground, robot: Robot, q, legs, feet, anchor, n: int, terrain=True) -> ContactMeasurement:
    """Contact forces of the n points per sole (``forces_s``), the foot wrenches and their generalized forces
    (through the feet's frames: no per-point Jacobian, ``sole_frame_s``), the ZMP and the soles' poses, at the
    pose q with ``legs``/``feet`` from ``kinematics.leg_scalars``/``feet_s``; anchor: (2, n, 2) or nested
    lists [m]; terrain (static): the ground's shape is evaluated (False: flat, see ``forces_s``). Staged where
    many consumers share a value (``jaxbiped.physics.algebra.stage``)."""
    pts, R = alg.stage(sole_frame_s(robot, q, legs, feet, n))
    cf = alg.stage(forces_s(ground, pts, anchor, terrain))
    m = readings(q, pts, R, cf.f)
    return m._replace(forces=cf, Q=wrench_generalized_forces_s(feet.J, m.W))


def readings(q, pts: ContactPoints, R, f) -> ContactMeasurement:
    """What the robot's sensors read from given point forces f [leg][i] = (f_x, f_z) in W [N] at the sole
    points ``pts`` (offsets R from the feet's reference points, ``sole_frame_s``): the foot wrenches, the ZMP,
    the vertical forces and the soles' poses. ``measure`` uses it on the package's own contact forces; an
    external engine's forces at the same points give the same readings (``jaxbiped.study.transfer``). The
    returned measurement has forces = Q = None."""
    n = len(pts.p[0])
    W = alg.stage(foot_wrench_offsets_s(R, f))
    wrench = alg.stack(W, q[0])
    x_zmp, x_feet, fz_tot, fz = zmp(pts, f)
    sole_x = jnp.stack([sum(pts.p[leg][i][0] for i in range(n)) / n for leg in range(2)])  # evenly spaced points
    heel, toe = [pts.p[leg][0] for leg in range(2)], [pts.p[leg][-1] for leg in range(2)]
    d = [(toe[leg][0] - heel[leg][0], toe[leg][1] - heel[leg][1]) for leg in range(2)]  # heel to toe
    sole_angle = jnp.stack([jnp.arctan2(dz, dx) for dx, dz in d])
    sole_cos = jnp.stack([dx * el.inv_sqrt(dx * dx + dz * dz) for dx, dz in d])
    return ContactMeasurement(pts, R, None, W, None, wrench, x_zmp, x_feet, fz_tot, fz, sole_x, sole_angle,
                              sole_cos)


def damping(feet, m: ContactMeasurement):
    """The contact dampers sum_i J_i^T C_i J_i per leg [leg][6][6] [N s/m] (``damping_matrix_feet_s``), staged:
    the implicit integrator adds dt times it to the mass matrix."""
    return alg.stage(damping_matrix_feet_s(feet.J, m.R, m.forces.C))
