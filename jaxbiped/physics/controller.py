"""The impedance controller of the paper's Section 3, realized with the model's dynamics.

Constrained (supporting) leg c, unconstrained leg u, base a_0 = qdd[:3] (x, z, pitch of the base).

* Base impedance, Eq. (6):  M_0 e0dd + B_0 e0d + K_0 e0 = 0  gives the desired base acceleration
      a_0,des = a_0,ref - M_0^-1 (B_0 e0d + K_0 e0),   e0 = q[:3] - x_0,ref.
* Unconstrained foot, Eq. (4):  M_u eudd + B_u eud + K_u eu = h_u - f_0  (h_u: measured ground wrench on the
  foot, f_0: the force the foot should press with). Free in the air it tracks its reference; pressed on the
  ground (f_0 = [0, w + K_u t_pad, 0], t_pad the penetration below the reference) it settles where the ground
  carries exactly w. Eq. (5) is this acceleration mapped through the leg: the foot's world acceleration is
  J_base a_0 + J_leg qdd_u + Jdot qd, so qdd_u = J_leg^-1 (x_u,dd - J_base a_0,des - Jdot qd) and
  tau_u = H_u qdd_u + G_u a_0,des + D_u h_u + n_u     (Eq. (2)).
* Constrained leg, Eq. (7): the torque that makes the base accelerate at a_0,des given the measured ground
  wrenches h of both feet. Eliminating the legs' accelerations from Eqs. (1)-(3) gives Eq. (7); we evaluate it
  in the equivalent, cheaper order: solve Eq. (3) for qdd_c (Q_c is 3x3 and invertible away from singular leg
  poses, docs/controller.md section 1), then tau_c from Eq. (1). With the same h, forward dynamics then returns a_0 = a_0,des
  exactly (tested at round-off). The push is not measured: it is the disturbance.

Double support (``imp.hold_both`` = 2, the default): wherever both feet are down by the plan (the standing
hold, the start and stop transitions) and in the walk's double supports once the landing foot is confirmed,
both feet are held and the wrench the base needs is shared between them by the lever rule
(``wrench.distribute``), within bounds that hand the load over to the next support foot
(``double_support``, docs/controller.md section 11). Otherwise (the swing foot, a landing foot before the
confirmation, and with hold_both = 1 the transitions and the last step's double support, with 0 everywhere):

Weight in double support: the pressing force of the unconstrained foot is w = max(w_t, lever share), where the
lever share is the load that puts the reference's point-mass ZMP x_ref - xdd_ref/omega^2 between the feet
(lever rule). During the GCIPM's own double support the ZMP sits at the support foot and the share is 0, so
w = w_t as in the paper; in the start transition, where the base accelerates over the rear foot, the share
moves the load continuously from the rear to the front foot. The stop transition does the same in the other
direction (see ``walk_controller``): the last step's double support keeps the load on its
support foot (no f_transfer ramp, which leads into a next step), the stop's lever share moves it to the front
foot, the support switches to the front foot at the midpoint (both feet carrying half, the shares continuous
across the switch), and the rear foot then presses with its share alone (floor 0 instead of w_t).

Support switching: the constrained leg is state. It follows the gait's schedule (rear foot until walking
starts, then the support foot of each step, then in the stop the last support foot until the reference ZMP
passes the midpoint of the feet, then the front foot), but only once the new support foot carries more than
``f_confirm`` (confirmed by contact).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxbiped.params import CompState, Impedance, Params, State, WalkCommand
from jaxbiped.physics import algebra as alg
from jaxbiped.physics import dynamics, gait
from jaxbiped.physics import recovery as recovery_
from jaxbiped.physics import wrench as wrench_
from jaxbiped.physics import kinematics as kin_


class Support(NamedTuple):
    """What the controller asked of the ground: h_free (3,) the rigid-foot law's wrench (of the support foot;
    with both feet held, of both together, about the support foot's reference point), h_req (3,) the feasible
    wrench the support foot is asked for instead, h_u_req (3,) the wrench the other foot is asked for (its
    measured wrench unless both feet are held), active () the cone constraints active at the projection,
    dh_dz (2,) how the support foot's required (F_z, M_y) change with the base's vertical acceleration,
    (Lam[1][1], Lam[2][1]) of ``support_wrench_map`` [kg, kg m] (the compensator's whole-body sign rule,
    docs/compensator.md section 2)."""

    h_free: jax.Array
    h_req: jax.Array
    h_u_req: jax.Array
    active: jax.Array
    dh_dz: jax.Array


def base_acceleration_command(imp: Impedance, q, qd, x0_ref, xd0_ref, xdd0_ref):
    """Eq. (6): a_0,des (3,) from the base impedance about its reference (x, z, pitch)."""
    e, ed = q[:3] - x0_ref, qd[:3] - xd0_ref
    return xdd0_ref - (imp.B0 * ed + imp.K0 * e) / imp.M0


def swing_torque(imp, part: dynamics.Partition, foot_u, J_u, Jdqd_u, h_u, x_ref, xd_ref, xdd_ref, a0, w_press,
                 force_press=0.0, Jl_f=None):
    """Eqs. (4)-(5) for the unconstrained leg. Returns (tau_u, qdd_u it commands), 3 scalars each.

    foot_u: (x, xd) of the foot reference point, each 3 (x, z, angle); J_u: 3 rows of 6 (local Jacobian);
    Jdqd_u: 3; h_u: 3, the measured ground wrench on the foot; refs: 3 each; a0: 3, the base acceleration
    command; w_press: () the force to press with when on the ground [N]; force_press: () 1.0 to press even
    before the sole touches (the gait's double support: the foot must reach the ground, not hover at its
    surface); Jl_f: the leg block's ``algebra.factor3`` if already computed. Arrays or lists of scalars
    (``jaxbiped.physics.algebra``)."""
    x_u, xd_u = foot_u
    e = [x_u[i] - x_ref[i] for i in range(3)]
    ed = [xd_u[i] - xd_ref[i] for i in range(3)]
    # "pressed": smooth in the measured vertical force (no switching chatter, differentiable)
    pressed = jnp.maximum(jnp.clip(h_u[1] / imp.f_pressed, 0.0, 1.0), force_press)
    t_pad = jnp.maximum(-e[1], 0.0)
    f0 = [0.0, pressed * (w_press + imp.Ku[1] * t_pad), 0.0]
    xdd_des = [xdd_ref[i] + (h_u[i] - f0[i] - imp.Bu[i] * ed[i] - imp.Ku[i] * e[i]) / imp.Mu[i] for i in range(3)]
    Jb, Jl = leg_blocks(J_u)
    qdd_u = alg.stage(alg.solve3(Jl if Jl_f is None else Jl_f,
                                 [xdd_des[i] - alg.dot(Jb[i], a0) - Jdqd_u[i] for i in range(3)]))
    tau_u = alg.vadd(alg.matvec(part.H_u, qdd_u), alg.matvec(part.G_u, a0), alg.matvec(part.D_u, h_u), part.n_u)
    return tau_u, qdd_u


def held_leg_acceleration(J, Jdqd, a0, xdd, Jl_f=None):
    """The leg's joint accelerations (3 scalars) that give its foot the task acceleration xdd (3 scalars) at
    the base acceleration a0: qdd = J_leg^-1 (xdd - J_base a0 - Jdot qd), J: 3 rows of 6 (base, leg); Jl_f:
    the leg block's ``algebra.factor3`` if already computed."""
    Jb, Jl = leg_blocks(J)
    return alg.stage(alg.solve3(Jl if Jl_f is None else Jl_f,
                                [xdd[i] - alg.dot(Jb[i], a0) - Jdqd[i] for i in range(3)]))


