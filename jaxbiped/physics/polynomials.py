"""Boundary polynomials shared by the gait's start/stop transitions, the compensator's return path and the
push's ramps (docs/compensator.md section 4, docs/gait.md section 4).

Every function is elementwise jnp code on scalars of any layout (a per-run () or a batch (batch,)): the
coefficients are a tuple of 6 arrays, c[i] multiplying t^i.
"""
from __future__ import annotations

import jax.numpy as jnp


def smoothstep(u):
    """C1 step 0 -> 1 on u in [0, 1] (clamped outside), and its derivative: 3u^2 - 2u^3, 6u(1 - u)."""
    u = jnp.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u), 6.0 * u * (1.0 - u)


def return_coeffs(u0, v0, a0, Tr, order):
    """The 6 coefficients of the return path u(t) = sum_i c_i t^i from (u0 [m], v0 [m/s], a0 [m/s^2]) at t = 0
    to rest at t = Tr [s] (> 0), docs/compensator.md section 4. order: data, 3.0 (cubic: u(0) = u0,
    u'(0) = v0, u(Tr) = u'(Tr) = 0; c4 = c5 = 0, a0 unused) or 5.0 (quintic: also u''(0) = a0,
    u''(Tr) = 0); values > 4 select the quintic. Tr <= 0 is invalid input and is replaced by 1 (no inf or NaN,
    also in gradients)."""
    Tr = jnp.where(Tr > 0, Tr, 1.0)
    T2, T3 = Tr * Tr, Tr * Tr * Tr
    cubic = (u0, v0, -(3 * u0 + 2 * v0 * Tr) / T2, (2 * u0 + v0 * Tr) / T3, 0.0, 0.0)
    quintic = (u0, v0, 0.5 * a0,
               -(20 * u0 + 12 * v0 * Tr + 3 * a0 * T2) / (2 * T3),
               (30 * u0 + 16 * v0 * Tr + 3 * a0 * T2) / (2 * T3 * Tr),
               -(12 * u0 + 6 * v0 * Tr + a0 * T2) / (2 * T3 * T2))
    is5 = order > 4.0
    return tuple(jnp.where(is5, q, c) for q, c in zip(quintic, cubic))


def return_eval(c, t, Tr):
    """(u [m], ud [m/s], udd [m/s^2]) of the path with coefficients c (6) at time t [s] since its start.
    Clamped: t >= Tr gives (0, 0, 0); t < 0 the value at t = 0 (u0, v0, 2 c2)."""
    tc = jnp.where(t < 0.0, 0.0, jnp.where(t > Tr, Tr, t))  # not jnp.clip: its gradient is 1/2 at t = 0
    u = c[0] + tc * (c[1] + tc * (c[2] + tc * (c[3] + tc * (c[4] + tc * c[5]))))
    ud = c[1] + tc * (2 * c[2] + tc * (3 * c[3] + tc * (4 * c[4] + tc * 5 * c[5])))
    udd = 2 * c[2] + tc * (6 * c[3] + tc * (12 * c[4] + tc * 20 * c[5]))
    done = t >= Tr
    return jnp.where(done, 0.0, u), jnp.where(done, 0.0, ud), jnp.where(done, 0.0, udd)


def return_peak(c, Tr, n=12):
    """The largest |u| [m] of the path with coefficients c (6) over [0, Tr] [s], sampled at the n times
    k Tr / n, k = 0..n-1 (u(Tr) = 0; the braking-aware trigger, docs/compensator.md section 5). With n = 12 the
    sampled peak of a rising return is within about 1 % of the true one."""
    peak = jnp.abs(c[0])
    for k in range(1, n):
        t = Tr * (k / n)
        peak = jnp.maximum(peak, jnp.abs(c[0] + t * (c[1] + t * (c[2] + t * (c[3] + t * (c[4] + t * c[5]))))))
    return peak


def return_poly_coeffs(u0, v0, a0, Tr, order):
    """``return_coeffs`` as one array: shape broadcast(inputs) + (6,), [..., i] multiplies t^i."""
    u0, v0, a0, Tr, order = jnp.broadcast_arrays(*(jnp.asarray(x) for x in (u0, v0, a0, Tr, order)))
    return jnp.stack(return_coeffs(u0, v0, a0, Tr, order), axis=-1)


def return_poly_eval(coeffs, t, Tr):
    """``return_eval`` of coefficients given as an array (..., 6)."""
    return return_eval([coeffs[..., i] for i in range(6)], t, Tr)
