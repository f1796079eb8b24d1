"""The paper's on-line ZMP compensator (Sec. 4.2), with the corrections of docs/compensator.md: what it
measures (the support foot's ZMP deviation d), its command (f(d) with the sign rule, or ref. [9]'s cancelling
acceleration) and its state machine (idle, acting, returning along the cubic or quintic path).

Everything is elementwise jnp code on per-run scalars of any batch layout: jit/vmap/grad-safe, no Python
branching on traced values. SI units (m, s, kg, N).
"""
from __future__ import annotations

import jax.numpy as jnp

from jaxbiped.params import Compensator, CompState
from jaxbiped.physics.algebra import stage
from jaxbiped.physics.polynomials import return_coeffs, return_eval, return_peak


def support_deviation(c: Compensator, support, sole_x, zmp_feet, fz):
    """What the compensator reads (the paper measures the reaction force and moment at the support foot):
    (d, valid, x_c). x_c: () the support sole's centre x [m]; d: () the support foot's own ZMP minus x_c,
    positive toward the toe [m], 0 where not valid; valid: () bool, the support foot carries more than
    ``c.f_min`` [N]. support: () 0.0 left / 1.0 right; sole_x, zmp_feet, fz: per foot (2 entries) [m, m, N]."""
    right = support > 0.5
    x_c = jnp.where(right, sole_x[1], sole_x[0])
    fz_c = jnp.where(right, fz[1], fz[0])
    d = jnp.where(right, zmp_feet[1], zmp_feet[0]) - x_c
    valid = fz_c > c.f_min
    return jnp.where(valid, d, 0.0), valid, x_c


def gate(c: Compensator, phase):
    """() bool: the compensator may act, in single support from ``c.t_enable`` after the step's start (the
    load has moved onto the support foot, whose ZMP sits at its heel by design in the first instants; in double
    support the rear foot rolls onto its toe by design). phase: the gait's ``PhaseInfo``."""
    return (phase.support > 0) & (phase.tau >= c.t_enable)


def f_of_d(a, d0, ds, amax):
    """Saturating C1 acceleration profile f(a) of docs/compensator.md section 3 (paper Fig. 3).

    Args:
      a: |d| >= 0, ZMP deviation magnitude [m], any shape.
      d0: dead-zone half width [m]; ds: saturation distance [m] (ds > d0); amax: saturation value [m/s^2].
    Returns:
      f [m/s^2], same shape: 0 for a <= d0, k(a-d0)^2 up to dm = (d0+ds)/2, amax - k(ds-a)^2 up to ds, amax beyond;
      k = 2 amax/(ds-d0)^2. f and f' are continuous (f' = 0 at d0 and ds, f' = k(ds-d0) at dm).
    Clamping a into [d0, ds] first makes every branch a finite polynomial, so gradients are never NaN and are
    exactly 0 outside (d0, ds).
    """
    k = 2.0 * amax / (ds - d0) ** 2
    dm = 0.5 * (d0 + ds)
    ac = jnp.where(a < d0, d0, jnp.where(a > ds, ds, a))
    rise = k * (ac - d0) ** 2
    fall = amax - k * (ds - ac) ** 2
    return jnp.where(ac <= dm, rise, fall)


def command(d, lever, d0, ds, amax):
    """The paper's command along any channel (docs/compensator.md sections 2 and 8): -sgn(d) sgn(lever) f(|d|)
    [m/s^2], where lever has the sign of the ZMP's sensitivity to the channel's acceleration, so the command
    moves the ZMP toward the sole centre. d: ZMP deviation [m]; d0, ds, amax: see f_of_d."""
    return -jnp.sign(d) * jnp.sign(lever) * f_of_d(jnp.abs(d), d0, ds, amax)


def channel_lever(c: Compensator, x0, SF, SM, m0, x_leg, m_leg):
    """The sign quantity of ``command`` for the channel ``c.channel`` (docs/compensator.md section 8), from
    Eq. (11)'s sums (SF [N], SM [N m] about the frame of x0):
    0 base height: d x_zmp / d zdd_0 = m0 (x0 SF - SM) / SF^2, lever x0 SF - SM;
    1 base horizontal: d x_zmp / d xdd_0 = -m0 z0 / SF < 0 always, lever -1;
    2 base and swing leg height together: m0 (x0 SF - SM) + m_leg (x_leg SF - SM), the swing leg's mass m_leg
      [kg] at x_leg [m] (the midpoint of hip and swing foot) moving with the base."""
    lz = x0 * SF - SM
    both = m0 * lz + m_leg * (x_leg * SF - SM)
    return jnp.where(c.channel < 0.5, lz, jnp.where(c.channel < 1.5, -jnp.ones_like(lz), both))


