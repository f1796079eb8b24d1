"""The standard push-recovery baselines next to the paper's compensator (docs/compensator.md sections 9-10):
divergent-component-of-motion (capture-point) feedback on the ZMP (Englsberger et al., IROS 2011), and the
capture-point step adjustment (Pratt et al., 2006; Koolen et al., IJRR 2012) that moves the next footstep and
regenerates the gait (docs/gait.md section 6); and the timing law that chooses a step's touch-down time with
its location (Khadiv et al., T-RO 2020; docs/compensator.md sections 12-13), the variant ``step_timing``.

Both read the base as a linear inverted pendulum at the gait's height: omega = sqrt(g / Hz), the DCM
xi = x + xd / omega, and xi' = omega (xi - p) for the ZMP p. Everything is elementwise jnp code on per-run
scalars (any batch layout): jit/vmap/grad-safe. SI units.
"""
from __future__ import annotations

import jax.numpy as jnp

from jaxbiped.params import Compensator, GaitParams, Stride
from jaxbiped.physics import elementary as el
from jaxbiped.physics.gait import base_in_step, gcipm_constants, periodic_state, stride_at, walk_length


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


def capture_offset(c: Compensator, omega, e_xi, t_left, back=None, fwd=None):
    """How far [m] the landing foot moves beyond its plan: the DCM error e_xi [m] predicted at touch-down,
    t_left [s] ahead, with the ZMP on its reference (e = e_xi exp(omega t_left): the predicted DCM minus the
    nominal periodic DCM, so the new foot keeps the nominal offset to the DCM), less a dead zone
    ``c.step_dead`` [m] (sgn(e) max(|e| - step_dead, 0): the undisturbed walk's millimetre errors, amplified
    up to exp(omega Ts) ~ 25 times, do not move its feet), clipped to [-back, fwd] (the leg's reach; default
    ``c.step_back`` and ``c.step_fwd``)."""
    back = c.step_back if back is None else back
    fwd = c.step_fwd if fwd is None else fwd
    e = e_xi * el.exponential(omega * jnp.maximum(t_left, 0.0))
    e = jnp.sign(e) * jnp.maximum(jnp.abs(e) - c.step_dead, 0.0)
    return jnp.clip(e, -back, fwd)


def touchdown_time(c: Compensator, omega, e_xi, t_left, t_min_left, back=None, fwd=None):
    """The time to touch-down [s] of the timing law (docs/compensator.md section 12): the nominal t_left
    while the landing foot can absorb the DCM error predicted at touch-down, e_xi exp(omega t_left), within
    its reach (``fwd`` ahead for e_xi > 0, ``back`` behind; default ``c.step_fwd`` and ``c.step_back``); else
    the time at which the predicted error equals the reach, ln(reach / |e_xi|) / omega, no earlier than
    t_min_left (the least time the rest of the swing can take, ``stride_update``; the foot then lands at its reach
    and the rest of the error is left to the next step). e_xi: () the DCM error against the reference [m]
    (``stride_update``); t_left, t_min_left: () [s]."""
    back = c.step_back if back is None else back
    fwd = c.step_fwd if fwd is None else fwd
    reach = jnp.maximum(jnp.where(e_xi >= 0.0, fwd, back), 1e-9)
    t_fit = el.logarithm(reach / jnp.maximum(jnp.abs(e_xi), 1e-12)) / omega
    return jnp.clip(t_fit, jnp.minimum(t_min_left, t_left), t_left)


def step_plan(c: Compensator, omega, e_xi, t_left, t_min_left, back=None, fwd=None):
    """(time to touch-down [s], landing offset [m]) of the timing law: ``touchdown_time``, and the capture
    point's offset at that time (``capture_offset``: the DCM error predicted at touch-down, less the dead
    zone, within the reach [-back, fwd])."""
    t_td = touchdown_time(c, omega, e_xi, t_left, t_min_left, back, fwd)
    return t_td, capture_offset(c, omega, e_xi, t_td, back, fwd)


def hip_at_touchdown(gp: GaitParams, x_support, x, x_ref):
    """The base's x [m] predicted at the nominal touch-down: the orbit's, X(Ts) ahead of the support foot at
    x_support [m] (``gait.base_in_step``), plus the base's present error against its reference x - x_ref [m]
    (a pushed base ahead of its path stays ahead)."""
    X0, V0 = periodic_state(gp)
    return x_support + base_in_step(gp, gp.Ts, X0, V0)[0] + (x - x_ref)


def timed_reach(x_hip, x_land, reach):
    """(back, fwd) [m]: how far behind and beyond its planned point x_land [m] the landing foot can go when
    it may land up to ``reach`` [m] from the hip at x_hip [m] (``kinematics.step_reach``). Both >= 0."""
    return jnp.maximum(x_land - (x_hip - reach), 0.0), jnp.maximum(x_hip + reach - x_land, 0.0)


