"""Pure math of the paper's on-line ZMP compensator (Sec. 4.2), as corrected in gcipm-notes.md sections 4-5.

All functions are elementwise jnp code: jit/vmap/grad-safe, no Python branching on traced values.
SI units throughout (m, s, kg, N). The simulator's state machine (trigger, hold, return) lives elsewhere.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxbiped.soa import stage


def f_of_d(a, d0, ds, amax):
    """Saturating C1 acceleration profile f(a) of notes section 4 (paper Fig. 3).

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


def zdd_command(d, x0, SF, SM, d0, ds, amax):
    """Commanded extra base vertical acceleration [m/s^2] (notes section 4 sign rule; replaces Eq. 13).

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
    return -jnp.sign(d) * jnp.sign(x0 * SF - SM) * f_of_d(jnp.abs(d), d0, ds, amax)


def exact_cancel_accel(x_star, SF, SM, m0, x0):
    """Extra base vertical acceleration [m/s^2] that puts the ZMP exactly at x_star [m] (large-signal, ref [9]).

    With SF' = SF + m0 a and SM' = SM + m0 a x0, SM'/SF' = x_star gives a = (x_star SF - SM)/(m0 (x0 - x_star)).
    Singular when x0 == x_star (the base's vertical force has no lever arm about x_star).
    """
    return (x_star * SF - SM) / (m0 * (x0 - x_star))


def return_poly_coeffs(u0, v0, a0, Tr, order):
    """Coefficients of the height return path u(t) = sum_i c_i t^i (notes section 5).

    Args:
      u0 [m], v0 [m/s], a0 [m/s^2]: state of u = z0 - z_nom at the trigger; Tr: return time [s] (> 0).
      order: data, 3.0 (cubic: u(0)=u0, u'(0)=v0, u(Tr)=u'(Tr)=0) or 5.0 (quintic: also u''(0)=a0, u''(Tr)=0).
        Values > 4 select the quintic.
    Returns:
      c, shape broadcast(inputs) + (6,), c[..., i] multiplies t^i; the cubic has c4 = c5 = 0.
    """
    u0, v0, a0, Tr, order = jnp.broadcast_arrays(*(jnp.asarray(x) for x in (u0, v0, a0, Tr, order)))
    return jnp.stack(_return_poly_coeffs_s(u0, v0, a0, Tr, order), axis=-1)


def _return_poly_coeffs_s(u0, v0, a0, Tr, order):
    """``return_poly_coeffs`` as a tuple of the 6 coefficients, elementwise (any layout of the inputs)."""
    Tr = jnp.where(Tr > 0, Tr, 1.0)  # guard: Tr <= 0 is invalid input; avoid inf/NaN (and NaN gradients)
    T2, T3 = Tr * Tr, Tr * Tr * Tr
    cubic = (u0, v0, -(3 * u0 + 2 * v0 * Tr) / T2, (2 * u0 + v0 * Tr) / T3, 0.0, 0.0)
    quintic = (u0, v0, 0.5 * a0,
               -(20 * u0 + 12 * v0 * Tr + 3 * a0 * T2) / (2 * T3),
               (30 * u0 + 16 * v0 * Tr + 3 * a0 * T2) / (2 * T3 * Tr),
               -(12 * u0 + 6 * v0 * Tr + a0 * T2) / (2 * T3 * T2))
    is5 = order > 4.0
    return tuple(jnp.where(is5, q, c) for q, c in zip(quintic, cubic))


def return_poly_eval(coeffs, t, Tr):
    """Evaluate the return path: (u [m], ud [m/s], udd [m/s^2]) at time t [s] since the trigger.

    coeffs: (..., 6) from return_poly_coeffs; t, Tr broadcast with coeffs[..., 0].
    Clamped: t >= Tr gives (0, 0, 0); t < 0 gives the polynomial's value at t = 0 (u0, v0, 2 c2).
    """
    return _return_poly_eval_s([coeffs[..., i] for i in range(6)], t, Tr)


def _return_poly_eval_s(c, t, Tr):
    """``return_poly_eval`` from the 6 coefficients as a sequence (elementwise, any layout)."""
    tc = jnp.where(t < 0.0, 0.0, jnp.where(t > Tr, Tr, t))  # not jnp.clip: its gradient is 1/2 at t = 0
    u = c[0] + tc * (c[1] + tc * (c[2] + tc * (c[3] + tc * (c[4] + tc * c[5]))))
    ud = c[1] + tc * (2 * c[2] + tc * (3 * c[3] + tc * (4 * c[4] + tc * 5 * c[5])))
    udd = 2 * c[2] + tc * (6 * c[3] + tc * (12 * c[4] + tc * 20 * c[5]))
    done = t >= Tr
    return jnp.where(done, 0.0, u), jnp.where(done, 0.0, ud), jnp.where(done, 0.0, udd)


# ---------------------------------------------------------------------------------------------------------------
# The compensator in the loop: parameters, state and one update per simulation step.
# ---------------------------------------------------------------------------------------------------------------

from jaxbiped.model import _f, _pytree_dataclass  # noqa: E402

KINDS = {"none": 0.0, "paper": 1.0, "ref9": 2.0}
TRIGGERS = {"zmp": 0.0, "height": 1.0, "either": 2.0}
ORDERS = (3.0, 5.0)


@_pytree_dataclass
class Compensator:
    """On-line ZMP compensator parameters (every field traced: sweepable, differentiable where continuous).

    kind: () 0 none, 1 the paper's f(d) with a polynomial return, 2 the earlier method of ref. [9]
      (acts only once the ZMP leaves a boundary near the sole's ends, with the base acceleration that puts the
      ZMP back on that boundary, notes section 4; its return uses the same polynomial machinery);
    d0: () dead zone [m]; ds: () saturation distance [m]; amax: () saturation acceleration [m/s^2];
    order: () 3 cubic or 5 quintic return (data: one batch can mix both);
    t_return: () return time Tr [s];
    trigger: () when the return starts: 0 the ZMP is back inside the dead zone (d0, or the boundary for ref [9]),
      1 the height offset reaches h_max, 2 whichever comes first;
    h_max: () height limit of the offset [m];
    d_boundary: () ref. [9]'s boundary, distance from the sole centre [m];
    a_cancel_max: () bound on ref. [9]'s cancelling acceleration [m/s^2] (it is singular when the base is
      above the boundary point, notes section 4);
    f_min: () vertical force on the support foot below which its ZMP is not trusted and nothing acts [N];
    t_enable: () the compensator acts in single support only from this time after the step's start [s]: in
      the first instants the load is still moving onto the new support foot, whose ZMP is at its heel by
      design (the mass is behind it), which is not a disturbance.
    """

    kind: jax.Array
    d0: jax.Array
    ds: jax.Array
    amax: jax.Array
    order: jax.Array
    t_return: jax.Array
    trigger: jax.Array
    h_max: jax.Array
    d_boundary: jax.Array
    a_cancel_max: jax.Array
    f_min: jax.Array
    t_enable: jax.Array


def default_compensator(kind="none") -> Compensator:
    """Notes section 4 dead zone and saturation point for a 20 cm sole (d0 = 4 cm, ds = 9 cm); amax = 1 m/s^2,
    not the notes' 3: with 3 m/s^2 a 15 N push kept |d| > d0 for 0.15 s, the base rose 5 cm at 0.4 m/s and the
    robot fell, while it survives the push uncompensated; 1 m/s^2 gives the paper's ~1.5 cm rise. Quintic
    return over 0.4 s, triggered when the ZMP is back inside d0 or the offset reaches h_max = 1.5 cm,
    whichever comes first (notes section 8: a height limit bounds the rise, the ZMP trigger avoids returning
    while the push still acts). Ref. [9]'s boundary is 2 cm inside the toe (8 cm), its acceleration bounded by
    10 m/s^2."""
    return Compensator(kind=_f(KINDS[kind]), d0=_f(0.04), ds=_f(0.09), amax=_f(1.0), order=_f(5.0),
                       t_return=_f(0.4), trigger=_f(2.0), h_max=_f(0.015), d_boundary=_f(0.08),
                       a_cancel_max=_f(10.0), f_min=_f(20.0), t_enable=_f(0.05))


@_pytree_dataclass
class CompState:
    """u, ud, udd: () base-height offset from the nominal height [m], its rate [m/s] and acceleration [m/s^2];
    mode: () 0 idle, 1 acting (integrating f(d)), 2 returning along the polynomial; t_trig: () return start [s];
    coeffs: (6,) return polynomial in the time since t_trig."""

    u: jax.Array
    ud: jax.Array
    udd: jax.Array
    mode: jax.Array
    t_trig: jax.Array
    coeffs: jax.Array


def initial_comp_state(dtype) -> CompState:
    z = jnp.zeros((), dtype)
    return CompState(z, z, z, z, z, jnp.zeros(6, dtype))


def comp_update(c: Compensator, cs: CompState, t, dt, d, valid, x_c, x0, SF, SM, m0, enable=True) -> CompState:
    """One step of the compensator's state machine; returns the new offset (u, ud, udd) the base tracks.

    t: () time [s]; dt: () step [s]; d: () ZMP of the support foot minus its sole centre (positive toward the
    toe) [m]; valid: () bool, the support foot carries enough load for d to mean something; x_c: () the support
    sole's centre x [m]; x0: () base-mass x
    [m]; SF: () total vertical ground force [N]; SM: () x_zmp * SF [N m] (same origin as x0); m0: () base mass;
    enable: () bool, the compensator may act (the walk is in single support: in double support the rear
    support foot rolls onto its toe by design, which is not a disturbance). When it is off while acting, the
    return starts.

    idle --(|d| > dead zone, kind > 0)--> acting --(trigger)--> returning --(t - t_trig >= Tr)--> idle.
    While acting, udd = command (semi-implicit Euler into ud, u). At the trigger the polynomial starts from
    (u, ud, udd) so the quintic is C2 and the cubic C1 (its acceleration jumps, as the paper shows).
    """
    a = jnp.abs(d)
    is9 = c.kind > 1.5
    on = (c.kind > 0.5) & valid & enable
    a_paper = zdd_command(d, x0, SF, SM, c.d0, c.ds, c.amax)
    # ref [9]: beyond the boundary, the acceleration that puts the ZMP exactly on it; bounded (singular pose)
    x_star = x_c + jnp.sign(d) * c.d_boundary  # the boundary point on d's side
    den = m0 * (x0 - x_star)
    den = jnp.where(jnp.abs(den) < 1e-6, 1e-6, den)
    a9 = jnp.clip((x_star * SF - SM) / den, -c.a_cancel_max, c.a_cancel_max)
    a9 = jnp.where(a > c.d_boundary, a9, 0.0)
    a_cmd = jnp.where(on, jnp.where(is9, a9, a_paper), 0.0)
    dead = jnp.where(is9, c.d_boundary, c.d0)

    idle, acting, returning = cs.mode < 0.5, (cs.mode > 0.5) & (cs.mode < 1.5), cs.mode > 1.5
    start = idle & on & (a > dead)
    act = acting | start
    ud_a = cs.ud + dt * a_cmd
    u_a = cs.u + dt * ud_a
    back = (a <= dead) | ~on
    high = jnp.abs(u_a) >= c.h_max
    trig_kind = jnp.where(c.trigger < 0.5, back, jnp.where(c.trigger < 1.5, high, back | high))
    trig = act & trig_kind & ~start
    # the quintic starts from the acceleration last applied: a_cmd while the gate is open, but when the gate
    # just closed (double support begins) a_cmd is 0 and the base was still accelerating at cs.udd
    # staged (jaxbiped.soa): the branch flags and the polynomial feed every output of the state machine
    u_a, ud_a, a_cmd, on, trig, act = stage((u_a, ud_a, a_cmd, on, trig, act))
    # coefficient by coefficient (the state's coeffs is (6,) per run: its first axis), elementwise throughout
    coeffs_new = _return_poly_coeffs_s(u_a, ud_a, jnp.where(on, a_cmd, cs.udd), c.t_return, c.order)
    coeffs = stage([jnp.where(trig, coeffs_new[i], cs.coeffs[i]) for i in range(6)])
    t_trig = jnp.where(trig, t, cs.t_trig)
    u_r, ud_r, udd_r = stage(_return_poly_eval_s(coeffs, t - t_trig, c.t_return))
    done = returning & (t - t_trig >= c.t_return)
    stay_act = act & ~trig
    u = jnp.where(stay_act, u_a, jnp.where(trig | returning, u_r, 0.0))
    ud = jnp.where(stay_act, ud_a, jnp.where(trig | returning, ud_r, 0.0))
    udd = jnp.where(stay_act, a_cmd, jnp.where(trig | returning, udd_r, 0.0))
    mode = jnp.where(stay_act, 1.0, jnp.where((trig | returning) & ~done, 2.0, 0.0)).astype(cs.mode.dtype)
    zero = jnp.zeros_like(u)
    u, ud, udd = (jnp.where(done, zero, x) for x in (u, ud, udd))
    return CompState(u, ud, udd, mode, t_trig, jnp.stack(coeffs))