def whole_body_lever(dh_dz, Fz, My):
    """The sign quantity of the support foot's ZMP sensitivity to the base's vertical acceleration in the
    controller's whole-body model (docs/compensator.md section 2): with the foot's ZMP at -M_y / F_z from its
    reference point on the sole, d x_zmp / d zdd_0 = (M_y dF_z - F_z dM_y) / F_z^2, so the lever is
    M_y dF_z - F_z dM_y. dh_dz: (2,) (dF_z, dM_y) per unit base acceleration [kg, kg m] (``Support.dh_dz``);
    Fz [N], My [N m]: the support foot's measured wrench."""
    return My * dh_dz[0] - Fz * dh_dz[1]


def zdd_command(d, x0, SF, SM, d0, ds, amax):
    """Commanded extra base vertical acceleration [m/s^2] (docs/compensator.md section 2 sign rule; replaces Eq. 13).

    zdd_0,cmd = -sgn(d) * sgn(x0*SF - SM) * f(|d|)

    Args:
      d: x_zmp - x_c, ZMP deviation from the foot centre, positive toward the toe [m].
      x0: base-mass x [m]; SF: sum m_i (zdd_i + g) [N] (> 0); SM: sum m_i(zdd_i+g)x_i - sum m_i xdd_i z_i [N m],
      both about the same frame origin as x0 and x_zmp = SM/SF.
      d0, ds, amax: see f_of_d.
    Since d x_zmp / d zdd_0 = m0 (x0 SF - SM)/SF^2 (Eq. 12), the command always moves the ZMP toward x_c.
    Gradient note: jnp.sign has zero derivative (and sign(0) = 0 gives a zero command); d/dd of the result is
    -sgn(x0 SF - SM) f'(|d|), continuous because f vanishes on |d| <= d0 (d0 > 0), so |d|'s kink at 0 is harmless.
    """
    return command(d, x0 * SF - SM, d0, ds, amax)


def exact_cancel_accel(x_star, SF, SM, m0, x0):
    """Extra base vertical acceleration [m/s^2] that puts the ZMP exactly at x_star [m] (ref. [9],
    docs/compensator.md section 6): with SF' = SF + m0 a and SM' = SM + m0 a x0, SM'/SF' = x_star gives
    a = (x_star SF - SM) / (m0 (x0 - x_star)). Singular when x0 == x_star (the base's vertical force has no
    lever arm about x_star): |m0 (x0 - x_star)| is kept at 1e-6 or more."""
    den = m0 * (x0 - x_star)
    den = jnp.where(jnp.abs(den) < 1e-6, 1e-6, den)
    return (x_star * SF - SM) / den


