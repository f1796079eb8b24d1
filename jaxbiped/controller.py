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
  poses, notes 6.4), then tau_c from Eq. (1). With the same h, forward dynamics then returns a_0 = a_0,des
  exactly (tested at round-off). The push is not measured: it is the disturbance.

Weight in double support: the pressing force of the unconstrained foot is w = max(w_t, lever share), where the
lever share is the load that puts the reference's point-mass ZMP x_ref - xdd_ref/omega^2 between the feet
(lever rule). During the GCIPM's own double support the ZMP sits at the support foot and the share is 0, so
w = w_t as in the paper; in the start transition, where the base accelerates over the rear foot, the share
moves the load continuously from the rear to the front foot. The stop transition does the same in the other
direction (see ``jaxbiped.pipeline.walk_controller``): the last step's double support keeps the load on its
support foot (no f_transfer ramp, which leads into a next step), the stop's lever share moves it to the front
foot, the support switches to the front foot at the midpoint (both feet carrying half, the shares continuous
across the switch), and the rear foot then presses with its share alone (floor 0 instead of w_t).

Support switching: the constrained leg is state. It follows the gait's schedule (rear foot until walking
starts, then the support foot of each step, then in the stop the last support foot until the reference ZMP
passes the midpoint of the feet, then the front foot), but only once the new support foot carries more than
``f_confirm`` (confirmed by contact).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxbiped import dynamics
from jaxbiped import kinematics as kin_
from jaxbiped import soa
from jaxbiped.model import _f, _pytree_dataclass


@_pytree_dataclass
class Impedance:
    """Impedance-controller gains (all traced: sweepable and differentiable).

    M0, B0, K0: (3,) base impedance over (x, z, pitch) [kg, N s/m, N/m; kg m^2, N m s/rad, N m/rad];
    Mu, Bu, Ku: (3,) unconstrained-foot impedance over (x, z, angle), same units;
    w_t: () target weight taken by the landing foot [N]; f_confirm: () vertical force that confirms a new
    support foot [N]; f_pressed: () vertical force scale over which the foot counts as pressed [N];
    tau_filter: () time constant of a first-order low-pass filter on the measured foot wrenches [s]; 0 (the
    default) passes them through. A 10 ms filter was tried and did not stabilize the literal Eq. (7) loop;
    the loop is stable with the support-constrained Eq. (7) (see ``support_torque``) and no filter.
    foot_damping: (3,) [1/s] the support foot's commanded task acceleration is -foot_damping * its velocity.
    """

    M0: jax.Array
    B0: jax.Array
    K0: jax.Array
    Mu: jax.Array
    Bu: jax.Array
    Ku: jax.Array
    w_t: jax.Array
    f_confirm: jax.Array
    f_pressed: jax.Array
    tau_filter: jax.Array
    foot_damping: jax.Array
    f_transfer: jax.Array
    transfer_window: jax.Array
    t_release: jax.Array


def default_impedance() -> Impedance:
    """gcipm-notes section 9: base M0 = 14 kg (x, z) and 0.5 kg m^2 (pitch), K0 = 5e3 N/m, B0 = 5e2 N s/m
    (omega = 19 rad/s, zeta = 0.94; pitch gains at the same omega and zeta); swing foot M_u = 2 kg,
    K_u = 2e3 N/m, B_u = 1.3e2 N s/m (omega = 32 rad/s, zeta = 1.0; angle at the same omega and zeta for a
    0.02 kg m^2 apparent inertia); w_t = 30 N (notes: 20-40 N)."""
    return Impedance(
        M0=_f([14.0, 14.0, 0.5]),
        B0=_f([500.0, 500.0, 18.0]),
        K0=_f([5000.0, 5000.0, 180.0]),
        Mu=_f([2.0, 2.0, 0.02]),
        Bu=_f([130.0, 130.0, 1.3]),
        Ku=_f([2000.0, 2000.0, 20.0]),
        w_t=_f(30.0),
        f_confirm=_f(20.0),
        f_pressed=_f(0.5),
        tau_filter=_f(0.0),
        foot_damping=_f([100.0, 100.0, 100.0]),
        f_transfer=_f(0.9),
        transfer_window=_f(0.3),
        t_release=_f(0.001),
    )