def leg_blocks(J):
    """(J_base, J_leg): the base's and the leg's 3 x 3 blocks of a foot's Jacobian J (3 rows of 6)."""
    return [[J[i][j] for j in range(3)] for i in range(3)], [[J[i][3 + j] for j in range(3)] for i in range(3)]


def support_torque(part: dynamics.Partition, a0, qdd_u, J_c, Jdqd_c, h_u, xdd_c=None, Jc_f=None, Pc_f=None):
    """Eq. (7) with the support constraint: the constrained foot is held still (its task acceleration is 0),
    which fixes qdd_c = J_leg^-1 (-J_base a0 - Jdot qd); Eq. (3) is then solved for the wrench h_c that the
    ground must supply (P_c = -J_base^T is always invertible), and Eq. (1) gives tau_c. The unconstrained
    foot's measured wrench h_u enters as in the paper. Returns (tau_c, h_c the required wrench), 3 scalars
    each (arguments: arrays or lists of scalars, see ``swing_torque``; Jc_f, Pc_f: ``algebra.factor3`` of the
    constrained leg's block and of P_c, if already computed)."""
    xdd_c = [0.0, 0.0, 0.0] if xdd_c is None else xdd_c
    qdd_c = held_leg_acceleration(J_c, Jdqd_c, a0, xdd_c, Jc_f)
    rhs = alg.vadd(alg.matvec(part.Q_c, qdd_c), alg.matvec(part.Q_u, qdd_u), alg.matvec(part.R, a0),
                   alg.matvec(part.P_u, h_u), part.g)
    h_c = alg.stage(alg.solve3(part.P_c if Pc_f is None else Pc_f, [-r for r in alg.stage(rhs)]))
    tau_c = alg.vadd(alg.matvec(part.H_c, qdd_c), alg.matvec(part.G_c, a0), alg.matvec(part.D_c, h_c), part.n_c)
    return tau_c, h_c