def comp_update(c: Compensator, cs: CompState, t, dt, d, valid, x_c, x0, SF, SM, m0, enable=True,
                lever=None, brake=True) -> CompState:
    """One step of the compensator's state machine; returns the new offset (u, ud, udd) the base tracks.

    t: () time [s]; dt: () step [s]; d: () ZMP of the support foot minus its sole centre (positive toward the
    toe) [m]; valid: () bool, the support foot carries enough load for d to mean something; x_c: () the support
    sole's centre x [m]; x0: () base-mass x
    [m]; SF: () total vertical ground force [N]; SM: () x_zmp * SF [N m] (same origin as x0); m0: () base mass;
    enable: () bool, the compensator may act (the walk is in single support: in double support the rear
    support foot rolls onto its toe by design, which is not a disturbance). When it closes while acting, the
    command is 0 and, with the ZMP trigger (``trigger`` 0 or 2), the return starts; with the height trigger
    alone (1) the offset keeps its rate until |u| reaches h_max. lever: () the sign quantity of the paper's
    command for the channel (``channel_lever``; default x0 SF - SM, the base's height). brake (static): the
    braking-aware trigger's test is in the program (``StepConfig.refinements``; without it trigger 3 is 0's).

    idle --(|d| > dead zone, kind > 0)--> acting --(trigger)--> returning --(t - t_trig >= Tr)--> idle.
    Triggers (``c.trigger``): 0 the ZMP back in the dead zone (or the gate closed), 1 |u| >= h_max, 2 either,
    3 the ZMP trigger or the return started now would peak at h_max (braking-aware, ``return_peak``).
    While acting, udd = command (semi-implicit Euler into ud, u). At the trigger the polynomial starts from
    (u, ud, udd) so the quintic is C2 and the cubic C1 (its acceleration jumps, as the paper shows).
    """
    a = jnp.abs(d)
    is9 = c.kind > 1.5
    on = (c.kind > 0.5) & valid & enable
    a_paper = command(d, x0 * SF - SM if lever is None else lever, c.d0, c.ds, c.amax)
    # ref [9]: beyond the boundary, the acceleration that puts the ZMP exactly on it; bounded (singular pose)
    x_star = x_c + jnp.sign(d) * c.d_boundary  # the boundary point on d's side
    a9 = jnp.clip(exact_cancel_accel(x_star, SF, SM, m0, x0), -c.a_cancel_max, c.a_cancel_max)
    a9 = jnp.where(a > c.d_boundary, a9, 0.0)
    a_cmd = jnp.where(on, jnp.where(is9, a9, a_paper), 0.0)
    dead = jnp.where(is9, c.d_boundary, c.d0)
    # staged: the command and its gate feed every output below, which a later stage would each recompute them for
    a_cmd, on, a, dead = stage((a_cmd, on, a, dead))

    idle, acting, returning = cs.mode < 0.5, (cs.mode > 0.5) & (cs.mode < 1.5), cs.mode > 1.5
    start = idle & on & (a > dead)
    act = acting | start
    ud_a = cs.ud + dt * a_cmd
    u_a = cs.u + dt * ud_a
    back = (a <= dead) | ~on
    high = jnp.abs(u_a) >= c.h_max
    # the return path if it started now (coefficient by coefficient: the state's coeffs is (6,) per run, its
    # first axis). The quintic starts from the acceleration last applied: a_cmd while the gate is open, but
    # when the gate just closed (double support begins) a_cmd is 0 and the base was still accelerating at cs.udd
    coeffs_new = return_coeffs(u_a, ud_a, jnp.where(on, a_cmd, cs.udd), c.t_return, c.order)
    # the braking-aware height trigger (3): that path would peak at h_max or beyond
    peaks = return_peak(coeffs_new, c.t_return) >= c.h_max if brake else False
    trig_kind = jnp.where(c.trigger < 0.5, back, jnp.where(c.trigger < 1.5, high, jnp.where(
        c.trigger < 2.5, back | high, back | peaks)))
    trig = act & trig_kind & ~start
    # staged (jaxbiped.physics.algebra): the branch flags and the polynomial feed every output of the state machine
    u_a, ud_a, a_cmd, trig, act, coeffs_new = stage((u_a, ud_a, a_cmd, trig, act, coeffs_new))
    coeffs = stage([jnp.where(trig, coeffs_new[i], cs.coeffs[i]) for i in range(6)])
    t_trig = jnp.where(trig, t, cs.t_trig)
    u_r, ud_r, udd_r = stage(return_eval(coeffs, t - t_trig, c.t_return))
    done = returning & (t - t_trig >= c.t_return)
    stay_act = act & ~trig
    u = jnp.where(stay_act, u_a, jnp.where(trig | returning, u_r, 0.0))
    ud = jnp.where(stay_act, ud_a, jnp.where(trig | returning, ud_r, 0.0))
    udd = jnp.where(stay_act, a_cmd, jnp.where(trig | returning, udd_r, 0.0))
    mode = jnp.where(stay_act, 1.0, jnp.where((trig | returning) & ~done, 2.0, 0.0)).astype(cs.mode.dtype)
    zero = jnp.zeros_like(u)
    u, ud, udd = (jnp.where(done, zero, x) for x in (u, ud, udd))
    return CompState(u, ud, udd, mode, t_trig, jnp.stack(coeffs), cs.stride, cs.dh_dz)


def update(c: Compensator, cs: CompState, t, dt, support, contact, phase, x0, m0, x_leg=0.0, m_leg=0.0,
           refinements=True):
    """The compensator's step in the loop: measure d at the support foot (``support_deviation``), gate it to
    single support (``gate``) and advance the state machine (``comp_update``) along its channel
    (``channel_lever``; with ``c.sign_rule`` 1 on the base's height, ``whole_body_lever`` from the controller's
    previous step). contact: the step's ``contact.ContactMeasurement``; phase: the gait's ``PhaseInfo``
    at t; x0: () base-mass x [m]; m0: () base mass [kg]; x_leg, m_leg: () the swing leg's x [m] and mass [kg]
    (channel 2); refinements (static): the braking-aware trigger and the whole-body sign rule are in the
    program (``StepConfig.refinements``). Returns (the new CompState, staged; d (); ss () bool, the gate)."""
    d, valid, x_c = support_deviation(c, support, contact.sole_x, contact.zmp_feet, contact.fz)
    ss = gate(c, phase)
    SF = contact.fz_total
    SM = contact.zmp * SF
    lever = channel_lever(c, x0, SF, SM, m0, x_leg, m_leg)
    if refinements:
        right = support > 0.5
        wb = whole_body_lever(cs.dh_dz, jnp.where(right, contact.W[1][1], contact.W[0][1]),
                              jnp.where(right, contact.W[1][2], contact.W[0][2]))
        use_wb = (c.sign_rule > 0.5) & (c.channel < 0.5) & (jnp.abs(cs.dh_dz[0]) + jnp.abs(cs.dh_dz[1]) > 0)
        lever = jnp.where(use_wb, wb, lever)
    cs = stage(comp_update(c, cs, t, dt, d, valid, x_c, x0, SF, SM, m0, enable=ss, lever=lever,
                           brake=refinements))
    return cs, d, ss