def solve3(A, b):
    """Solve a general 3x3 system A x = b (arrays or nested lists) by Cramer's rule (A well conditioned away
    from singular poses). Returns (3,)."""
    return jnp.stack(soa.solve3(A, b))


def base_acceleration_command(imp: Impedance, q, qd, x0_ref, xd0_ref, xdd0_ref):
    """Eq. (6): a_0,des (3,) from the base impedance about its reference (x, z, pitch)."""
    e, ed = q[:3] - x0_ref, qd[:3] - xd0_ref
    return xdd0_ref - (imp.B0 * ed + imp.K0 * e) / imp.M0


def swing_torque(imp, part: dynamics.Partition, foot_u, J_u, Jdqd_u, h_u, x_ref, xd_ref, xdd_ref, a0, w_press,
                 force_press=0.0):
    """Eqs. (4)-(5) for the unconstrained leg. Returns (tau_u, qdd_u it commands), 3 scalars each.

    foot_u: (x, xd) of the foot reference point, each 3 (x, z, angle); J_u: 3 rows of 6 (local Jacobian);
    Jdqd_u: 3; h_u: 3, the measured ground wrench on the foot; refs: 3 each; a0: 3, the base acceleration
    command; w_press: () the force to press with when on the ground [N]; force_press: () 1.0 to press even
    before the sole touches (the gait's double support: the foot must reach the ground, not hover at its
    surface). Arrays or lists of scalars (``jaxbiped.soa``)."""
    x_u, xd_u = foot_u
    e = [x_u[i] - x_ref[i] for i in range(3)]
    ed = [xd_u[i] - xd_ref[i] for i in range(3)]
    # "pressed": smooth in the measured vertical force (no switching chatter, differentiable)
    pressed = jnp.maximum(jnp.clip(h_u[1] / imp.f_pressed, 0.0, 1.0), force_press)
    t_pad = jnp.maximum(-e[1], 0.0)
    f0 = [0.0, pressed * (w_press + imp.Ku[1] * t_pad), 0.0]
    xdd_des = [xdd_ref[i] + (h_u[i] - f0[i] - imp.Bu[i] * ed[i] - imp.Ku[i] * e[i]) / imp.Mu[i] for i in range(3)]
    Jb = [[J_u[i][j] for j in range(3)] for i in range(3)]
    Jl = [[J_u[i][3 + j] for j in range(3)] for i in range(3)]
    qdd_u = soa.stage(soa.solve3(Jl, [xdd_des[i] - soa.dot(Jb[i], a0) - Jdqd_u[i] for i in range(3)]))
    tau_u = soa.vadd(soa.matvec(part.H_u, qdd_u), soa.matvec(part.G_u, a0), soa.matvec(part.D_u, h_u), part.n_u)
    return tau_u, qdd_u


def support_torque_measured(part: dynamics.Partition, a0, qdd_u, h_c, h_u):
    """Eq. (7) literally: the constrained-leg torque (3,) given the MEASURED wrench h_c, via Eq. (3) solved
    for qdd_c and then Eq. (1). Exact for the model, but not used in the loop: Q_c's ankle column carries only
    the foot's inertia, so the commanded ankle acceleration is huge and the foot-ground loop diverges at
    dt = 1 ms on the compliant ground (measured: the support force grows 67 N -> 2 kN in 4 ms)."""
    rhs = soa.vadd(soa.matvec(part.Q_u, qdd_u), soa.matvec(part.R, a0), soa.matvec(part.P_c, h_c),
                   soa.matvec(part.P_u, h_u), part.g)
    qdd_c = soa.solve3(part.Q_c, [-r for r in rhs])
    return jnp.stack(soa.vadd(soa.matvec(part.H_c, qdd_c), soa.matvec(part.G_c, a0), soa.matvec(part.D_c, h_c),
                              part.n_c))


