"""The push-recovery baselines in isolation (docs/compensator.md sections 9-10) against the linear inverted
pendulum, and the regenerated gait (docs/gait.md section 6): continuous at the switch, periodic after it.
float64 (conftest)."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbiped.params import Stride, default_compensator, default_gait, initial_stride
from jaxbiped.physics.gait import PhaseInfo
from jaxbiped.physics import gait, recovery

GP = default_gait()
OMEGA = float(recovery.lip_omega(GP))


def _rk4(f, y, dt, n):
    """Fixed-step RK4 of y' = f(y) (numpy), every state returned."""
    out = [y]
    for _ in range(n):
        k1 = f(y)
        k2 = f(y + 0.5 * dt * k1)
        k3 = f(y + 0.5 * dt * k2)
        k4 = f(y + dt * k3)
        y = y + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        out.append(y)
    return np.array(out)


def test_dcm_feedback_converges_at_the_set_rate_on_the_pendulum():
    """A point mass driven by the DCM law's acceleration is a pendulum on the law's ZMP (x'' = omega^2 (x - p),
    p = x - x''/omega^2 = dcm_zmp), and its DCM error decays as exp(-k t) about a moving pendulum reference."""
    for k in (2.0, 8.0):
        c = dataclasses.replace(default_compensator(), k_dcm=jnp.asarray(k))
        p_ref = 0.03  # the reference: a pendulum on a fixed ZMP, x_ref = p_ref + A cosh(w t) + B sinh(w t)

        def ref(t):
            x = p_ref + 0.02 * np.cosh(OMEGA * t) - 0.05 * np.sinh(OMEGA * t)
            xd = OMEGA * (0.02 * np.sinh(OMEGA * t) - 0.05 * np.cosh(OMEGA * t))
            return x, xd, OMEGA ** 2 * (x - p_ref)

        acc = jax.jit(lambda x, xd, xr, xdr, xddr: recovery.dcm_acceleration(c, OMEGA, x, xd, xr, xdr, xddr,
                                                                             -np.inf, np.inf))

        def f(y):  # y = (t, x, xd)
            xr, xdr, xddr = ref(y[0])
            return np.array([1.0, y[2], float(acc(y[1], y[2], xr, xdr, xddr))])

        dt, n = 1e-3, 1000
        ys = _rk4(f, np.array([0.0, 0.05, 0.1]), dt, n)
        t = ys[:, 0]
        xr, xdr, _ = ref(t)
        e = (ys[:, 1] + ys[:, 2] / OMEGA) - (xr + xdr / OMEGA)
        np.testing.assert_allclose(e, e[0] * np.exp(-k * t), rtol=1e-7, atol=1e-10)  # x_ref grows to ~1 m
        # the acceleration is the pendulum's on the law's ZMP
        x, xd = 0.04, -0.2
        xr, xdr, xddr = ref(0.3)
        a = float(acc(x, xd, xr, xdr, xddr))
        p = float(recovery.dcm_zmp(c, OMEGA, p_ref, x + xd / OMEGA, xr + xdr / OMEGA, -np.inf, np.inf))
        np.testing.assert_allclose(a, OMEGA ** 2 * (x - p), rtol=1e-12)
    # clipped: the ZMP stays in the support, and the acceleration is the pendulum's on the clipped ZMP
    c = default_compensator()
    p = float(recovery.dcm_zmp(c, OMEGA, 0.0, 0.5, 0.0, -0.08, 0.09))
    assert p == 0.09
    a = float(recovery.dcm_acceleration(c, OMEGA, 0.5, 0.0, 0.0, 0.0, 0.0, -0.08, 0.09))
    np.testing.assert_allclose(a, OMEGA ** 2 * (0.5 - 0.09), rtol=1e-12)