def held_torque(part: dynamics.Partition, a0, J_u, Jdqd_u, h_u, xdd_u, Ju_f=None):
    """The unconstrained leg's torque when its foot is held like the support foot (both feet held in the
    walk's double support): the foot's task acceleration xdd_u (3 scalars) fixes
    qdd_u = J_leg^-1 (xdd_u - J_base a0 - Jdot qd), and Eq. (2) with the foot's wrench h_u (3 scalars: what
    the foot is to get from the ground) gives tau_u = H_u qdd_u + G_u a0 + D_u h_u + n_u. Returns (tau_u,
    qdd_u), 3 scalars each."""
    qdd_u = held_leg_acceleration(J_u, Jdqd_u, a0, xdd_u, Ju_f)
    tau_u = alg.vadd(alg.matvec(part.H_u, qdd_u), alg.matvec(part.G_u, a0), alg.matvec(part.D_u, h_u), part.n_u)
    return tau_u, qdd_u


def support_wrench_map(part: dynamics.Partition, J_c, J_u, Jc_f=None, Ju_f=None, Pc_f=None):
    """Lam (3 x 3 scalars): how the wrench the support foot must get changes with the base acceleration,
    h_c(a0 + da) = h_c(a0) + Lam da, with both feet's task accelerations held (the constrained foot's, and the
    unconstrained foot's impedance-law one). From ``support_torque``'s chain, linear in a0:
    Lam = -P_c^-1 (R - Q_c Jl_c^-1 Jb_c - Q_u Jl_u^-1 Jb_u) (docs/controller.md section 9). Jc_f, Ju_f, Pc_f:
    ``algebra.factor3`` of the legs' blocks and of P_c, if already computed."""
    def leg_solve(J, f):  # Jl^-1 Jb, column by column
        Jb, Jl = leg_blocks(J)
        cols = [alg.solve3(Jl if f is None else f, [Jb[i][k] for i in range(3)]) for k in range(3)]
        return [[cols[k][i] for k in range(3)] for i in range(3)]

    X_c, X_u = alg.stage((leg_solve(J_c, Jc_f), leg_solve(J_u, Ju_f)))
    P_c = part.P_c if Pc_f is None else Pc_f
    QXc = [alg.matvec(part.Q_c, [X_c[i][k] for i in range(3)]) for k in range(3)]  # columns
    QXu = [alg.matvec(part.Q_u, [X_u[i][k] for i in range(3)]) for k in range(3)]
    rhs = alg.stage([[-(part.R[i][k] - QXc[k][i] - QXu[k][i]) for i in range(3)] for k in range(3)])
    cols = [alg.solve3(P_c, rhs[k]) for k in range(3)]
    return [[cols[k][i] for k in range(3)] for i in range(3)]


def sole_limits(imp: Impedance, robot):
    """(mu, l_heel, l_toe, f_min): what the controller asks of a loaded foot: the controller's friction
    ``imp.mu_c``, the sole's extent about the foot's reference point less ``imp.cop_margin`` at each end [m],
    normal force at least ``imp.f_min`` [N]."""
    l_heel, l_toe = wrench_.sole_extent(robot)
    return imp.mu_c, l_heel - imp.cop_margin, l_toe - imp.cop_margin, imp.f_min


def sole_cone(imp: Impedance, robot):
    """The contact wrench cone of ``sole_limits`` (``wrench.cone_rows``) the support foot must stay in."""
    return wrench_.cone_rows(*sole_limits(imp, robot))


def share_bounds(imp: Impedance, weight, u_ds, floor=None):
    """(lo, hi, back): the share of the load the unconstrained foot may take when both feet are held
    (``wrench.distribute``; weight [N]), and how much of the support foot's sole behind the lever's end the
    feet's centre of pressure may use (``wrench.pair_cone_rows``). The unconstrained foot keeps at least
    ``floor`` [N] (default the paper's target weight w_t, above f_confirm, so that the walk's hold, which
    starts once the landing foot carries f_confirm, does not chatter), the support foot at least f_min. Over
    the last ``transfer_window`` fraction of a double support that hands the load over (u_ds: () its elapsed
    fraction; 0 for one that does not) the transfer s rises (C1 smoothstep) from 0 to 1: lo rises to
    ``f_transfer`` and back falls to 0, so the load and the centre of pressure are on the new support foot
    when the support switches (docs/controller.md section 11)."""
    u = jnp.clip((u_ds - 1.0) / imp.transfer_window + 1.0, 0.0, 1.0)
    s = u * u * (3.0 - 2.0 * u)
    floor = imp.w_t if floor is None else floor
    return jnp.maximum(floor / weight, imp.f_transfer * s), 1.0 - imp.f_min / weight, 1.0 - s


