"""Value tests of jaxbiped.gait against gcipm-notes.md (float64 via conftest)."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbiped.physics import gait
from jaxbiped.params import GaitParams, default_gait
from jaxbiped.physics.gait import (base_in_step, final_base_x, forcing, initial_base_x, swing_foot,
                           walk_reference)

# jitted aliases: eager op-by-op dispatch compiles every primitive separately and dominates the test time
gcipm_constants = jax.jit(gait.gcipm_constants)
periodic_state = jax.jit(gait.periodic_state)
_bis = jax.jit(base_in_step)

VARIANTS = {
    "nominal": {},
    "lipm": dict(m=0.0),
    "single_support": dict(Ts=1.0),
    "other": dict(S=0.15, T=0.7, Ts=0.5, Hz=0.5, hf=0.08, M=12.0, m=3.0),
}


def _np_forcing(p, tau):
    """Independent numpy F(tau) of Eq. (8) (notes sec. 3 exact, or the paper's approximation)."""
    beta, wf = p["m"] / (p["M"] * p["Hz"]), math.pi / p["Ts"]
    if tau > p["Ts"]:
        return beta * p["g"] * p["S"]
    e, k2 = p["exact_forcing"], p["hf"] * wf * wf
    return -beta * p["S"] * ((p["g"] + e * 1.25 * k2) * math.cos(wf * tau) + e * 0.75 * k2 * math.cos(3 * wf * tau))


def _rk4_step_orbit(gp, X0, V0, h=2.5e-4):
    """Fixed-step RK4 of Xdd = w^2 X + F(t) over one step; the grid contains Ts (F jumps there)."""
    p = {k: float(getattr(gp, k)) for k in ("S", "T", "Ts", "Hz", "hf", "M", "m", "g", "exact_forcing")}
    w2 = p["g"] / p["Hz"]
    ts, xs, vs = [0.0], [X0], [V0]
    for a, b, side in ((0.0, p["Ts"], -1e-15), (p["Ts"], p["T"], +1e-15)):
        n = max(int(round((b - a) / h)), 1) if b > a else 0
        hh = (b - a) / max(n, 1)
        f = lambda t, x, v: (v, w2 * x + _np_forcing(p, min(max(t, a), b) + side))  # pin the phase's branch
        x, v = xs[-1], vs[-1]
        for i in range(n):
            t = a + i * hh
            k1 = f(t, x, v)
            k2 = f(t + hh / 2, x + hh / 2 * k1[0], v + hh / 2 * k1[1])
            k3 = f(t + hh / 2, x + hh / 2 * k2[0], v + hh / 2 * k2[1])
            k4 = f(t + hh, x + hh * k3[0], v + hh * k3[1])
            x += hh / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
            v += hh / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
            ts.append(t + hh), xs.append(x), vs.append(v)
    return np.array(ts), np.array(xs), np.array(vs)


def test_default_gait_is_pytree_of_float_scalars():
    gp = default_gait()
    leaves = jax.tree_util.tree_leaves(gp)
    assert len(leaves) == 12 and all(x.shape == () and x.dtype == jnp.float64 for x in leaves)
    assert float(gp.exact_forcing) == 1.0
    # standing hold then start transition; walking (step 0) still begins at 1.2 s
    assert (float(gp.t_hold), float(gp.t_start), float(gp.t_stop)) == (0.8, 0.4, 0.4)
    assert abs(float(gp.t_hold + gp.t_start) - 1.2) < 1e-15


def test_section7_numbers_approximate_forcing():
    gp = default_gait(exact_forcing=0.0)
    c = gcipm_constants(gp)
    X0, V0 = periodic_state(gp)
    XT = _bis(gp, gp.T, X0, V0)[0]
    assert round(float(c.w), 4) == 4.0435
    assert round(float(c.eta) * 1e3, 2) == 10.29
    assert round(float(c.kap) * 1e3, 2) == 20.00
    assert round(float(X0) * 1e3, 2) == -52.85
    assert round(float(V0), 4) == 0.2631
    assert round(float(XT) * 1e3, 2) == 47.15
    assert float(c.eta3) == 0.0
    np.testing.assert_allclose(c.Delta, c.beta * gp.g * gp.S * c.wf**2 / (c.w**2 * (c.w**2 + c.wf**2)), rtol=1e-13)


@jax.jit
def _step_eval(gp, tau, X0, V0):
    X, Xd, Xdd = jax.vmap(base_in_step, (None, 0, None, None))(gp, tau, X0, V0)
    F = jax.vmap(forcing, (None, 0))(gp, tau)
    dX = jax.vmap(jax.grad(lambda s: base_in_step(gp, s, X0, V0)[0]))(tau)
    dXd = jax.vmap(jax.grad(lambda s: base_in_step(gp, s, X0, V0)[1]))(tau)
    return X, Xd, Xdd, F, dX, dXd


@pytest.mark.parametrize("exact", [1.0, 0.0])
@pytest.mark.parametrize("variant", list(VARIANTS))
def test_closed_form_matches_rk4(variant, exact):
    gp = default_gait(exact_forcing=exact, **VARIANTS[variant])
    X0, V0 = periodic_state(gp)
    ts, xs, vs = _rk4_step_orbit(gp, float(X0), float(V0))
    pad = 8192 - ts.shape[0]  # fixed shape: one compile for all parametrizations
    X, Xd, _ = _step_eval(gp, jnp.asarray(np.pad(ts, (0, pad))), X0, V0)[:3]
    X, Xd = X[: ts.shape[0]], Xd[: ts.shape[0]]
    assert np.max(np.abs(np.asarray(X) - xs)) < 1e-9
    assert np.max(np.abs(np.asarray(Xd) - vs)) < 1e-8


@pytest.mark.parametrize("exact", [1.0, 0.0])
@pytest.mark.parametrize("variant", list(VARIANTS))
def test_ode_residual_and_periodicity(variant, exact):
    gp = default_gait(exact_forcing=exact, **VARIANTS[variant])
    X0, V0 = periodic_state(gp)
    tau = jnp.linspace(0.0, 1.0, 401) * gp.T
    X, Xd, Xdd, F, dX, dXd = _step_eval(gp, tau, X0, V0)
    c = gcipm_constants(gp)
    assert np.max(np.abs(Xdd - c.w**2 * X - F)) < 1e-12
    # the velocity is the time derivative of the position (and likewise the acceleration)
    np.testing.assert_allclose(dX, Xd, atol=1e-12)
    np.testing.assert_allclose(dXd, Xdd, atol=1e-11)
    XT, XdT, _ = _bis(gp, gp.T, X0, V0)
    assert abs(float(XT - gp.S - X0)) < 1e-12
    assert abs(float(XdT - V0)) < 1e-12


@pytest.mark.parametrize("exact", [1.0, 0.0])
def test_lipm_limit(exact):
    gp = default_gait(m=0.0, exact_forcing=exact)
    c = gcipm_constants(gp)
    assert float(c.eta) == 0.0 and float(c.kap) == 0.0 and float(c.Delta) == 0.0
    X0, V0 = periodic_state(gp)
    w, S, T = float(c.w), float(gp.S), float(gp.T)
    np.testing.assert_allclose(X0, -S / 2, atol=1e-15)
    np.testing.assert_allclose(V0, w * S / 2 / math.tanh(w * T / 2), rtol=1e-14)
    tau = jnp.linspace(0.0, T, 11)
    X = _step_eval(gp, tau, X0, V0)[0]
    lipm = -S / 2 * np.cosh(w * np.asarray(tau)) + float(V0) / w * np.sinh(w * np.asarray(tau))
    np.testing.assert_allclose(X, lipm, atol=1e-14)


@pytest.mark.parametrize("exact", [1.0, 0.0])
def test_single_support_limit(exact):
    gp = default_gait(Ts=1.0, exact_forcing=exact)
    c = gcipm_constants(gp)
    X0, V0 = periodic_state(gp)
    w, S, T = float(c.w), float(gp.S), float(gp.T)
    np.testing.assert_allclose(X0, -S / 2, atol=1e-15)
    np.testing.assert_allclose(V0, w * (S / 2 + float(c.eta)) / math.tanh(w * T / 2), rtol=1e-14)
    # the paper's repeatability formula (typo fixed, notes sec. 2) agrees when Ts = T ...
    def paper_v0(g, x0):
        k = gcipm_constants(g)
        eT = jnp.exp(k.w * g.T)
        return (k.w * (x0 - k.eta) * (1 + eT) / (1 - eT)
                - k.w * k.Delta * (jnp.cosh(k.w * (g.T - g.Ts)) - 1) / jnp.sinh(k.w * g.T))
    np.testing.assert_allclose(paper_v0(gp, X0), V0, rtol=1e-13)
    # ... but with double support the paper's pair of conditions is not met by its own solution (notes sec. 6.1)
    # it enforces X_S(0) = -X_D(T) for every X0, and then Xd_S(0) = Xd_D(T) fails by an X0-independent amount
    gd = default_gait(exact_forcing=exact)
    x0s = jnp.asarray([-0.06, -0.05, -0.03])
    Vp = paper_v0(gd, x0s)
    XT, XdT, _ = jax.vmap(base_in_step, (None, None, 0, 0))(gd, gd.T, x0s, Vp)
    np.testing.assert_allclose(XT, -x0s, atol=1e-14)
    gap = XdT - Vp
    assert np.all(np.abs(gap) > 1e-2) and np.ptp(np.asarray(gap)) < 1e-12


def test_exact_forcing_equals_swing_dynamics():
    gp = default_gait()
    c = gcipm_constants(gp)
    tau = jnp.linspace(0.0, 1.0, 1001) * gp.T
    sw = jax.jit(jax.vmap(swing_foot, (None, 0)))
    x, z, xd, zd, xdd, zdd = sw(gp, tau)
    F = jax.jit(jax.vmap(forcing, (None, 0)))(gp, tau)
    np.testing.assert_allclose(F, c.beta * (gp.g * x - z * xdd + x * zdd), atol=1e-13)
    # derivatives of the swing trajectory are consistent (forward mode over tau, one compile)
    dsw = jax.jit(jax.vmap(lambda g, s: jax.jvp(lambda q: swing_foot(g, q), (s,), (jnp.ones_like(s),))[1],
                           (None, 0)))(gp, tau)
    for i, j in ((0, 2), (1, 3), (2, 4), (3, 5)):
        np.testing.assert_allclose(dsw[i], (x, z, xd, zd, xdd, zdd)[j], atol=1e-11)
    # endpoints and apex of the swing; the neglected part of the paper's F peaks at 2 beta S hf wf^2 (sec. 3)
    np.testing.assert_allclose(jnp.stack(swing_foot(gp, 0.0)[:4]), [-gp.S, 0, 0, 0], atol=1e-15)
    np.testing.assert_allclose(jnp.stack(swing_foot(gp, gp.Ts)[:4]), [gp.S, 0, 0, 0], atol=1e-15)
    np.testing.assert_allclose(swing_foot(gp, gp.Ts / 2)[1], gp.hf, rtol=1e-15)
    Fa = jax.jit(jax.vmap(forcing, (None, 0)))(default_gait(exact_forcing=0.0), tau)
    np.testing.assert_allclose(jnp.max(jnp.abs(F - Fa)), 2 * c.beta * gp.S * gp.hf * c.wf**2, rtol=1e-12)


# ----------------------------------------------------------------------------------------------- whole walk
N_STEPS = 3.0
_walk_jit = jax.jit(jax.vmap(walk_reference, (None, 0, None)))
_walk1_jit = jax.jit(walk_reference)
_PAD = 4096


def _walk(gp, t, n):
    """Batched walk at a fixed padded shape and dtype, so the tests compile it once (compiles dominate)."""
    t = jnp.asarray(t, dtype=jnp.float64)
    out = _walk_jit(gp, jnp.pad(t, (0, _PAD - t.shape[0])), jnp.asarray(n, dtype=jnp.float64))
    return jax.tree_util.tree_map(lambda a: a[: t.shape[0]], out)


def _walk1(gp, t, n):
    return _walk1_jit(gp, jnp.asarray(t, dtype=jnp.float64), jnp.asarray(n, dtype=jnp.float64))


def _flat(ref):
    return jnp.stack(jax.tree_util.tree_leaves(jax.tree_util.tree_map(lambda a: a.astype(jnp.float64), ref)), -1)


@pytest.mark.parametrize("variant", ["nominal", "lipm", "single_support"])
def test_walk_continuity(variant):
    gp = default_gait(**VARIANTS[variant])
    th, T, Ts, n = float(gp.t_hold), float(gp.T), float(gp.Ts), int(N_STEPS)
    t0 = th + float(gp.t_start)
    t_end = t0 + n * T
    steps = [t0 + k * T for k in range(1, n)] + [t0 + k * T + Ts for k in range(n) if Ts < T]
    trans = [0.0, th, t0, t_end, t_end + float(gp.t_stop)]
    b = jnp.asarray(steps + trans)
    lo, hi = _walk(gp, b - 1e-9, N_STEPS), _walk(gp, b + 1e-9, N_STEPS)
    assert np.max(np.abs(lo.base_x - hi.base_x)) < 1e-8
    assert np.max(np.abs(lo.base_xd - hi.base_xd)) < 1e-7
    ns = len(steps)
    assert np.max(np.abs(lo.base_xdd[ns:] - hi.base_xdd[ns:])) < 1e-6  # quintic ends: acceleration too
    for foot in ("left", "right"):
        a, c = getattr(lo, foot), getattr(hi, foot)
        assert np.max(np.abs(a.x - c.x)) < 1e-8 and np.max(np.abs(a.z - c.z)) < 1e-8
        assert np.max(np.abs(a.xd - c.xd)) < 1e-7 and np.max(np.abs(a.zd - c.zd)) < 1e-7
    # the walk starts at rest at x_init = X0* - V0* t_start/2 (through the whole hold) and ends at rest at
    # x_end = x_T + v_T t_stop/2, with (x_T, v_T) = (n S + X0*, V0*) the end-of-walk state
    X0, V0 = periodic_state(gp)
    x_init, x_end = float(X0 - V0 * gp.t_start / 2), float(n * gp.S + X0 + V0 * gp.t_stop / 2)
    np.testing.assert_allclose([initial_base_x(gp), final_base_x(gp, N_STEPS)], [x_init, x_end], atol=1e-15)
    rs = _walk(gp, jnp.asarray([-1.0, 0.0, 0.5 * th, th - 1e-9, t_end + float(gp.t_stop), t_end + 5.0]), N_STEPS)
    np.testing.assert_allclose(rs.base_x, [x_init] * 4 + [x_end] * 2, atol=1e-14)
    np.testing.assert_allclose(jnp.stack([rs.base_xd, rs.base_xdd]), 0.0, atol=1e-12)
    np.testing.assert_allclose(jnp.stack([rs.left.x, rs.right.x]),
                               [[-gp.S] * 4 + [n * gp.S] * 2, [0.0] * 4 + [(n - 1) * gp.S] * 2], atol=1e-14)
    re = _walk1(gp, t_end, N_STEPS)  # the stop transition starts from the end-of-walk state
    np.testing.assert_allclose([re.base_x, re.base_xd], [n * gp.S + X0, V0], atol=1e-13)
    # during the steps the base is k S + X(tau) from the periodic state
    r = _walk1(gp, t0 + 1 * T + 0.3 * T, N_STEPS)
    np.testing.assert_allclose(r.base_x, gp.S + _bis(gp, 0.3 * gp.T, X0, V0)[0], atol=1e-14)


def test_walk_feet_and_phases():
    gp = default_gait()
    t0, T, Ts, S, hf = (float(getattr(gp, k)) for k in ("t_start", "T", "Ts", "S", "hf"))
    t0 += float(gp.t_hold)
    t = jnp.linspace(-0.5, t0 + N_STEPS * T + 2.0, 3001)
    r = _walk(gp, t, N_STEPS)
    sup = np.asarray(r.phase.support)
    for code, foot in ((1, r.right), (2, r.left), (0, r.right), (0, r.left)):  # DS: both feet support
        m = sup == code
        assert m.any()
        for name in ("z", "xd", "zd", "xdd", "zdd"):
            assert np.all(np.asarray(getattr(foot, name))[m] == 0.0)
    assert np.all(np.asarray(r.left.z) >= 0) and np.all(np.asarray(r.right.z) >= 0)
    np.testing.assert_allclose(r.base_z, gp.Hz), np.testing.assert_allclose(r.base_pitch, 0.0)
    for k in range(int(N_STEPS)):
        mid_swing = _walk1(gp, t0 + k * T + Ts / 2, N_STEPS)
        ds = _walk1(gp, t0 + k * T + (Ts + T) / 2, N_STEPS)
        swing, stance = (mid_swing.left, mid_swing.right) if k % 2 == 0 else (mid_swing.right, mid_swing.left)
        np.testing.assert_allclose([swing.z, swing.x, stance.x], [hf, k * S, k * S], atol=1e-14)
        assert int(mid_swing.phase.support) == (1 if k % 2 == 0 else 2) and int(ds.phase.support) == 0
        lead = ds.left.x - ds.right.x  # footprints S apart, the leading foot alternates (left after step 0)
        np.testing.assert_allclose(lead, S if k % 2 == 0 else -S, atol=1e-14)
        np.testing.assert_allclose(max(ds.left.x, ds.right.x), (k + 1) * S, atol=1e-14)
        np.testing.assert_allclose(mid_swing.phase.gait_phase, ((k + Ts / 2 / T) / 2) % 1.0, atol=1e-12)
    # the paper's push window 1.8-2.0 s lies in step 0's left-swing single support
    push = _walk(gp, jnp.linspace(1.8, 1.999, 20), N_STEPS)
    assert np.all(np.asarray(push.phase.support) == 1) and np.all(np.asarray(push.left.z) > 0)
    gph = np.asarray(r.phase.gait_phase)
    assert np.all((gph >= 0) & (gph < 1))
    w = np.asarray(r.phase.walking)
    np.testing.assert_array_equal(w, (np.asarray(t) >= t0) & (np.asarray(t) < t0 + N_STEPS * T))


def test_walk_vmap_jit_and_params_batch():
    gp = default_gait()
    t = jnp.linspace(-0.2, 6.5, 23)
    loop = jnp.stack([_flat(_walk1(gp, s, N_STEPS)) for s in t])  # Python loop over a jitted scalar call
    np.testing.assert_allclose(_flat(_walk(gp, t, N_STEPS)), loop, atol=1e-14)
    # vmap over GaitParams leaves and a traced n_steps
    gps = [default_gait(), default_gait(S=0.12, T=0.9, Ts=0.7, m=0.0, exact_forcing=0.0, t_hold=0.3, t_start=0.5),
           default_gait(Ts=1.0, t_hold=0.0)]
    ns = jnp.asarray([3.0, 4.0, 0.0])
    batch = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *gps)
    out = jax.jit(jax.vmap(jax.vmap(walk_reference, (None, 0, None)), (0, None, 0)))(batch, t, ns)
    for i, g in enumerate(gps):
        np.testing.assert_allclose(_flat(out)[i], _flat(_walk(g, t, ns[i])), atol=1e-14)
    # n_steps = 0: the start transition goes straight into the stop transition (from the periodic state at step
    # 0's start), then stands at X0* + V0* t_stop/2
    r = _walk1(gps[2], 10.0, 0)
    X0, V0 = periodic_state(gps[2])
    np.testing.assert_allclose([r.base_x, r.left.x, r.right.x], [X0 + V0 * gps[2].t_stop / 2, -0.1, 0.0], atol=1e-15)
    np.testing.assert_allclose(final_base_x(gps[2], 0), r.base_x, atol=1e-15)
    # the rest points are jit/vmap compatible too (vmap over GaitParams leaves and a traced n_steps)
    xi, xe = jax.jit(jax.vmap(lambda g, k: (initial_base_x(g), final_base_x(g, k))))(batch, ns)
    for i, g in enumerate(gps):
        ri = _walk(g, jnp.asarray([0.0, 1e3]), ns[i])
        np.testing.assert_allclose([xi[i], xe[i]], ri.base_x, atol=1e-14)
    assert isinstance(batch, GaitParams)


