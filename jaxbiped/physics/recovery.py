"""The standard push-recovery baselines next to the paper's compensator (docs/compensator.md sections 9-10):
divergent-component-of-motion (capture-point) feedback on the ZMP (Englsberger et al., IROS 2011), and the
capture-point step adjustment (Pratt et al., 2006; Koolen et al., IJRR 2012) that moves the next footstep and
regenerates the gait (docs/gait.md section 6); and the timing law that chooses a step's touch-down time with
its location (Khadiv et al., T-RO 2020; docs/compensator.md section 12), not yet used by the walk.

Both read the base as a linear inverted pendulum at the gait's height: omega = sqrt(g / Hz), the DCM
xi = x + xd / omega, and xi' = omega (xi - p) for the ZMP p. Everything is elementwise jnp code on per-run
scalars (any batch layout): jit/vmap/grad-safe. SI units.
"""
from __future__ import annotations

import jax.numpy as jnp

from jaxbiped.params import Compensator, GaitParams, Stride
from jaxbiped.physics import elementary as el
from jaxbiped.physics.gait import gcipm_constants, stride_at


def lip_omega(gp: GaitParams):
    """omega = sqrt(g / Hz) [1/s], the gait's pendulum rate: the GCIPM's w (``gait.gcipm_constants``,
    docs/gait.md section 1)."""
    return gcipm_constants(gp).w


def dcm(x, xd, omega):
    """The divergent component of motion xi = x + xd / omega [m] (x [m], xd [m/s])."""
    return x + xd / omega


def dcm_zmp(c: Compensator, omega, p_ref, xi, xi_ref, lo, hi):
    """The DCM law's ZMP [m]: p_cmd = p_ref + (1 + k / omega)(xi - xi_ref), k = ``c.k_dcm`` [1/s], clipped to
    the support [lo, hi] [m]. Unclipped, the pendulum's DCM error then obeys e' = -k e (docs/compensator.md
    section 9)."""
    return jnp.clip(p_ref + (1.0 + c.k_dcm / omega) * (xi - xi_ref), lo, hi)


def dcm_acceleration(c: Compensator, omega, x, xd, x_ref, xd_ref, xdd_ref, lo, hi):
    """The base's horizontal acceleration [m/s^2] the DCM law asks for: the pendulum's, omega^2 (x - p_cmd),
    written about the reference, xdd_ref + omega^2 ((x - x_ref) - (p_cmd - p_ref)) with the reference's
    point-mass ZMP p_ref = x_ref - xdd_ref / omega^2 (so the GCIPM's swing-leg forcing, which p_ref carries,
    is kept). Unclipped this is xdd_ref - k omega e - (omega + k) e' for e = x - x_ref: a PD law on the base
    with stiffness k omega and damping omega + k per unit mass. x, xd, refs: () base x [m], [m/s], [m/s^2];
    lo, hi: () the support's extent [m] (``dcm_zmp``)."""
    p_ref = x_ref - xdd_ref / (omega * omega)
    p = dcm_zmp(c, omega, p_ref, dcm(x, xd, omega), dcm(x_ref, xd_ref, omega), lo, hi)
    return xdd_ref + omega * omega * ((x - x_ref) - (p - p_ref))


def capture_offset(c: Compensator, omega, e_xi, t_left):
    """How far [m] the landing foot moves beyond its plan: the DCM error e_xi [m] predicted at touch-down,
    t_left [s] ahead, with the ZMP on its reference (e = e_xi exp(omega t_left): the predicted DCM minus the
    nominal periodic DCM, so the new foot keeps the nominal offset to the DCM), less a dead zone
    ``c.step_dead`` [m] (sgn(e) max(|e| - step_dead, 0): the undisturbed walk's millimetre errors, amplified
    up to exp(omega Ts) ~ 25 times, do not move its feet), clipped to [-c.step_back, c.step_fwd] (the leg's
    reach)."""
    e = e_xi * el.exponential(omega * jnp.maximum(t_left, 0.0))
    e = jnp.sign(e) * jnp.maximum(jnp.abs(e) - c.step_dead, 0.0)
    return jnp.clip(e, -c.step_back, c.step_fwd)


def stride_update(c: Compensator, st: Stride, gp: GaitParams, phase, x, xd, x_ref, xd_ref) -> Stride:
    """One step of the footsteps' adjustment (docs/gait.md section 6). With ``c.footstep`` on, while the
    current step is in single support after ``c.t_enable`` (the load has moved onto the support foot, as for
    the compensator) and before the lock (tau <= Ts - c.t_lock), the landing foot's
    adjustment delta follows the capture point (``capture_offset`` of the base's DCM error against the
    reference x_ref, xd_ref [m, m/s]); after the lock it is held. At a new step the previous delta is folded
    into shift (``gait.stride_at``). phase: the gait's ``PhaseInfo``; x, xd: () the base's x [m] and
    xd [m/s]."""
    k = phase.step_index
    shift, delta, prev = stride_at(st, k)
    omega = lip_omega(gp)
    open_ = ((c.footstep > 0.5) & phase.walking & (phase.support > 0) & (phase.tau >= c.t_enable)
             & (phase.tau <= gp.Ts - c.t_lock))
    e_xi = (x - x_ref) + (xd - xd_ref) / omega
    delta = jnp.where(open_, capture_offset(c, omega, e_xi, gp.Ts - phase.tau), delta)
    return Stride(shift, delta, prev, jnp.where(phase.walking, k, st.k))


def touchdown_time(c: Compensator, omega, e_xi, t_left, t_min_left):
    """The time to touch-down [s] of the timing law (docs/compensator.md section 12): the nominal t_left
    while the landing foot can absorb the DCM error predicted at touch-down, e_xi exp(omega t_left), within
    its reach (``c.step_fwd`` ahead for e_xi > 0, ``c.step_back`` behind); else the time at which the
    predicted error equals the reach, ln(reach / |e_xi|) / omega, no earlier than t_min_left (the least swing
    the leg tracks less the swing's elapsed time; the foot then lands at its reach and the rest of the error is
    left to the next step). e_xi: () the DCM error against the reference [m] (``stride_update``); t_left,
    t_min_left: () [s]."""
    reach = jnp.maximum(jnp.where(e_xi >= 0.0, c.step_fwd, c.step_back), 1e-9)
    t_fit = el.logarithm(reach / jnp.maximum(jnp.abs(e_xi), 1e-12)) / omega
    return jnp.clip(t_fit, jnp.minimum(t_min_left, t_left), t_left)


def step_plan(c: Compensator, omega, e_xi, t_left, t_min_left):
    """(time to touch-down [s], landing offset [m]) of the timing law: ``touchdown_time``, and the capture
    point's offset at that time (``capture_offset``: the DCM error predicted at touch-down, less the dead
    zone, within the reach)."""
    t_td = touchdown_time(c, omega, e_xi, t_left, t_min_left)
    return t_td, capture_offset(c, omega, e_xi, t_td)