def test_capture_step_brings_the_pendulum_to_rest_over_the_new_foot():
    """A pendulum standing over its foot at 0 (the reference: at rest, its DCM on the foot) is pushed; the
    capture step, predicted t_left ahead, puts the next foot where the DCM arrives, and the pendulum on that
    foot comes to rest over it."""
    c = dataclasses.replace(default_compensator(), step_dead=jnp.asarray(0.0), step_fwd=jnp.asarray(1.0))
    x0, v0, t_left = 0.01, 0.25, 0.4
    delta = float(recovery.capture_offset(c, OMEGA, x0 + v0 / OMEGA, t_left))

    def f_on(p):
        return lambda y: np.array([y[1], OMEGA ** 2 * (y[0] - p)])

    n1 = int(round(t_left / 1e-4))
    y_td = _rk4(f_on(0.0), np.array([x0, v0]), 1e-4, n1)[-1]
    np.testing.assert_allclose(y_td[0] + y_td[1] / OMEGA, delta, rtol=1e-9)  # the DCM at touch-down
    y = _rk4(f_on(delta), y_td, 1e-3, 4000)
    assert abs(y[-1, 0] - delta) < 1e-6 and abs(y[-1, 1]) < 1e-6, (y[-1], delta)
    # every state of the stance on the new foot approaches it monotonically (no overshoot)
    assert np.all(np.diff(np.abs(y[:, 0] - delta)) <= 1e-15)
    # the dead zone and the reach
    c = default_compensator()
    e = 0.3 / np.exp(OMEGA * 0.2)  # predicts 0.3 m: clipped at step_fwd
    assert float(recovery.capture_offset(c, OMEGA, e, 0.2)) == float(c.step_fwd)
    assert float(recovery.capture_offset(c, OMEGA, -e, 0.2)) == -float(c.step_back)
    small = 0.5 * float(c.step_dead) / np.exp(OMEGA * 0.2)
    assert float(recovery.capture_offset(c, OMEGA, small, 0.2)) == 0.0
    np.testing.assert_allclose(float(recovery.capture_offset(c, OMEGA, 0.05 / np.exp(OMEGA * 0.2), 0.2)),
                               0.05 - float(c.step_dead), rtol=1e-12)


_wr = jax.jit(jax.vmap(gait.walk_reference, in_axes=(None, 0, None, 0, None, None)))


def _stride(shift, delta, prev, k):
    """A footstep adjustment on the nominal timing (clock 0, rate 1)."""
    z = jnp.zeros_like(jnp.asarray(shift) + jnp.asarray(k))
    return Stride(shift + z, delta + z, prev + z, k + z, z, z + 1.0, z, z)


def _refs(t, stride, t_lock, t_shift):
    """References at times t (n,) with per-sample strides (each leaf (n,))."""
    return jax.tree_util.tree_map(np.asarray, _wr(GP, jnp.asarray(t), 6.0, stride, t_lock, t_shift))