def stride_update(c: Compensator, st: Stride, gp: GaitParams, phase, x, xd, x_ref, xd_ref, dt=0.0, reach=0.0,
                  polygon=(-jnp.inf, jnp.inf), n_steps=jnp.inf) -> Stride:
    """One step of the footsteps' adjustment (docs/gait.md section 6) and of the step timing
    (docs/compensator.md sections 12-13). phase: the gait's ``PhaseInfo``; x, xd: () the base's x [m] and
    xd [m/s]; x_ref, xd_ref: its reference (the gait's ``WalkRef``, at the clock's rate); dt: () the time
    step [s]; reach: () how far from the hip the landing foot can land [m]
    (``kinematics.step_reach``); polygon: () (lo, hi) the standing support's extent [m] (both soles);
    n_steps: () the walk's planned number of steps (``Params.walk_steps``).

    The DCM error is the base's against the orbit at the gait's time, e = (x - x_ref) + (xd - xd_ref / rate) /
    omega. With ``c.footstep`` or ``c.timing`` on, while the current step is in single support after
    ``c.t_enable`` (the load has moved onto the support foot, as for the compensator) and before the lock
    (tau <= Ts - c.t_lock), the landing foot's adjustment delta follows the capture point; after the lock it
    is held. At a new step the previous delta is folded into shift (``gait.stride_at``).
    - ``c.footstep`` alone: ``capture_offset`` at the nominal touch-down, within [-c.step_back, c.step_fwd].
    - ``c.timing``: ``step_plan`` chooses the time to touch-down T and the offset together, within the reach
      from the hip predicted at touch-down (``timed_reach``, ``hip_at_touchdown``), the rest of the swing no
      faster than a whole swing of ``c.t_min`` would run it (T >= (Ts - tau) t_min / Ts). The gait's clock
      rate follows (Ts - tau) / T (the swing's gait time left over the real time wanted, within
      [1, Ts / t_min]) with the time constant ``c.t_rate``; after the lock it is held, at most ``c.rate_lock``
      (the base's move onto the moved footstep starts at the lock and runs on the gait's time). In double
      support it ends the double support before the hip outruns the rear (support) foot's reach: (T - tau) / t_ds, with
      t_ds = (x_support + reach - x) / xd, within [1, Ts / t_min] (1 on the nominal walk). The clock
      integrates rate - 1, so every later step inherits the advance. Before the walk (the standing hold and
      the start transition), once the DCM x + xd / omega leaves the standing support ``polygon``, the feet
      cannot hold the robot: the clock runs through what is left of the hold and the start at the rate
      (left + t_start) / (t_min / 2), so that they end within about t_min / 2 and the rear foot's first step
      becomes the recovery step, timed and placed by the law like any other. When the law's landing foot is
      held at its reach in the walk's last step (the DCM error predicted at touch-down beyond the reach by more
      than step_dead), one more step is added (``extra``; ``gait.walk_length``): the walk goes on until a step
      can capture the DCM, and then stops."""
    k = phase.step_index
    shift, delta, prev = stride_at(st, k)
    omega = lip_omega(gp)
    timed = c.timing > 0.5
    single = phase.walking & (phase.support > 0)
    before_lock = phase.tau <= gp.Ts - c.t_lock
    open_ = (((c.footstep > 0.5) | timed) & single & (phase.tau >= c.t_enable) & before_lock)
    e_xi = (x - x_ref) + (xd - xd_ref / st.rate) / omega
    t_left = gp.Ts - phase.tau  # the swing's gait time left (real time at the nominal rate)
    x_support = k * gp.S + shift
    back, fwd = timed_reach(hip_at_touchdown(gp, x_support, x, x_ref), x_support + gp.S, reach)
    t_td, off_timed = step_plan(c, omega, e_xi, t_left, t_left * c.t_min / gp.Ts, back, fwd)
    # the walk's last step cannot capture (its landing offset held at the reach, by more than 1 mm): add a step
    short = jnp.abs(capture_offset(c, omega, e_xi, t_td, jnp.inf, jnp.inf) - off_timed) > 1e-3
    last = k >= walk_length(n_steps, st) - 1.0
    extra = jnp.where(timed & open_ & last & short, jnp.maximum(st.extra, k + 2.0 - n_steps), st.extra)
    off = jnp.where(timed, off_timed, capture_offset(c, omega, e_xi, t_left))
    delta = jnp.where(open_, off, delta)
    # the clock's rate: the law's while open; held (at most rate_lock) from the lock to touch-down; the
    # standing start's; the double support's reach rule; 1 otherwise
    r_law = jnp.clip(t_left / jnp.maximum(t_td, 1e-3), 1.0, gp.Ts / c.t_min)
    # standing: the DCM outside the feet starts the walk now (the rest of the hold and the start at once)
    t0 = gp.t_hold + gp.t_start
    xi = x + xd / omega
    standing = timed & (phase.t_gait < t0) & ((xi > polygon[1]) | (xi < polygon[0]))
    r_start = jnp.clip((t0 - phase.t_gait + gp.t_start) / (0.5 * c.t_min), 1.0, 100.0)
    # double support: ended before the hip outruns the rear (support) foot's reach
    in_ds = phase.walking & (phase.support == 0)
    t_ds = (x_support + reach - x) / jnp.maximum(xd, 1e-3)
    r_ds = jnp.clip((gp.T - phase.tau) / jnp.maximum(t_ds, 1e-3), 1.0, gp.Ts / c.t_min)
    target = jnp.where(timed & open_, r_law, jnp.where(timed & single & ~before_lock,
                                                        jnp.minimum(st.rate, c.rate_lock),
                                                        jnp.where(standing, r_start,
                                                                  jnp.where(timed & in_ds, r_ds, 1.0))))
    rate_d = (target - st.rate) / c.t_rate
    rate = st.rate + dt * rate_d
    rate = jnp.where(jnp.abs(rate - target) < 1e-5, target, rate)  # the tail of the approach ends on the target
    clock = st.clock + dt * (rate - 1.0)
    return Stride(shift, delta, prev, jnp.where(phase.walking, k, st.k), clock, rate, rate_d, extra)