def double_support(imp: Impedance, gp, phase, t, in_ds, u_walk, last_ds, stop_front, fz_u, weight):
    """Where both feet are held, and the bounds of the unconstrained foot's share there (``share_bounds``);
    docs/controller.md section 11.

    ``imp.hold_both`` >= 1.5 (the default): in every double support, i.e. the standing hold, the start and
    stop transitions (both feet on the ground by the plan) and the walk's double supports, the last one's
    included (once the landing foot carries f_confirm). 0.5-1.5: only in the walk's double supports before
    the last; < 0.5: never (the pressing-force law of ``pressing_force`` everywhere).

    The bounds: the walk's double support before the last hands the load over to the landing foot (u_ds its
    elapsed fraction, floor w_t); the start transition hands it to the front foot (u_ds its elapsed
    fraction), with the floor f_min there and in the standing hold before it, so that the standing robot's
    centre of pressure may use both soles to their ends; the last double support and the stop before its
    support switch keep the floor w_t (the landing foot confirmed) with no hand-over, the stop after the switch
    the floor f_min (the rear foot may unload). phase: the gait's ``PhaseInfo``; t: () [s]; in_ds, last_ds,
    stop_front: () bools, the walk's double support, its last one, the stop after its switch; u_walk: () the
    elapsed fraction of the walk's double support (all from ``walk_controller``); fz_u: () the unconstrained
    foot's measured normal force [N]; weight: () [N]. Returns (both () bool, (lo, hi, back))."""
    walk_ds = in_ds & ~last_ds
    starting = ~phase.walking & (t < gp.t_hold + gp.t_start)
    confirmed = fz_u > imp.f_confirm
    everywhere = imp.hold_both > 1.5
    both = (imp.hold_both > 0.5) & ((walk_ds & confirmed) | (everywhere & ((last_ds & confirmed)
                                                                           | ~phase.walking)))
    u_start = (t - gp.t_hold) / gp.t_start
    u_ds = jnp.where(walk_ds, u_walk, jnp.where(starting, u_start, 0.0))
    floor = jnp.where(starting | stop_front, imp.f_min, imp.w_t)
    return both, share_bounds(imp, weight, u_ds, floor)


def feasible_base_acceleration(imp: Impedance, rows, Lam, a0, h_c):
    """The base acceleration nearest to the commanded a0 whose support wrench the ground can give.

    h_c (3 scalars) is the wrench the support foot must get for a0 (``support_torque``). If it is in the cone
    ``rows``, a0 is returned unchanged; otherwise the base acceleration gives way, a0 + da with
    Lam da = h* - h_c, where h* is the wrench of the cone nearest to h_c in the metric of the base
    acceleration's change, da^T diag(imp.give_way) da, i.e. the wrench metric with inverse
    Lam diag(1/give_way) Lam^T (``wrench.project``). Priority: the contact first, then the unconstrained foot's
    task (kept exactly), then the base (docs/controller.md section 9). Returns (a0*, h*, active), 3 + 3 scalars
    and the number of active cone constraints (0: nothing gave way)."""
    gi = [1.0 / imp.give_way[i] for i in range(3)]
    Mi = [[sum(Lam[i][k] * gi[k] * Lam[j][k] for k in range(3)) for j in range(3)] for i in range(3)]
    h, active = wrench_.project(list(h_c), rows, metric_inv=Mi)
    h = alg.stage(h)
    da = alg.solve3(Lam, [h[i] - h_c[i] for i in range(3)])
    return [a0[i] + da[i] for i in range(3)], h, active


def lever_share(total_weight, x_c, x_u, p):
    """Vertical load [N] on the foot at x_u that, with the rest at x_c, puts the ZMP at p (clipped)."""
    den = x_u - x_c
    den = jnp.where(jnp.abs(den) < 1e-3, 1e-3, den)  # feet side by side: no lever, avoid 0/0
    return total_weight * jnp.clip((p - x_c) / den, 0.0, 1.0)


def pressing_force(imp: Impedance, weight, walking, in_ds, u_ds, x_c, x_u, p_ref, tau=None, w_min=None):
    """Force [N] the unconstrained foot presses with (the w of f_0).

    * Walking, single support: 0 (the swing foot is free).
    * Walking, double support: w_t at touch-down, ramped (C1) to ``f_transfer`` of the weight by the end of
      double support over its last ``transfer_window`` fraction, so that the load is on the new support foot when the support switches (an instantaneous
      switch of the whole load throws the robot off the stiff ground).
    * Standing, start and stop transitions (and the last step's double support, which leads into the stop),
      where both feet are not held (imp.hold_both < 2, ``double_support``): max(w_min, lever share), the lever share putting the reference's point-mass ZMP p_ref between the feet.
      w_min defaults to w_t; the stop passes 0 once the front foot is constrained (the stop's reference ZMP
      comes within 3 cm of the front toe, and w_t on the rear foot would push the front foot's ZMP beyond it).
    walking, in_ds: () bools; u_ds: () fraction of the double support elapsed; x_c, x_u: () feet x [m];
    w_min: () [N] or None."""
    u = jnp.clip((u_ds - 1.0) / imp.transfer_window + 1.0, 0.0, 1.0)
    walk_ds = imp.w_t + (imp.f_transfer * weight - imp.w_t) * u * u * (3.0 - 2.0 * u)
    # after the switch, the new swing foot releases the rest of the load over t_release instead of at once
    r = jnp.clip(tau / imp.t_release, 0.0, 1.0) if tau is not None else 1.0
    walk_ss = (1.0 - imp.f_transfer) * weight * (1.0 - r * r * (3.0 - 2.0 * r))
    stand = jnp.maximum(imp.w_t if w_min is None else w_min, lever_share(weight, x_c, x_u, p_ref))
    return jnp.where(walking, jnp.where(in_ds, walk_ds, walk_ss), stand)