def test_regenerated_gait_is_continuous_at_the_switch_and_periodic_after_it():
    """Step 2's landing foot moved by delta: the base's and the feet's references are continuous in position
    and velocity (and their rates consistent), equal the plan until the lock, and from the end of the base's
    move on equal the plan moved by delta (the periodic orbit about the moved footsteps)."""
    t_lock, t_shift, delta, k = 0.08, 0.28, 0.07, 2
    t0 = float(GP.t_hold + GP.t_start)
    Ts, T = float(GP.Ts), float(GP.T)
    h = 1e-5
    t = np.arange(t0 + k * T + 1e-4, t0 + (k + 3) * T, h)
    # the stride as the loop holds it: delta of step k (folded by stride_at in step k + 1), then from step
    # k + 2 on the folded state of step k + 1
    late = t >= t0 + (k + 2) * T
    st = _stride(*(jnp.asarray(np.where(late, a, b)) for a, b in ((delta, 0.0), (0.0, delta), (0.0, 0.0),
                                                                    (k + 1.0, float(k)))))
    plan_st = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, t.shape), initial_stride(jnp.float64))
    new, plan = _refs(t, st, t_lock, t_shift), _refs(t, plan_st, t_lock, t_shift)
    # fold the stride the way the loop does at the step change (stride_at): the same references
    lock = t0 + k * T + Ts - t_lock
    before = t < lock
    np.testing.assert_array_equal(new.base_x[before], plan.base_x[before])
    done = t >= lock + t_shift
    np.testing.assert_allclose(new.base_x[done], plan.base_x[done] + delta, rtol=0, atol=1e-14)
    np.testing.assert_allclose(new.base_xd[done], plan.base_xd[done], rtol=0, atol=1e-12)
    # the swing foot of step k lands delta beyond its plan; the next swing foot leaves from there
    land = (t >= t0 + k * T + Ts) & (t < t0 + (k + 1) * T)
    swing_k = new.left if k % 2 == 0 else new.right
    plan_k = plan.left if k % 2 == 0 else plan.right
    np.testing.assert_allclose(swing_k.x[land], plan_k.x[land] + delta, atol=1e-14)
    later = t >= t0 + (k + 1) * T  # every footprint from step k + 1 on is moved by delta
    for f_new, f_plan in ((new.left, plan.left), (new.right, plan.right)):
        moved = f_new.x[later] - f_plan.x[later]
        leaving = (t[later] < t0 + (k + 1) * T + Ts) & (np.abs(moved - delta) > 1e-12)
        # the foot that swings in step k + 1 (it stood at its plan) blends from 0 to delta; all else is delta
        assert np.all((moved[leaving] > -1e-12) & (moved[leaving] < delta + 1e-12))
        np.testing.assert_allclose(moved[t[later] >= t0 + (k + 1) * T + Ts], delta, atol=1e-14)
    # continuity and consistent rates everywhere (the walk's own acceleration jumps at Ts and step changes)
    for x, xd, xdd in ((new.base_x, new.base_xd, new.base_xdd), (new.left.x, new.left.xd, new.left.xdd),
                       (new.right.x, new.right.xd, new.right.xdd)):
        assert np.max(np.abs(np.diff(x))) < 2e-5  # |xd| < 2 m/s over h
        np.testing.assert_allclose(np.diff(x) / h, 0.5 * (xd[1:] + xd[:-1]), atol=2e-4)
        jumps = np.abs(np.diff(xd))
        assert np.max(jumps) < 1e-3, np.max(jumps)
        smooth = np.ones(len(t) - 1, bool)
        for tb in [t0 + j * T for j in range(k, k + 4)] + [t0 + j * T + Ts for j in range(k, k + 3)]:
            smooth &= np.abs(t[1:] - tb) > 2 * h
        np.testing.assert_allclose(np.diff(xd)[smooth] / h, 0.5 * (xdd[1:] + xdd[:-1])[smooth], atol=5e-3)
    # periodic after the move: one step later the base is one stride ahead, at the same speed
    i = np.searchsorted(t, lock + t_shift + 0.05)
    j = i + int(round(T / h))
    np.testing.assert_allclose(new.base_x[j] - new.base_x[i], float(GP.S), atol=1e-9)
    np.testing.assert_allclose(new.base_xd[j], new.base_xd[i], atol=1e-9)


def test_stride_update_follows_the_capture_point_until_the_lock_and_folds_at_the_next_step():
    c = dataclasses.replace(default_compensator(), footstep=jnp.asarray(1.0))
    upd = jax.jit(lambda st, tau, k, e: recovery.stride_update(
        c, st, GP, PhaseInfo(jnp.asarray(1), k, tau, jnp.asarray(0.0), jnp.asarray(True), jnp.asarray(5.0)), e, 0.0,
        0.0, 0.0))
    st = _stride(*(jnp.asarray(v) for v in (0.0, 0.0, 0.0, 2.0)))
    e = 0.01
    s1 = upd(st, 0.3, 2.0, e)
    np.testing.assert_allclose(float(s1.delta), float(recovery.capture_offset(c, OMEGA, e, float(GP.Ts) - 0.3)))
    s2 = upd(s1, float(GP.Ts) - float(c.t_lock) + 0.01, 2.0, 5 * e)  # after the lock: held
    assert float(s2.delta) == float(s1.delta)
    s3 = upd(s2, 0.01, 3.0, 5 * e)  # the next step, before t_enable: folded, nothing new
    assert (float(s3.shift), float(s3.delta), float(s3.prev), float(s3.k)) == (float(s1.delta), 0.0,
                                                                              float(s1.delta), 3.0)
    off = recovery.stride_update(default_compensator(), st, GP, PhaseInfo(jnp.asarray(1), 2.0, 0.3, 0.0, True, 5.0),
                                 e, 0.0, 0.0, 0.0)
    assert float(off.delta) == 0.0  # footstep off: the plan's footsteps