def test_walk_gradients_finite():
    """Reverse-mode gradients w.r.t. every GaitParams leaf are finite (no NaN from unselected where-branches)."""
    grad = jax.jit(jax.grad(lambda p, s: walk_reference(p, s, 3.0).base_x))
    for g in (default_gait(), default_gait(Ts=1.0), default_gait(m=0.0)):
        for s in (0.5, 1.0, 2.3, 4.3, 4.9, 5.5):
            leaves = jax.tree_util.tree_leaves(grad(g, s))
            assert all(np.isfinite(np.asarray(x)) for x in leaves)
    # d base_x / d S during step k is k + dX/dS: check one value against a central difference
    f = lambda S: _walk1(default_gait(S=S), 2.3, 3.0).base_x
    fd = (f(0.1 + 1e-6) - f(0.1 - 1e-6)) / 2e-6
    np.testing.assert_allclose(grad(default_gait(), 2.3).S, fd, rtol=1e-7)


def _zmp_windows(gp, n):
    """Hold, start and stop windows of a walk: t grids and the double-support polygon [rear heel, front toe]."""
    th, t0 = float(gp.t_hold), float(gp.t_hold + gp.t_start)
    t_end, S, half = t0 + n * float(gp.T), float(gp.S), 0.10  # 20 cm sole, ankle at its centre
    return {"hold": (np.linspace(-0.2, th, 200), -S - half, half),
            "start": (np.linspace(th, t0, 1500, endpoint=False), -S - half, half),
            "stop": (np.linspace(t_end, t_end + float(gp.t_stop) + 0.2, 1500), (n - 1) * S - half, n * S + half)}