def support_rows(imp: Impedance, robot, both, x_c, x_u, bounds):
    """The cone rows that bound the wrench the support law asks for: the support sole's (``sole_cone``), or,
    with both feet held (``both``), the pair's (``wrench.pair_cone_rows`` with ``bounds`` = (lo, hi, back)).
    x_c, x_u: the support and the other foot's reference points (x, z, angle) [m, rad]. Also returns the other
    foot's offset (r_x, r_z) [m] from the support foot and the sole's (l_heel, l_toe) [m]."""
    mu, l_heel, l_toe, f_min = sole_limits(imp, robot)
    r_x, r_z = x_u[0] - x_c[0], x_u[1] - x_c[1]
    lo, hi, back = bounds
    rows_pair = wrench_.pair_cone_rows(mu, l_heel, l_toe, f_min, r_x, lo, hi, r_z, back)
    rows = [(tuple(alg.where(both, list(a2), list(a1))), alg.where(both, b2, b1))
            for (a1, b1), (a2, b2) in zip(sole_cone(imp, robot), rows_pair)]
    return rows, (r_x, r_z), (l_heel, l_toe)


def impedance_control(robot, imp: Impedance, q, qd, support, h, base_ref, foot_ref, w_press,
                      force_press=0.0, blk=None, feet=None, both=None, bounds=(0.0, 1.0, 1.0), x_accel=None):
    """Joint torques (6,) [N m] ordered as q[3:] (left hip, knee, ankle, right hip, knee, ankle).

    support: () 0.0 left constrained / 1.0 right constrained; h: (2, 3) measured wrenches on the feet
    (F_x, F_z, M_y about the foot reference points); base_ref: (x0, xd0, xdd0) each (3,);
    foot_ref: (x, xd, xdd) each (2, 3) for both feet; w_press: () force the unconstrained foot presses with
    while on the ground [N] (see ``pressing_force``). blk, feet: ``dynamics.blocks_s`` and
    ``kinematics.feet_s`` at (q, qd) (arrays or nested lists) if already computed.

    both: () bool or None (False): hold both feet (the walk's double support, docs/controller.md section 11).
    The unconstrained foot is then commanded to stand still like the support foot instead of following its
    impedance law; the wrench both feet must give together is made feasible for the pair
    (``wrench.pair_cone_rows``, its reach's far end scaled by back) and shared between them
    (``wrench.distribute``, the unconstrained foot's share in [lo, hi]), with ``bounds`` = (lo, hi, back)
    (``share_bounds``), and each leg's torque is the one that asks its foot for its share.

    x_accel: None, or (on () bool, a () [m/s^2]): where on, the base's horizontal acceleration command is a
    instead of Eq. (6)'s x row (the DCM baseline, ``recovery.dcm_acceleration``); it gives way like Eq. (6)'s.

    Also returns the base acceleration command a0 (3,) after it gave way to the contact
    (``feasible_base_acceleration``) and ``Support``. Computed entry by entry (``jaxbiped.physics.algebra``)."""
    if blk is None:
        blk = dynamics.blocks_s(robot, q, qd)
    if feet is None:
        feet = kin_.feet_s(robot, q, qd)
    part = alg.stage(dynamics.partition_s(blk, feet, support))
    right = support > 0.5
    both = False if both is None else both

    def pick_u(x):
        return alg.where(right, alg.unstack(x[0]), alg.unstack(x[1]))

    def pick_c(x):
        return alg.where(right, alg.unstack(x[1]), alg.unstack(x[0]))

    a0 = base_acceleration_command(imp, q, qd, *base_ref)
    a0 = [a0[i] for i in range(3)]
    if x_accel is not None:
        a0[0] = jnp.where(x_accel[0], x_accel[1], a0[0])
    h_u = pick_u(h)
    a0, h_u = alg.stage((a0, h_u))
    J_u, J_c = pick_u(feet.J), pick_c(feet.J)
    # a foot held still: its velocity on the compliant ground is damped out
    hold = lambda xd: [-imp.foot_damping[i] * xd[i] for i in range(3)]  # noqa: E731
    xdd_c, xdd_u = hold(pick_c(feet.xd)), hold(pick_u(feet.xd))

    # the three 3x3 matrices the legs' laws solve with, factored once for all their solves
    Ju_f, Jc_f, Pc_f = [alg.Factor3(*f) for f in alg.stage(
        [tuple(alg.factor3(m)) for m in (leg_blocks(J_u)[1], leg_blocks(J_c)[1], part.P_c)])]

    def legs(a0, h_in):
        # h_in: the unconstrained foot's wrench the support law counts on (measured, or its share when held)
        tau_u, qdd_u = swing_torque(imp, part, (pick_u(feet.x), pick_u(feet.xd)), J_u, pick_u(feet.Jdqd), h_u,
                                    pick_u(foot_ref[0]), pick_u(foot_ref[1]), pick_u(foot_ref[2]), a0, w_press,
                                    force_press, Ju_f)
        tau_h, qdd_h = held_torque(part, a0, J_u, pick_u(feet.Jdqd), h_in, xdd_u, Ju_f)
        qdd_u = alg.where(both, qdd_h, qdd_u)
        tau_c, h_c = support_torque(part, a0, qdd_u, J_c, pick_c(feet.Jdqd), h_in, xdd_c, Jc_f, Pc_f)
        return alg.where(both, tau_h, tau_u), tau_c, h_c

    # The rigid-foot law asks the support foot for h_free (with both feet held: both feet together, the other
    # foot's wrench counted as 0); where the ground cannot give it, the base gives way.
    zero = [jnp.zeros_like(h_u[0])] * 3
    _, _, h_free = legs(a0, alg.where(both, zero, h_u))
    h_free = alg.stage(h_free)
    Lam = alg.stage(support_wrench_map(part, J_c, J_u, Jc_f, Ju_f, Pc_f))
    rows, (r_x, r_z), (l_heel, l_toe) = support_rows(imp, robot, both, pick_c(feet.x), pick_u(feet.x), bounds)
    a0, h_star, active = feasible_base_acceleration(imp, rows, Lam, a0, h_free)
    _, h_share_u = wrench_.distribute(h_star, r_x, l_heel, l_toe, bounds[0], bounds[1], r_z)
    h_in = alg.stage(alg.where(both, h_share_u, h_u))
    tau_u, tau_c, h_c = legs(alg.stage(a0), h_in)
    tau_u, tau_c = alg.stage((tau_u, tau_c))
    tau = alg.where(right, tau_u + tau_c, tau_c + tau_u)
    return jnp.stack(tau), jnp.stack(a0), Support(jnp.stack(h_free), jnp.stack(h_c), jnp.stack(h_in), active,
                                                  jnp.stack([Lam[1][1], Lam[2][1]]))