def _central(f, x, h):
    return (f(x + h) - f(x - h)) / (2 * h)


def test_capture_step_gains_gradients_match_central_differences():
    """Reverse-mode gradients of the capture step's gains against central differences (float64), where each
    acts: step_dead inside the reach, step_fwd with a forward step clipped at the reach, step_back with a
    backward one clipped; and of the regenerated base path in t_shift and t_lock, during the base's move.
    (The rollout-level check of step_fwd, step_dead and k_dcm is tests/study/test_tune.py.)"""
    c0 = dataclasses.replace(default_compensator(), footstep=jnp.asarray(1.0))
    t_left = 0.2

    def off(name, e_xi):
        return lambda v: recovery.capture_offset(dataclasses.replace(c0, **{name: v}), OMEGA, e_xi, t_left)

    # (gain, DCM error [m], the gradient where it acts)
    gain = np.exp(OMEGA * t_left)
    for name, e_xi, expect in (("step_dead", 0.03 / gain, -1.0), ("step_dead", -0.03 / gain, 1.0),
                               ("step_fwd", 0.4 / gain, 1.0), ("step_back", -0.2 / gain, -1.0),
                               ("step_fwd", 0.03 / gain, 0.0)):
        f = off(name, e_xi)
        v = getattr(c0, name)
        g = float(jax.grad(f)(v))
        assert abs(g - expect) < 1e-9, (name, e_xi, g, expect)
        np.testing.assert_allclose(g, float(_central(f, v, 1e-6)), atol=1e-8)
    # the base path while it follows the moved footstep (step 2's lock at t0 + 2T + Ts - t_lock)
    t0, Ts, T = float(GP.t_hold + GP.t_start), float(GP.Ts), float(GP.T)
    st = _stride(*(jnp.asarray(v) for v in (0.0, 0.07, 0.0, 2.0)))
    t = jnp.asarray(t0 + 2 * T + Ts - 0.08 + 0.1)  # 0.1 s into the move
    for name, v in (("t_shift", 0.28), ("t_lock", 0.08)):
        def base(x):
            kw = dict(t_lock=0.08, t_shift=0.28)
            kw[name] = x
            r = gait.walk_reference(GP, t, 6.0, st, kw["t_lock"], kw["t_shift"])
            return r.base_x + r.base_xd  # position and rate together
        g = float(jax.grad(base)(jnp.asarray(v)))
        assert abs(g) > 1e-3, (name, g)
        np.testing.assert_allclose(g, float(_central(base, jnp.asarray(v), 1e-6)), rtol=1e-6)


