"""Modified GCIPM gait (paper Sec. 4.1) with the corrections of docs/gait.md.

Two-mass model: base mass M at constant height Hz, swing-leg mass m.  X(t) is the base x relative to the
current support foot (docs/gait.md section 1), obeying Eq. (8)  Xdd - w^2 X = F(t).  Everything is pure jnp: jit/vmap/grad
safe, branch-free (jnp.where), SI units, all quantities scalars (shape ()) unless stated.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxbiped.params import GaitParams, Stride
from jaxbiped.physics.algebra import stage
from jaxbiped.physics.elementary import exponential, sin_cos
from jaxbiped.physics.polynomials import return_coeffs, return_eval


class GcipmConstants(NamedTuple):
    w: jax.Array      # sqrt(g/Hz) [1/s]
    wf: jax.Array     # pi/Ts [rad/s]
    beta: jax.Array   # m/(M Hz) [1/m]
    eta: jax.Array    # eta1 + eta3 [m] (= paper's eta under approximate forcing)
    eta1: jax.Array   # cos(wf t) amplitude of the SS particular solution [m]
    eta3: jax.Array   # cos(3 wf t) amplitude [m] (0 under approximate forcing)
    kap: jax.Array    # beta g S / w^2 [m], DS particular solution is -kap
    Delta: jax.Array  # kap - eta [m]


def gcipm_constants(gp: GaitParams) -> GcipmConstants:
    """Constants of docs/gait.md section 1 (approximate forcing) and section 3 (exact forcing)."""
    e = gp.exact_forcing
    w2 = gp.g / gp.Hz
    wf = jnp.pi / gp.Ts
    wf2 = wf * wf
    beta = gp.m / (gp.M * gp.Hz)
    eta1 = beta * gp.S * (gp.g + e * 1.25 * gp.hf * wf2) / (w2 + wf2)
    eta3 = e * 0.75 * beta * gp.S * gp.hf * wf2 / (w2 + 9.0 * wf2)
    eta = eta1 + eta3
    kap = beta * gp.g * gp.S / w2
    return GcipmConstants(jnp.sqrt(w2), wf, beta, eta, eta1, eta3, kap, kap - eta)


def periodic_state(gp: GaitParams):
    """Unique periodic initial state (X0* [m], V0* [m/s]) in the support-foot frame (docs/gait.md section 2).

    Solves X(0) = X(T) - S, Xd(0) = Xd(T); with eta -> eta1 + eta3 under exact forcing (sec. 3).
    """
    c = gcipm_constants(gp)
    w, tau_ds = c.w, gp.T - gp.Ts
    sh_half = jnp.sinh(0.5 * w * gp.T)
    X0 = -0.5 * gp.S - c.Delta * jnp.cosh(0.5 * w * gp.Ts) * jnp.sinh(0.5 * w * tau_ds) / sh_half
    V0 = (-w * (X0 - c.eta) * jnp.cosh(0.5 * w * gp.T) / sh_half
          - w * c.Delta * jnp.sinh(w * tau_ds) / (2.0 * sh_half * sh_half))
    return X0, V0


def initial_base_x(gp: GaitParams):
    """Standing base x [m] before walking, relative to step 0's support (right) foot at x = 0 (left foot at -S).

    x_init = X0* - V0* t_start / 2: the start quintic from rest there reaches the periodic state (X0*, V0*) with
    mean speed V0*/2, so it accelerates smoothly forward without the backward swing (and rear-heel ZMP) that a
    start from the footprints' midpoint -S/2 needs.  The simulator builds its initial standing pose from it.
    """
    X0, V0 = periodic_state(gp)
    return X0 - 0.5 * V0 * gp.t_start


def final_base_x(gp: GaitParams, n_steps):
    """Standing base x [m] after the stop transition: x_T + v_T t_stop / 2, with the end-of-walk state
    x_T = n S + X0*, v_T = V0* (the same formula holds for n_steps = 0, where the walk ends at step 0's start).
    """
    X0, V0 = periodic_state(gp)
    return jnp.asarray(n_steps, dtype=X0.dtype) * gp.S + X0 + 0.5 * V0 * gp.t_stop


def _cos13(wf, tau):
    """cos, sin of wf*tau and 3*wf*tau from one sin/cos pair (XLA CPU duplicates transcendental ops)."""
    sn, cs = sin_cos(wf * tau)
    return cs, sn, cs * (4.0 * cs * cs - 3.0), sn * (3.0 - 4.0 * sn * sn)


def base_in_step(gp: GaitParams, tau, X0, V0):
    """Closed-form base motion within one step, relative to the support foot (docs/gait.md sections 1 and 3).

    Args: tau time in step [s], in [0, T]; X0 [m], V0 [m/s] initial state at tau = 0.
    Returns (X [m], Xd [m/s], Xdd [m/s^2]); SS for tau <= Ts, DS after.  Satisfies Xdd - w^2 X = F(tau).
      SS: X = (X0-eta) cosh(w tau) + (V0/w) sinh(w tau) + eta1 cos(wf tau) + eta3 cos(3 wf tau)
      DS: X = (X0-eta) cosh(w tau) + (V0/w) sinh(w tau) + Delta cosh(w (tau-Ts)) - kap
    (the sec. 1 exponential form with C3, C4 rewritten in cosh/sinh; identical for wf Ts = pi).
    """
    c = gcipm_constants(gp)
    w, wf = c.w, c.wf
    a = X0 - c.eta
    # the exponentials and the sine and cosine, staged: each of the three outputs uses all of them
    ep, ed, (cs, sn, c3, s3) = stage((exponential(w * tau), exponential(w * (tau - gp.Ts)), _cos13(wf, tau)))
    ch, sh = 0.5 * (ep + 1.0 / ep), 0.5 * (ep - 1.0 / ep)
    hom, homd = a * ch + V0 / w * sh, w * a * sh + V0 * ch
    xs = hom + c.eta1 * cs + c.eta3 * c3
    xsd = homd - wf * (c.eta1 * sn + 3.0 * c.eta3 * s3)
    xsdd = w * w * hom - wf * wf * (c.eta1 * cs + 9.0 * c.eta3 * c3)
    chd, shd = 0.5 * (ed + 1.0 / ed), 0.5 * (ed - 1.0 / ed)
    xd_ = hom + c.Delta * chd - c.kap
    xdd_ = homd + w * c.Delta * shd
    xddd = w * w * (hom + c.Delta * chd)
    ss = tau <= gp.Ts
    return jnp.where(ss, xs, xd_), jnp.where(ss, xsd, xdd_), jnp.where(ss, xsdd, xddd)


def forcing(gp: GaitParams, tau):
    """F(tau) of Eq. (8) [m/s^2] at time in step tau [s].

    SS exact (docs/gait.md section 3): -beta S [(g + 5/4 hf wf^2) cos(wf tau) + 3/4 hf wf^2 cos(3 wf tau)];
    SS approximate (paper): -beta g S cos(wf tau); DS (both): beta g S.
    """
    c = gcipm_constants(gp)
    e, k2 = gp.exact_forcing, gp.hf * c.wf * c.wf
    cs, _, c3, _ = _cos13(c.wf, tau)
    fss = -c.beta * gp.S * ((gp.g + e * 1.25 * k2) * cs + e * 0.75 * k2 * c3)
    return jnp.where(tau <= gp.Ts, fss, c.beta * gp.g * gp.S)


def swing_foot(gp: GaitParams, tau):
    """Swing foot relative to the support foot (paper Sec. 4.1): (x, z [m], xd, zd [m/s], xdd, zdd [m/s^2]).

    SS (tau <= Ts): x = -S cos(wf tau), z = hf/2 (1 - cos(2 wf tau)); DS: (S, 0), at rest.
    """
    wf = jnp.pi / gp.Ts
    sn, cs = stage(sin_cos(wf * tau))  # staged: every output uses them
    c2, s2 = 2.0 * cs * cs - 1.0, 2.0 * sn * cs
    ss = tau <= gp.Ts
    z0 = jnp.zeros_like(cs)
    x = jnp.where(ss, -gp.S * cs, gp.S)
    z = jnp.where(ss, 0.5 * gp.hf * (1.0 - c2), z0)
    xd = jnp.where(ss, gp.S * wf * sn, z0)
    zd = jnp.where(ss, gp.hf * wf * s2, z0)
    xdd = jnp.where(ss, gp.S * wf * wf * cs, z0)
    zdd = jnp.where(ss, 2.0 * gp.hf * wf * wf * c2, z0)
    return x, z, xd, zd, xdd, zdd


def smoothstep5(u):
    """The quintic smoothstep s(u) = u^3 (10 - 15 u + 6 u^2) on u clipped to [0, 1], with s'(u) and s''(u):
    0 to 1 with zero slope and curvature at both ends."""
    u = jnp.clip(u, 0.0, 1.0)
    s = u * u * u * (10.0 + u * (-15.0 + 6.0 * u))
    ds = 30.0 * u * u * (1.0 - u) * (1.0 - u)
    dds = 60.0 * u * (1.0 - u) * (1.0 - 2.0 * u)
    return s, ds, dds


def stride_at(st: Stride, k):
    """(shift, delta, prev) [m] of the footsteps' adjustment ``st`` at step k (docs/gait.md section 6): once
    the walk is past the step delta belongs to (k > st.k), delta is folded into shift (the foot it moved is
    now the support foot) and becomes prev."""
    new = k > st.k + 0.5
    return (jnp.where(new, st.shift + st.delta, st.shift), jnp.where(new, 0.0, st.delta),
            jnp.where(new, st.delta, st.prev))


def walk_length(n_steps, stride: Stride | None = None, dtype=None):
    """The walk's number of steps: the planned ``n_steps`` plus the steps the step timing added while the last
    one could not capture the DCM (``stride.extra``, docs/compensator.md section 13; none without a stride)."""
    n = jnp.asarray(n_steps, dtype=dtype)
    return n if stride is None else n + stride.extra.astype(n.dtype)


def warp(v, a, rate, rate_d):
    """A velocity v and acceleration a along the gait's time, seen in real time when the gait's clock runs at
    ``rate`` (d t_gait / dt) changing at ``rate_d`` [1/s]: (v rate, a rate^2 + v rate_d)."""
    return v * rate, a * rate * rate + v * rate_d


def moved_swing_foot(gp: GaitParams, tau, prev, delta, stride: Stride | None = None):
    """The swing foot relative to the support foot (``swing_foot``'s six values) when it lifted off ``prev``
    behind its plan and lands ``delta`` beyond it [m], blended over the single support by ``smoothstep5``
    (docs/gait.md section 6), at the rate of the step timing's clock (``stride``; None: the nominal timing)."""
    fx, fz, fxd, fzd, fxdd, fzdd = swing_foot(gp, tau)
    sw, dsw, ddsw = smoothstep5(tau / gp.Ts)
    fx = fx - prev * (1.0 - sw) + delta * sw
    fxd = fxd + (prev + delta) * dsw / gp.Ts
    fxdd = fxdd + (prev + delta) * ddsw / (gp.Ts * gp.Ts)
    if stride is not None:
        fxd, fxdd = warp(fxd, fxdd, stride.rate, stride.rate_d)
        fzd, fzdd = warp(fzd, fzdd, stride.rate, stride.rate_d)
    return fx, fz, fxd, fzd, fxdd, fzdd


class FootRef(NamedTuple):
    """Sole-centre point of one foot, world frame (z = 0 on the ground) [m, m/s, m/s^2]."""
    x: jax.Array
    z: jax.Array
    xd: jax.Array
    zd: jax.Array
    xdd: jax.Array
    zdd: jax.Array


class PhaseInfo(NamedTuple):
    support: jax.Array     # int32: 0 double support (incl. start/stop/standing), 1 right SS (left swings), 2 left SS
    step_index: jax.Array  # float: current step k, clipped to [0, max(n-1, 0)] outside the walking phase
    tau: jax.Array         # time in step [s]; 0 before walking, T after (0 if n_steps = 0)
    gait_phase: jax.Array  # ((k + tau/T)/2) mod 1 in [0,1): 0 = step 0 (left swing) starts, 0.5 = right swing starts
    walking: jax.Array     # bool: t0 <= t < t0 + n_steps*T, t0 = t_hold + t_start
    t_gait: jax.Array      # the gait's time [s]: t, plus the clock's advance of the step timing (``Stride.clock``)


class WalkRef(NamedTuple):
    """Reference at one time, world frame; every leaf has shape () (add batch axes with vmap)."""
    base_x: jax.Array
    base_xd: jax.Array
    base_xdd: jax.Array
    base_z: jax.Array
    base_zd: jax.Array
    base_zdd: jax.Array
    base_pitch: jax.Array
    base_pitchd: jax.Array
    base_pitchdd: jax.Array
    left: FootRef
    right: FootRef
    phase: PhaseInfo


def with_transitions(gp: GaitParams, t, t0, t_end, before, walking, xs, vs, acc):
    """The base's (x, xd, xdd) [m, m/s, m/s^2] at time t [s]: the walk's (xs, vs, acc) while walking, else the
    start or stop transition's. The transitions are quintics to/from rest at ``rest`` (the start one runs in
    reversed time s = t0 - t, so it is at rest for s >= t_start, i.e. during the hold). The rest points lie
    half a transition at the boundary speed behind / ahead of the boundary state: start X0* - V0* t_start/2,
    stop x_T + v_T t_stop/2. before: () bool, t < t0 (the walk's start); t_end [s]: the walk's end."""
    rev = jnp.where(before, -1.0, 1.0)
    s = jnp.where(before, t0 - t, t - t_end)
    Tr = jnp.where(before, gp.t_start, gp.t_stop)
    rest = xs + 0.5 * rev * vs * Tr
    u, ud, udd = return_eval(stage(return_coeffs(xs - rest, rev * vs, acc, Tr, 5.0)), s, Tr)
    return jnp.where(walking, xs, rest + u), jnp.where(walking, vs, rev * ud), jnp.where(walking, acc, udd)


def walk_reference(gp: GaitParams, t, n_steps, stride: Stride | None = None, t_lock=0.0, t_shift=1.0) -> WalkRef:
    """Whole walk at time t [s]: standing hold, start transition, n_steps GCIPM steps, stop transition, standing.

    n_steps: integer-valued number of steps, a float (or int) scalar; may be traced (sweeps can vmap over it).
    Timeline (t0 = t_hold + t_start is the start of step 0; left foot at -S, right at 0 until then):
      t < t_hold: standing still at x_init = initial_base_x(gp) (also for t < 0);
      [t_hold, t0): double-support start transition, a quintic from rest (x_init, 0, 0) to the periodic state
        (X0*, V0*, Xdd(0)); the base only moves forward and its point-mass ZMP stays inside the feet;
      step k on [t0 + kT, t0 + (k+1)T): SS for Ts then DS, support foot at k S (right for even k, left for odd k),
        the swing foot moving from (k-1) S to (k+1) S; base x = k S + X(tau) in closed form from (X0*, V0*) every
        step (never integrated: the orbit is unstable, docs/gait.md section 2);
      [t_end, t_end + t_stop), t_end = t0 + n_steps T: a quintic stop transition from the end-of-walk state
        (x_T, v_T, a_T) to rest at x_end = x_T + v_T t_stop / 2 (= final_base_x(gp, n_steps)); then standing still.
    Base position, velocity and acceleration are continuous at the transition ends; within the walk position and
    velocity are continuous (the acceleration jumps with F at Ts and at step changes, as in the model).

    stride: the footsteps' adjustment (``Stride``; None: the planned footsteps; its ``extra`` steps lengthen
    the walk, ``walk_length``), t_lock [s]: when the
    adjustment is fixed before touch-down, t_shift [s]: how long the base's path takes to follow it
    (docs/gait.md section 6). The support foot and everything after it lie ``shift`` ahead of the plan; the
    swing foot leaves from where it stood (``prev`` behind its plan) and lands ``delta`` beyond it, blended
    along the single support by ``smoothstep5``; the base's path moves by delta over t_shift from the lock
    (tau = Ts - t_lock) on, into the next step (t_shift <= t_lock + 2 T - Ts), and from then on it is the
    periodic orbit about the moved footsteps.

    The step timing (docs/compensator.md section 13): the walk runs on the gait's time t + ``stride.clock``.
    The swing foot moves at the clock's rate (``warp``), so it lands when the clock says; the base's reference
    is the orbit's point at the gait's time with the orbit's own velocity and acceleration there (a faster
    clock moves where the base should be, not how fast the pendulum swings). Both stay continuous in position
    and velocity; at clock 0 and rate 1 the clock's terms are exact (t + 0, v 1, a 1 1 + v 0).
    """
    t = jnp.asarray(t, dtype=jnp.result_type(gp.T))  # the gait's dtype (a float64 t must not promote a float32 run)
    if stride is not None:
        t = t + stride.clock
    n = walk_length(n_steps, stride, t.dtype)
    t0 = gp.t_hold + gp.t_start
    t_end = t0 + n * gp.T
    before, after = t < t0, t >= t_end
    k = jnp.clip(jnp.floor((t - t0) / gp.T), 0.0, jnp.maximum(n - 1.0, 0.0))
    tau_end = jnp.where(n > 0, gp.T, 0.0)
    tau = jnp.where(before, 0.0, jnp.where(after, tau_end, t - t0 - k * gp.T))
    tau = jnp.clip(tau, 0.0, gp.T)  # rounding guard at step boundaries (both sides agree there)
    # staged (jaxbiped.physics.algebra): the step's index and time feed every output below
    k, tau, before, after = stage((k, tau, before, after))
    walking = ~(before | after)

    # Steps: closed form of docs/gait.md sections 1-3 about support foot k S.  Outside the walk (k, tau) are clipped to the
    # first/last instant, so these are also the boundary states of the start/stop transitions.
    X0, V0 = stage(periodic_state(gp))
    X, Xd, Xdd = stage(base_in_step(gp, tau, X0, V0))
    zero = jnp.zeros_like(t)
    sh, de, pv = (zero, zero, zero) if stride is None else stride_at(stride, k)
    # the base's path moves by delta over t_shift from the lock on (C2: zero rate and curvature at both ends),
    # the previous step's delta (prev) finishing its move within this step
    t_b = jnp.maximum(t_shift, 1e-6)
    tau_l = gp.Ts - t_lock
    sb, dsb, ddsb = smoothstep5((tau - tau_l) / t_b)
    sp, dsp, ddsp = smoothstep5((tau + gp.T - tau_l) / t_b)
    xs = k * gp.S + sh + X + de * sb - pv * (1.0 - sp)
    vs = Xd + (de * dsb + pv * dsp) / t_b
    acc = Xdd + (de * ddsb + pv * ddsp) / (t_b * t_b)
    xs, vs, acc = stage((xs, vs, acc))  # the base's state in the step feeds the transitions' six coefficients
    fx, fz, fxd, fzd, fxdd, fzdd = moved_swing_foot(gp, tau, pv, de, stride)
    bx, bxd, bxdd = with_transitions(gp, t, t0, t_end, before, walking, xs, vs, acc)

    # Feet: support foot at kS on the ground; swing foot kS + relative motion; at rest outside the walk.
    mv = jnp.where(walking, 1.0, 0.0)
    sup = FootRef(k * gp.S + sh, zero, zero, zero, zero, zero)
    swg = FootRef(k * gp.S + sh + fx, fz, mv * fxd, mv * fzd, mv * fxdd, mv * fzdd)
    left_swings = jnp.mod(k, 2.0) < 0.5
    left = FootRef(*(jnp.where(left_swings, a, b) for a, b in zip(swg, sup)))
    right = FootRef(*(jnp.where(left_swings, b, a) for a, b in zip(swg, sup)))

    ss = walking & (tau < gp.Ts)
    support = jnp.where(ss, jnp.where(left_swings, 1, 2), 0).astype(jnp.int32)
    gait_phase = jnp.mod(0.5 * (k + tau / gp.T), 1.0)
    phase = PhaseInfo(support, k, tau, gait_phase, walking, t)
    return WalkRef(bx, bxd, bxdd, zero + gp.Hz, zero, zero, zero, zero, zero, left, right, phase)