@pytest.mark.parametrize("n", [1, 3, 10])
def test_transition_zmp_inside_feet_and_no_backward_motion(n):
    """Point-mass ZMP x - xdd/w^2 of the base reference stays >= 1 cm inside the double-support polygon during the
    hold and the start/stop transitions, and the base never moves backward there (defaults)."""
    gp = default_gait()
    w2 = float(gp.g / gp.Hz)
    win = _zmp_windows(gp, n)
    r = _walk(gp, np.concatenate([v[0] for v in win.values()]), float(n))  # one compiled call, shared shape
    i = 0
    for name, (t, heel, toe) in win.items():
        x, xd, xdd = (np.asarray(a)[i:i + t.shape[0]] for a in (r.base_x, r.base_xd, r.base_xdd))
        sup = np.asarray(r.phase.support)[i:i + t.shape[0]]
        i += t.shape[0]
        zmp = x - xdd / w2
        assert np.all(sup == 0), name  # double support throughout
        assert zmp.min() - heel >= 0.01 and toe - zmp.max() >= 0.01, (name, zmp.min() - heel, toe - zmp.max())
        assert xd.min() >= -1e-9, (name, xd.min())
        if name == "hold":
            np.testing.assert_allclose(x, initial_base_x(gp), atol=1e-15)
            np.testing.assert_allclose(np.stack([xd, xdd]), 0.0, atol=1e-15)
    # measured worst margins (regression guard): start >= 1.9 cm at the rear heel, stop >= 2.7 cm at the front toe
    # (the old midpoint start put the ZMP 2.2 cm behind the rear heel and the old stop 1 cm beyond the front toe)


def test_long_transitions_swing_back():
    """Why t_start = 0.4 s: the start quintic at rest at X0* - V0* t_start/2 is monotone only for
    t_start <= 2 V0*/|Xdd*(0)| (~0.431 s); at 0.6 s the base first moves backward a little."""
    gp = default_gait()
    X0, V0 = periodic_state(gp)
    bound = float(2 * V0 / -_bis(gp, 0.0, X0, V0)[2])
    assert 0.4 < bound < 0.44
    slow = default_gait(t_hold=0.6, t_start=0.6)
    t = np.linspace(0.6, 1.2, 400)
    assert float(jnp.min(_walk(slow, t, N_STEPS).base_xd)) < -1e-4
    assert float(jnp.min(_walk(default_gait(), t + 0.2, N_STEPS).base_xd[100:])) >= -1e-9