def _lip_steps(c, e0, t_nom, t_min, n_max=12):
    """A point-mass LIP at rest over its stance foot but for a DCM error e0 [m] (x = p, xd = omega e0, the
    ZMP held on the stance foot), stepping by the timing law from the start of a swing: each step's touch-down
    time and landing offset from ``recovery.step_plan``, the pendulum integrated between touch-downs (RK4),
    the new stance foot where the law put it. Returns (touch-down times [s], landing offsets [m], the DCM
    errors at each touch-down after the step [m])."""
    plan = jax.jit(lambda e, tl, tm: recovery.step_plan(c, OMEGA, e, tl, tm))
    p, y = 0.0, np.array([0.0, OMEGA * e0])  # (x, xd) relative to the first stance foot
    times, offsets, errors = [], [], []
    for _ in range(n_max):
        e = y[0] - p + y[1] / OMEGA  # the DCM error (the nominal: at rest over the stance foot)
        t_td, delta = (float(v) for v in plan(e, t_nom, t_min))
        n = max(int(round(t_td / 1e-4)), 1)
        y = _rk4(lambda z: np.array([z[1], OMEGA ** 2 * (z[0] - p)]), y, t_td / n, n)[-1]
        p = p + delta
        times.append(t_td)
        offsets.append(delta)
        errors.append(y[0] - p + y[1] / OMEGA)
        if abs(errors[-1]) < 1e-9:
            break
    return np.array(times), np.array(offsets), np.array(errors)


def test_timing_law_captures_a_lip_in_the_predicted_number_of_steps():
    """The timing law (docs/compensator.md section 12) on a point-mass LIP: a DCM error the nominal swing's
    step can absorb is absorbed at the nominal time; a larger one by stepping early, at ln(l / e) / omega,
    the landing foot at its reach l; beyond what the shortest swing t_min reaches the law steps at t_min to
    the reach each time, and it captures the error in the N steps of N-step capturability, the least N with
    e0 <= l (b + ... + b^N), b = exp(-omega t_min) (docs/metrics.md section 7); beyond l b / (1 - b) no number
    of steps captures it. Pushes from the front step backward with the backward reach."""
    l, t_nom, t_min = 0.15, 0.8, 0.3
    c = dataclasses.replace(default_compensator(), step_fwd=jnp.asarray(l), step_back=jnp.asarray(0.1),
                            step_dead=jnp.asarray(0.0))
    b = np.exp(-OMEGA * t_min)
    # nominal timing: the step absorbs e0 exp(omega t_nom) <= l
    e0 = 0.5 * l * np.exp(-OMEGA * t_nom)
    times, offsets, errors = _lip_steps(c, e0, t_nom, t_min)
    assert len(times) == 1 and times[0] == pytest.approx(t_nom, rel=1e-6)
    assert offsets[0] == pytest.approx(e0 * np.exp(OMEGA * t_nom), rel=1e-5) and abs(errors[0]) < 1e-6
    # early: t = ln(l / e0) / omega in (t_min, t_nom), the foot at its reach
    e0 = 0.5 * (l * np.exp(-OMEGA * t_nom) + l * b)
    times, offsets, errors = _lip_steps(c, e0, t_nom, t_min)
    assert len(times) == 1 and times[0] == pytest.approx(np.log(l / e0) / OMEGA, rel=1e-5)
    assert t_min < times[0] < t_nom and offsets[0] == pytest.approx(l, rel=1e-6) and abs(errors[0]) < 1e-6
    # several steps at t_min: the predicted N
    for e0 in (0.05, 0.06, 0.0625):
        n_pred = next(n for n in range(1, 50) if e0 <= l * sum(b ** i for i in range(1, n + 1)))
        times, offsets, errors = _lip_steps(c, e0, t_nom, t_min)
        assert abs(errors[-1]) < 1e-6 and len(times) == n_pred, (e0, times, errors)
        assert np.all(times[:-1] == pytest.approx(t_min)) and np.all(offsets[:-1] == pytest.approx(l))
    # beyond the infinite-step bound the error grows at every step
    times, offsets, errors = _lip_steps(c, 1.02 * l * b / (1 - b), t_nom, t_min, n_max=5)
    assert len(times) == 5 and np.all(np.diff(errors) > 0)
    # a push from the front: backward steps, at most step_back each
    times, offsets, errors = _lip_steps(c, -0.03, t_nom, t_min)
    assert np.all(offsets < 0) and np.all(offsets >= -0.1 - 1e-12) and abs(errors[-1]) < 1e-6