def pd_controller(params: Params, state: State):
    """Joint PD servo. Returns (tau (6,), implicit damping (6,))."""
    pd = params.pd
    tau = pd.kp * (pd.q_ref - state.q[3:])
    return tau, pd.kd


def scheduled_support(gp, t, n_steps, p_ref=None, shift=0.0):
    """Constrained leg by the gait's schedule (1.0 right, 0.0 left): the rear (left) foot before walking, the
    support foot of step k (right for even k) while walking; in the stop transition the last step's support
    (rear) foot until the reference ZMP ``p_ref`` passes the midpoint of the last two footprints, then the
    front foot (without ``p_ref``: the front foot from the end of the walk).

    Why the stop switches at the midpoint: the last step's double support keeps the load on its support (rear)
    foot (the GCIPM's DS ZMP sits there; see ``walk_controller``), and the stop quintic moves the reference ZMP
    from the rear to the front foot (0.28 -> 0.40 m in the first ~70 ms for 4 steps). The lever share moves the
    load with it, and at the midpoint both feet carry half, so the switch hands over a loaded, flat foot and the
    new unconstrained (rear) foot keeps pressing with the same force (the lever share is continuous across the
    switch: the shares of the two feet add up to the weight). For n_steps = 0 the walk ends at step 0's start,
    where the start transition has already put the reference ZMP on the front foot: the front foot at once.
    shift: () [m] how far that midpoint lies ahead of the plan (the footsteps' adjustment, docs/gait.md
    section 6)."""
    t0 = gp.t_hold + gp.t_start
    n = jnp.asarray(n_steps, dtype=t.dtype)
    k = jnp.clip(jnp.floor((t - t0) / gp.T), -1.0, n)
    if p_ref is not None:
        stop_rear = (t >= t0 + n * gp.T) & (n > 0.5) & (p_ref < (n - 0.5) * gp.S + shift)
        k = jnp.where(stop_rear, n - 1.0, k)
    return jnp.where(jnp.mod(k, 2.0) < 0.5, 1.0, 0.0).astype(t.dtype)