def support_torque(part: dynamics.Partition, a0, qdd_u, J_c, Jdqd_c, h_u, xdd_c=None):
    """Eq. (7) with the support constraint: the constrained foot is held still (its task acceleration is 0),
    which fixes qdd_c = J_leg^-1 (-J_base a0 - Jdot qd); Eq. (3) is then solved for the wrench h_c that the
    ground must supply (P_c = -J_base^T is always invertible), and Eq. (1) gives tau_c. The unconstrained
    foot's measured wrench h_u enters as in the paper. Returns (tau_c, h_c the required wrench), 3 scalars
    each (arguments: arrays or lists of scalars, see ``swing_torque``)."""
    xdd_c = [0.0, 0.0, 0.0] if xdd_c is None else xdd_c
    Jb = [[J_c[i][j] for j in range(3)] for i in range(3)]
    Jl = [[J_c[i][3 + j] for j in range(3)] for i in range(3)]
    qdd_c = soa.stage(soa.solve3(Jl, [xdd_c[i] - soa.dot(Jb[i], a0) - Jdqd_c[i] for i in range(3)]))
    rhs = soa.vadd(soa.matvec(part.Q_c, qdd_c), soa.matvec(part.Q_u, qdd_u), soa.matvec(part.R, a0),
                   soa.matvec(part.P_u, h_u), part.g)
    h_c = soa.stage(soa.solve3(part.P_c, [-r for r in soa.stage(rhs)]))
    tau_c = soa.vadd(soa.matvec(part.H_c, qdd_c), soa.matvec(part.G_c, a0), soa.matvec(part.D_c, h_c), part.n_c)
    return tau_c, h_c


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
    * Standing, start and stop transitions (and the last step's double support, which leads into the stop):
      max(w_min, lever share), the lever share putting the reference's point-mass ZMP p_ref between the feet.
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


def impedance_control(robot, imp: Impedance, q, qd, support, h, base_ref, foot_ref, w_press,
                      force_press=0.0, blk=None, feet=None):
    """Joint torques (6,) [N m] ordered as q[3:] (left hip, knee, ankle, right hip, knee, ankle).

    support: () 0.0 left constrained / 1.0 right constrained; h: (2, 3) measured wrenches on the feet
    (F_x, F_z, M_y about the foot reference points); base_ref: (x0, xd0, xdd0) each (3,);
    foot_ref: (x, xd, xdd) each (2, 3) for both feet; w_press: () force the unconstrained foot presses with
    while on the ground [N] (see ``pressing_force``). blk, feet: ``dynamics.blocks_s`` and
    ``kinematics.feet_s`` at (q, qd) (arrays or nested lists) if already computed. Also returns the base
    acceleration command a0 (3,). Computed entry by entry (``jaxbiped.soa``)."""
    if blk is None:
        blk = dynamics.blocks_s(robot, q, qd)
    if feet is None:
        feet = kin_.feet_s(robot, q, qd)
    part = soa.stage(dynamics.partition_s(blk, feet, support))
    right = support > 0.5

    def pick_u(x):
        return soa.where(right, soa.unstack_like(x[0]), soa.unstack_like(x[1]))

    def pick_c(x):
        return soa.where(right, soa.unstack_like(x[1]), soa.unstack_like(x[0]))

    a0 = base_acceleration_command(imp, q, qd, *base_ref)
    a0 = [a0[i] for i in range(3)]
    h_u, h_c = pick_u(h), pick_c(h)
    a0, h_u = soa.stage((a0, h_u))
    tau_u, qdd_u = swing_torque(imp, part, (pick_u(feet.x), pick_u(feet.xd)), pick_u(feet.J), pick_u(feet.Jdqd),
                                h_u, pick_u(foot_ref[0]), pick_u(foot_ref[1]), pick_u(foot_ref[2]), a0, w_press,
                                force_press)
    # the support foot is commanded to stand still: its velocity on the compliant ground is damped out
    xd_c = pick_c(feet.xd)
    xdd_c = [-imp.foot_damping[i] * xd_c[i] for i in range(3)]
    tau_c, _ = support_torque(part, a0, qdd_u, pick_c(feet.J), pick_c(feet.Jdqd), h_u, xdd_c)
    tau_u, tau_c = soa.stage((tau_u, tau_c))
    tau = soa.where(right, tau_u + tau_c, tau_c + tau_u)
    return jnp.stack(tau), jnp.stack(a0)
