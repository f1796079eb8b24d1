"""Value tests of jaxbiped.compensator against gcipm-notes.md sections 4-5 (float64 via conftest)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbiped.physics.compensator import exact_cancel_accel, f_of_d, zdd_command
from jaxbiped.physics.polynomials import return_poly_coeffs, return_poly_eval

D0, DS, AMAX = 0.04, 0.09, 3.0
DM = 0.5 * (D0 + DS)
K = 2 * AMAX / (DS - D0) ** 2
G = 9.81


def test_f_values():
    np.testing.assert_allclose(K, 2400.0)
    a = jnp.asarray([0.0, 0.02, D0, 0.05, DM, 0.08, DS, 0.1, 1.0])
    f = f_of_d(a, D0, DS, AMAX)
    want = [0, 0, 0, K * 0.01**2, AMAX / 2, AMAX - K * 0.01**2, AMAX, AMAX, AMAX]
    np.testing.assert_allclose(f, want, atol=1e-12)
    assert np.all(np.diff(np.asarray(f_of_d(jnp.linspace(0, 0.12, 241), D0, DS, AMAX))) >= 0)


def test_f_is_c1():
    f = jax.jit(lambda a: f_of_d(a, D0, DS, AMAX))
    df = jax.jit(jax.grad(lambda a: f_of_d(a, D0, DS, AMAX)))
    eps = 1e-9
    for p, slope in ((D0, 0.0), (DM, K * (DS - D0)), (DS, 0.0)):
        left, right = float(f(p - eps)), float(f(p + eps))
        assert abs(left - right) < 1e-6
        gl, gr, g0 = float(df(p - eps)), float(df(p + eps)), float(df(jnp.asarray(p)))
        np.testing.assert_allclose([gl, gr, g0], slope, atol=1e-5)
    # derivative vanishes in the dead zone and the saturation, and is never NaN
    for a in (0.0, 0.01, 0.2):
        assert float(df(a)) == 0.0
    # the derivative with respect to the parameters is finite as well
    grads = jax.jit(jax.grad(lambda p: f_of_d(0.06, p[0], p[1], p[2])))(jnp.asarray([D0, DS, AMAX]))
    assert np.all(np.isfinite(np.asarray(grads)))


def _masses(x0):
    """7 point masses of notes sec. 9 (base first), (m, x, z); base at (x0, 0.6), legs near the foot centre 0."""
    m = np.asarray([10.0, 0.9, 0.9, 0.7, 0.7, 0.4, 0.4])
    x = np.asarray([x0, 0.01, -0.01, 0.02, 0.0, 0.0, 0.0])
    z = np.asarray([0.6, 0.45, 0.45, 0.2, 0.2, 0.06, 0.06])
    return m, x, z


def _zmp(m, x, z, xdd, zdd, xp=np):
    """Eq. (11): (SF, SM, x_zmp) of point masses; xp = jnp inside autodiff."""
    SF = xp.sum(m * (zdd + G))
    SM = xp.sum(m * (zdd + G) * x) - xp.sum(m * xdd * z)
    return SF, SM, SM / SF


def _base(v):
    """zdd (or xdd) vector with only the base entry set."""
    out = np.zeros(7)
    out[0] = v
    return out


@jax.jit
def _zmp_sensitivity(m, x, z, xdd):
    return jax.grad(lambda a: _zmp(m, x, z, xdd, jnp.zeros(7).at[0].set(a), xp=jnp)[2])(0.0)


_cmd = jax.jit(zdd_command)


@pytest.mark.parametrize("d_target, x0, raises", [(0.07, 0.02, True), (0.07, 0.12, False),
                                                   (-0.07, -0.02, True), (-0.07, -0.12, False),
                                                   (0.085, -0.03, True), (-0.1, 0.05, True)])
def test_sign_rule_moves_zmp_to_foot_centre(d_target, x0, raises):
    """Quasi-static check: a base xdd (e.g. a push) sets the ZMP at d_target; the command must reduce |d|."""
    xc = 0.0
    m, x, z = _masses(x0)
    zdd = np.zeros(7)
    # base horizontal acceleration that places the ZMP at xc + d_target (Eq. 11 solved for xdd_0)
    SF0 = np.sum(m * G)
    xdd = _base((np.sum(m * G * x) - (xc + d_target) * SF0) / (m[0] * z[0]))
    SF, SM, xz = _zmp(m, x, z, xdd, zdd)
    d = xz - xc
    np.testing.assert_allclose(d, d_target, atol=1e-14)
    cmd = float(_cmd(d, x0, SF, SM, D0, DS, AMAX))
    assert abs(cmd) == pytest.approx(float(f_of_d(abs(d), D0, DS, AMAX))) and cmd != 0
    assert (float(cmd) > 0) == raises  # raising the base helps iff x0 lies on the foot-centre side of the ZMP
    _, _, xz1 = _zmp(m, x, z, xdd, _base(cmd))
    d1 = xz1 - xc
    assert abs(float(d1)) < abs(float(d)) and np.sign(d1) == np.sign(d)
    # Eq. (12): d x_zmp / d zdd_0 = m0 (x0 SF - SM)/SF^2, and the command has the opposite sign of d times it
    sens = _zmp_sensitivity(m, x, z, xdd)
    np.testing.assert_allclose(sens, m[0] * (x0 * SF - SM) / SF**2, rtol=1e-12)
    assert float(sens * cmd * d) < 0
    # the wrong sign makes it worse
    _, _, xz2 = _zmp(m, x, z, xdd, _base(-cmd))
    assert abs(float(xz2 - xc)) > abs(float(d))


def test_dead_zone_and_exact_cancel():
    m, x, z = _masses(0.02)
    SF, SM, xz = _zmp(m, x, z, _base(-1.0), np.zeros(7))
    assert float(_cmd(0.03, 0.02, SF, SM, D0, DS, AMAX)) == 0.0
    for x_star in (0.0, 0.02 + 0.3, -0.05):
        a = float(exact_cancel_accel(x_star, SF, SM, m[0], 0.02))
        _, _, xz1 = _zmp(m, x, z, _base(-1.0), _base(a))
        np.testing.assert_allclose(xz1, x_star, atol=1e-14)


BC = [(0.015, 0.05, 0.8, 0.4), (0.01, -0.02, -1.5, 0.3), (-0.004, 0.0, 0.0, 1.0), (0.0, 0.03, 2.0, 0.25)]


@jax.jit
def _eval(c, t, Tr):
    return jnp.stack(return_poly_eval(c, t, Tr))


@jax.jit
def _derivs(c, t, Tr):
    """(values (n, 3), du/dt, d ud/dt) along t, by autodiff."""
    ev = jax.vmap(lambda s: jnp.stack(return_poly_eval(c, s, Tr)))(t)
    du = jax.vmap(jax.grad(lambda s: return_poly_eval(c, s, Tr)[0]))(t)
    dv = jax.vmap(jax.grad(lambda s: return_poly_eval(c, s, Tr)[1]))(t)
    return ev, du, dv


_coeffs = jax.jit(return_poly_coeffs)


@pytest.mark.parametrize("u0, v0, a0, Tr", BC)
def test_return_poly_boundary_conditions(u0, v0, a0, Tr):
    for order in (3.0, 5.0):
        c = _coeffs(u0, v0, a0, Tr, order)
        assert c.shape == (6,)
        s0, s1 = _eval(c, 0.0, Tr), _eval(c, Tr * (1 - 1e-15), Tr)
        np.testing.assert_allclose(s0[:2], [u0, v0], atol=1e-12)
        np.testing.assert_allclose(s1[:2], [0.0, 0.0], atol=1e-12)
        if order == 5.0:
            np.testing.assert_allclose([s0[2], s1[2]], [a0, 0.0], atol=1e-12)
        else:
            # the cubic's acceleration jumps (notes sec. 5)
            np.testing.assert_allclose(s0[2], -2 * (3 * u0 + 2 * v0 * Tr) / Tr**2, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(s1[2], 2 * (3 * u0 + v0 * Tr) / Tr**2, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(c[4:], 0.0, atol=0)
        # clamping: at rest from Tr on; the t = 0 value before the trigger
        np.testing.assert_array_equal(_eval(c, Tr, Tr), 0.0)
        np.testing.assert_array_equal(_eval(c, Tr + 3.0, Tr), 0.0)
        np.testing.assert_allclose(_eval(c, -1.0, Tr), s0, atol=0)
        # derivatives are consistent with the position
        t = jnp.linspace(0.0, 0.999, 37) * Tr
        ev, du, dv = _derivs(c, t, Tr)
        np.testing.assert_allclose(du, ev[:, 1], atol=1e-11)
        np.testing.assert_allclose(dv, ev[:, 2], atol=1e-10)


@pytest.mark.parametrize("u0, v0, a0, Tr", BC)
def test_quintic_minus_cubic_closed_form(u0, v0, a0, Tr):
    t = jnp.linspace(0.0, 1.0, 51) * Tr
    q = _derivs(_coeffs(u0, v0, a0, Tr, 5.0), t, Tr)[0][:, 0]
    c = _derivs(_coeffs(u0, v0, a0, Tr, 3.0), t, Tr)[0][:, 0]
    r = t / Tr
    closed = t**2 * (Tr - t) ** 2 / (2 * Tr**4) * ((a0 * Tr**2 + 6 * u0 + 4 * v0 * Tr) * (1 - r) - (6 * u0 + 2 * v0 * Tr) * r)
    np.testing.assert_allclose(q - c, closed, atol=1e-14)
    # the quintic rises higher at first iff a0 exceeds the cubic's initial acceleration
    early = float(q[1] - c[1])
    assert (early > 0) == (a0 > -2 * (3 * u0 + 2 * v0 * Tr) / Tr**2)


def test_mixed_orders_in_one_vmapped_batch():
    u0, v0, a0, Tr = (jnp.asarray(col) for col in zip(*BC))
    order = jnp.asarray([3.0, 5.0, 5.0, 3.0])
    t = jnp.asarray([0.1, 0.12, 0.3, 0.2])
    run = jax.jit(jax.vmap(lambda *a: jnp.stack(return_poly_eval(return_poly_coeffs(*a[:5]), a[5], a[3]))))
    batch = run(u0, v0, a0, Tr, order, t)
    sep = jnp.stack([_eval(_coeffs(u0[i], v0[i], a0[i], Tr[i], order[i]), t[i], Tr[i]) for i in range(4)])
    np.testing.assert_allclose(batch, sep, atol=1e-14)
    # also without vmap: array inputs broadcast, coefficients gain a trailing axis of 6
    c = return_poly_coeffs(u0, v0, a0, Tr, order)
    assert c.shape == (4, 6)
    np.testing.assert_allclose(jnp.stack(return_poly_eval(c, t, Tr), -1), sep, atol=1e-14)
    # cubic rows and quintic rows really differ
    other = jnp.stack([_eval(_coeffs(u0[i], v0[i], a0[i], Tr[i], 8.0 - order[i]), t[i], Tr[i])
                       for i in range(4)])
    assert np.all(np.max(np.abs(np.asarray(other - sep)), axis=1) > 1e-6)


def _eq11(m, x, z, xdd, zdd):
    """Eq. (11)'s sums over point masses: SF = sum m (zdd + g), SM = sum m (zdd + g) x - sum m xdd z; x_zmp."""
    SF = np.sum(m * (zdd + G))
    SM = np.sum(m * (zdd + G) * x - m * xdd * z)
    return SF, SM, SM / SF