def offset_references(channel, ref, cs: CompState, swing_right):
    """The base's and the feet's references with the compensator's offset (cs.u, cs.ud, cs.udd) [m, m/s,
    m/s^2] added along its ``channel`` (docs/compensator.md section 8): the base's height (0, 2), the base's
    horizontal position (1), and with channel 2 the swing foot's height too. ref: the gait's
    ``WalkReference``; swing_right: () bool, the right foot swings. Returns (base_ref, foot_ref): base_ref
    (x0, xd0, xdd0) each (3,) over (x, z, pitch); foot_ref (x, xd, xdd) each [left, right] of (x, z, angle)
    scalars."""
    zero = jnp.zeros_like(ref.base_x)
    ch = channel
    on_x, on_z, on_foot = (ch > 0.5) & (ch < 1.5), (ch < 0.5) | (ch > 1.5), ch > 1.5
    off = [jnp.where(on_x, v, 0.0) for v in (cs.u, cs.ud, cs.udd)]
    offz = [jnp.where(on_z, v, 0.0) for v in (cs.u, cs.ud, cs.udd)]
    base_ref = (jnp.stack([ref.base_x + off[0], ref.base_z + offz[0], ref.base_pitch]),
                jnp.stack([ref.base_xd + off[1], ref.base_zd + offz[1], ref.base_pitchd]),
                jnp.stack([ref.base_xdd + off[2], ref.base_zdd + offz[2], ref.base_pitchdd]))
    lift = [jnp.where(on_foot, v, 0.0) for v in (cs.u, cs.ud, cs.udd)]

    def foot(f, a, b, k, is_swing):  # (x, z, angle) as scalars
        return [getattr(f, a), getattr(f, b) + jnp.where(is_swing, lift[k], 0.0), zero]

    foot_ref = tuple([foot(ref.left, a, b, k, ~swing_right), foot(ref.right, a, b, k, swing_right)]
                     for k, (a, b) in enumerate((("x", "z"), ("xd", "zd"), ("xdd", "zdd"))))
    return base_ref, foot_ref


def walk_controller(params: Params, state: State, feet, wrench, cs: CompState, d, ss, ref=None, blk=None,
                    recovery=True):
    """The paper's impedance controller following the GCIPM walk, its base height offset by the compensator.

    The stop transition (after the last step) moves the load from the rear to the front foot like the start
    transition moves it forward: the last step's double support presses like a transition (w_t, the load stays
    on the support foot where the GCIPM's DS ZMP is), the lever share of the stop moves the load to the front
    foot, ``scheduled_support`` switches the support to the front foot at the midpoint, and the rear foot then
    presses with its lever share alone, down to 0 when standing over the front foot (docs/controller.md
    section 6; the design it replaced: docs/design-notes.md section 4).

    feet: ``kinematics.feet_s`` (or ``feet``) at the state; blk: ``dynamics.blocks_s`` (or ``blocks``) or None;
    wrench: (2, 3) the (filtered) measured foot wrenches; cs: the compensator's state for this step; d: ()
    the measured ZMP deviation and ss: () bool, the single-support gate (recorded only); recovery (static): the
    DCM baseline's law and the step timing's added steps are in the program (``StepConfig.recovery``).
    Returns (tau (6,), support, WalkCommand)."""
    gp = params.gait
    robot = params.robot
    if ref is None:
        ref = gait.walk_reference(gp, state.t, params.walk_steps, state.comp.stride, params.comp.t_lock,
                                   params.comp.t_shift)
    p_ref = ref.base_x - ref.base_xdd * gp.Hz / gp.g  # point-mass ZMP of the base reference
    # Support switching at the schedule, confirmed by contact: the new support foot must carry f_confirm.
    mid_shift = cs.stride.shift + 0.5 * cs.stride.delta  # the last two footprints' midpoint, in the stop
    t_g = ref.phase.t_gait  # the gait's time (the step timing's clock, docs/compensator.md section 13)
    # the walk's length with the steps the step timing added (static: none without the recovery code)
    n_walk = gait.walk_length(params.walk_steps, state.comp.stride if recovery else None, t_g.dtype)
    sched = scheduled_support(gp, t_g, n_walk, p_ref, mid_shift)
    fz_new = jnp.where(sched > 0.5, wrench[1][1], wrench[0][1])
    support = jnp.where(fz_new > params.imp.f_confirm, sched, state.support)
    base_ref, foot_ref = offset_references(params.comp.channel, ref, cs, state.support < 0.5)
    right = support > 0.5
    x_c = jnp.where(right, feet.x[1][0], feet.x[0][0])
    x_u = jnp.where(right, feet.x[0][0], feet.x[1][0])
    u_ds = (ref.phase.tau - gp.Ts) / jnp.maximum(gp.T - gp.Ts, 1e-6)
    in_ds = ref.phase.walking & (ref.phase.support == 0)
    # The last step's double support leads into the stop, not into another step: its landing foot presses
    # like in the transitions (max(w_t, lever share), = w_t there since the GCIPM's DS ZMP sits on the support
    # foot) instead of taking f_transfer of the weight by the end of DS (docs/controller.md section 5).
    last_ds = in_ds & (ref.phase.step_index >= n_walk - 1.0)
    # In the stop, once the front foot is constrained, the rear foot presses with its lever share alone (no w_t
    # floor): the stop quintic's reference ZMP overshoots to ~3 cm behind the front toe (x - xdd/omega^2, the
    # base decelerating), and w_t = 30 N on the rear foot would put the front foot's ZMP ~2 cm beyond its toe
    # (measured: it tipped 0.17 rad). Standing at rest over the front foot the share is 0: the rear foot rests
    # on the ground, unloaded.
    stopping = t_g >= gp.t_hold + gp.t_start + n_walk * gp.T
    stop_front = stopping & (support == scheduled_support(gp, t_g, n_walk))
    # Both feet held in double support (imp.hold_both; docs/controller.md section 11)
    weight = robot.total_mass * robot.gravity
    fz_u = jnp.where(right, wrench[0][1], wrench[1][1])
    both, bounds = double_support(params.imp, gp, ref.phase, t_g, in_ds, u_ds, last_ds, stop_front, fz_u,
                                  weight)
    # the support decision and the phase's flags, computed once for the many values that depend on them
    support, x_c, x_u, u_ds, both, bounds, last_ds, stop_front = alg.stage(
        (support, x_c, x_u, u_ds, both, bounds, last_ds, stop_front))
    w_press = pressing_force(params.imp, weight, ref.phase.walking & ~last_ds, ref.phase.support == 0, u_ds, x_c,
                             x_u, p_ref, ref.phase.tau, w_min=jnp.where(stop_front, 0.0, params.imp.w_t))
    # The DCM baseline (comp.dcm): the base's horizontal acceleration from capture-point feedback on the ZMP,
    # clipped to the support: the support sole in single support, both soles otherwise.
    x_accel = None
    if recovery:
        _, l_heel, l_toe, _ = sole_limits(params.imp, robot)
        single = ref.phase.support > 0
        lo = jnp.where(single, x_c, jnp.minimum(x_c, x_u)) - l_heel
        hi = jnp.where(single, x_c, jnp.maximum(x_c, x_u)) + l_toe
        x_accel = (params.comp.dcm > 0.5,
                   recovery_.dcm_acceleration(params.comp, recovery_.lip_omega(gp), state.q[0], state.qd[0],
                                              base_ref[0][0], base_ref[1][0], base_ref[2][0], lo, hi))
    tau, a0, sup = impedance_control(robot, params.imp, state.q, state.qd, support, wrench, base_ref,
                                     foot_ref, w_press, force_press=in_ds.astype(w_press.dtype), blk=blk,
                                     feet=feet, both=both, bounds=bounds,
                                     x_accel=x_accel)
    return tau, support, WalkCommand(base_ref[0], a0, support, cs.u, cs.udd, cs.mode, d, ss.astype(a0.dtype),
                                     sup.h_free, sup.h_req, sup.h_u_req, jnp.asarray(sup.active, a0.dtype),
                                     both.astype(a0.dtype), cs.stride.delta, sup.dh_dz)


