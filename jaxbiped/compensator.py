"""Pure math of the paper's on-line ZMP compensator (Sec. 4.2), as corrected in gcipm-notes.md sections 4-5.

All functions are elementwise jnp code: jit/vmap/grad-safe, no Python branching on traced values.
SI units throughout (m, s, kg, N). The simulator's state machine (trigger, hold, return) lives elsewhere.
"""
from __future__ import annotations

import jax.numpy as jnp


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
    Tr = jnp.where(Tr > 0, Tr, 1.0)  # guard: Tr <= 0 is invalid input; avoid inf/NaN (and NaN gradients)
    T2, T3 = Tr * Tr, Tr * Tr * Tr
    zero = jnp.zeros_like(u0)
    cubic = (u0, v0, -(3 * u0 + 2 * v0 * Tr) / T2, (2 * u0 + v0 * Tr) / T3, zero, zero)
    quintic = (u0, v0, 0.5 * a0,
               -(20 * u0 + 12 * v0 * Tr + 3 * a0 * T2) / (2 * T3),
               (30 * u0 + 16 * v0 * Tr + 3 * a0 * T2) / (2 * T3 * Tr),
               -(12 * u0 + 6 * v0 * Tr + a0 * T2) / (2 * T3 * T2))
    is5 = order > 4.0
    return jnp.stack([jnp.where(is5, q, c) for q, c in zip(quintic, cubic)], axis=-1)


def return_poly_eval(coeffs, t, Tr):
    """Evaluate the return path: (u [m], ud [m/s], udd [m/s^2]) at time t [s] since the trigger.

    coeffs: (..., 6) from return_poly_coeffs; t, Tr broadcast with coeffs[..., 0].
    Clamped: t >= Tr gives (0, 0, 0); t < 0 gives the polynomial's value at t = 0 (u0, v0, 2 c2).
    """
    c = [coeffs[..., i] for i in range(6)]
    tc = jnp.where(t < 0.0, 0.0, jnp.where(t > Tr, Tr, t))  # not jnp.clip: its gradient is 1/2 at t = 0
    u = c[0] + tc * (c[1] + tc * (c[2] + tc * (c[3] + tc * (c[4] + tc * c[5]))))
    ud = c[1] + tc * (2 * c[2] + tc * (3 * c[3] + tc * (4 * c[4] + tc * 5 * c[5])))
    udd = 2 * c[2] + tc * (6 * c[3] + tc * (12 * c[4] + tc * 20 * c[5]))
    done = t >= Tr
    return jnp.where(done, 0.0, u), jnp.where(done, 0.0, ud), jnp.where(done, 0.0, udd)