@pytest.mark.parametrize("seed", range(4))
def test_channels_move_the_zmp_toward_the_sole_centre_by_eq11(seed):
    """Each channel's command (docs/compensator.md section 8), applied to a random set of point masses (mass 0
    the base, mass 1 the swing leg), moves Eq. (11)'s ZMP toward the sole centre x_c; along the base's
    horizontal channel by exactly -m0 z0 a / SF (Eq. (11) is linear in xdd_0)."""
    from jaxbiped.params import default_compensator
    from jaxbiped.physics.compensator import channel_lever, command
    from jaxbiped.study.variants import with_variant

    rng = np.random.default_rng(seed)
    m = np.array([10.0, 2.0, 1.5, 0.5])
    x = rng.uniform(-0.15, 0.15, 4)
    z = np.array([0.6, 0.3, 0.25, 0.05]) + rng.uniform(-0.02, 0.02, 4)
    xdd, zdd = rng.normal(0, 1.0, 4), rng.normal(0, 1.0, 4)
    SF, SM, p = _eq11(m, x, z, xdd, zdd)
    moved = 0
    for x_c in (p - 0.06, p + 0.06):  # the ZMP ahead of, then behind, the sole centre, beyond the dead zone
        d = p - x_c
        for name in ("quintic", "x_base", "z_swing"):
            c = with_variant(default_compensator(), name)
            lever = channel_lever(c, x[0], SF, SM, m[0], x[1], m[1])
            a = float(command(d, lever, 0.04, 0.09, 1.0))
            assert abs(a) > 0.1
            xdd2, zdd2 = xdd.copy(), zdd.copy()
            if name == "x_base":
                xdd2[0] += a
            else:
                zdd2[0] += a
                if name == "z_swing":
                    zdd2[1] += a
            _, _, p2 = _eq11(m, x, z, xdd2, zdd2)
            assert abs(p2 - x_c) < abs(p - x_c), (name, d, a)
            moved += 1
            if name == "x_base":
                np.testing.assert_allclose(p2 - p, -m[0] * z[0] * a / SF, rtol=1e-12)
    assert moved == 6