class Control(NamedTuple):
    """The controller's output at one step: tau (6,) joint torques within the limits [N m]; kd: 6 joint
    dampings it adds, integrated implicitly [N m s/rad]; support: () the constrained leg after this step's
    switch; h_filt: (2, 3) the filtered foot wrenches (its force sensors' state); cmd: ``WalkCommand``."""

    tau: jax.Array
    kd: list
    support: jax.Array
    h_filt: jax.Array
    cmd: WalkCommand


def control(kind, dt, params: Params, state: State, feet, blk, wrench, cs: CompState, ref, d, ss, trailing=0,
            recovery=True):
    """The controller ``kind`` ("walk": ``walk_controller``; "pd": ``pd_controller``, static) at one step:
    its force sensors low-pass filter the measured foot wrenches (2, 3) [N, N m] (``imp.tau_filter``), then
    the torques are computed and clipped at ``robot.torque_limit``. feet, blk: ``kinematics.feet_s`` and
    ``dynamics.blocks_s`` at the state; cs: the compensator's state for this step; ref: the gait's
    ``WalkRef`` at t; d, ss: the compensator's measured deviation and gate (recorded); trailing: batch axes
    at the end of every array (1 in the batch-last step); recovery (static): see ``walk_controller``. Returns
    ``Control``."""
    alpha = dt / (params.imp.tau_filter + dt)
    h_filt = state.h_filt + alpha * (wrench - state.h_filt)
    q = state.q
    if kind == "pd":
        tau, kd = pd_controller(params, state)
        z = jnp.zeros_like(q[0])  # (shapes built from q's entries: also right for a batch-last step)
        z3 = alg.stack([0.0] * 3, z)
        cmd = WalkCommand(z3, z3, state.support, z, z, z, d, ss.astype(q.dtype), z3, z3, z3, z, z, z,
                          alg.stack([0.0] * 2, z))
        support = state.support
    else:
        tau, support, cmd = walk_controller(params, state, feet, alg.unstack(h_filt, trailing), cs, d, ss, ref, blk,
                                            recovery)
        kd = [0.0] * 6
    limit = params.robot.torque_limit
    return Control(jnp.clip(tau, -limit, limit), kd, support, h_filt, cmd)
