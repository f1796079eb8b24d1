"""The step timing in the walk (docs/compensator.md section 12): the gait's clock and its references,
continuous across a timing change, and the law's gains differentiable. float64 (conftest). The law against
the pendulum's closed form is tests/physics/test_recovery.py; the variant in a mixed batch,
tests/study/test_strategies.py."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxbiped import pipeline
from jaxbiped.params import Stride, default_compensator, default_gait, initial_stride
from jaxbiped.physics import gait, kinematics, recovery
from jaxbiped.physics.gait import PhaseInfo

GP = default_gait()
T0, TS, T = float(GP.t_hold + GP.t_start), float(GP.Ts), float(GP.T)

_wr = jax.jit(jax.vmap(gait.walk_reference, in_axes=(None, 0, None, 0, None, None)))


def _clock(t, t_a, r_peak, t_up, t_hold):
    """A clock whose rate rises from 1 to r_peak over t_up from t_a (smoothstep5), stays there t_hold and
    falls back over t_up: (clock, rate, rate_d) at the times t (n,), the clock integrated by the trapezoid
    rule."""
    def ramp(u):
        s, ds, _ = (np.asarray(v) for v in gait.smoothstep5(jnp.asarray(u)))
        return s, ds

    s1, d1 = ramp((t - t_a) / t_up)
    s2, d2 = ramp((t - t_a - t_up - t_hold) / t_up)
    rate = 1.0 + (r_peak - 1.0) * (s1 - s2)
    rate_d = (r_peak - 1.0) * (d1 - d2) / t_up
    clock = np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1] - 2.0) * np.diff(t))])
    return clock, rate, rate_d


def test_the_references_stay_continuous_when_the_clock_speeds_up():
    """Step 2's swing with the clock's rate raised to 2.5 from 0.1 s into it: the swing foot lands when the
    gait's clock reaches the end of its single support, earlier in real time by the clock's advance; its
    velocity is the rate of its position and its acceleration the rate of its velocity (the warp is
    consistent); the base's reference is continuous in position and velocity; at clock 0 and rate 1 the
    references are the nominal walk's."""
    h = 1e-5
    k = 2
    t = np.arange(T0 + k * T, T0 + (k + 1) * T + 0.3, h)
    clock, rate, rate_d = _clock(t, T0 + k * T + 0.1, 2.5, 0.04, 0.15)
    n = len(t)
    z = np.zeros(n)
    st = Stride(*(jnp.asarray(v) for v in (z, z, z, z - 1.0, clock, rate, rate_d, z)))
    ref = jax.tree_util.tree_map(np.asarray, _wr(GP, jnp.asarray(t), 6.0, st, 0.08, 0.28))
    # touch-down: the single support ends when the gait's time reaches it
    ss = ref.phase.support > 0
    i_td = np.argmax(~ss & (t > T0 + k * T + 0.1))
    t_td = T0 + k * T + TS - clock[i_td]
    assert abs(t[i_td] - t_td) < 2 * h
    assert clock[i_td] > 0.2  # 0.2 s early
    swing = ref.left if k % 2 == 0 else ref.right
    for x, xd, xdd in ((swing.x, swing.xd, swing.xdd), (swing.z, swing.zd, swing.zdd)):
        np.testing.assert_allclose(np.diff(x) / h, 0.5 * (xd[1:] + xd[:-1]), atol=5e-5)
        smooth = np.abs(np.arange(n - 1) - i_td) > 2  # (the acceleration jumps at touch-down, as in the plan)
        np.testing.assert_allclose((np.diff(xd) / h)[smooth], (0.5 * (xdd[1:] + xdd[:-1]))[smooth], atol=5e-2)
    np.testing.assert_allclose(swing.x[i_td:i_td + 1000], swing.x[i_td], atol=1e-9)  # landed, at rest
    np.testing.assert_allclose(swing.z[i_td:i_td + 1000], 0.0, atol=1e-9)
    # the base: continuous in position and velocity (its acceleration jumps with the GCIPM's forcing)
    assert np.max(np.abs(np.diff(ref.base_x))) < 2.5 * h  # |speed| < 2.5 m/s
    assert np.max(np.abs(np.diff(ref.base_xd))) < 2e-3
    # the nominal timing is the plan to the bit
    plan = jax.tree_util.tree_map(np.asarray, jax.jit(jax.vmap(
        lambda tt: gait.walk_reference(GP, tt, 6.0, None)))(jnp.asarray(t[::50])))
    nominal = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, t[::50].shape), initial_stride(jnp.float64))
    same = jax.tree_util.tree_map(np.asarray, _wr(GP, jnp.asarray(t[::50]), 6.0, nominal, 0.08, 0.28))
    for a, b in zip(jax.tree_util.tree_leaves(plan), jax.tree_util.tree_leaves(same)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-13)  # (two programs: XLA may round apart)


def _update(c, e_xi, tau=0.2, k=2.0):
    """One ``stride_update`` of the timing law in step k's single support at tau, the base's DCM error e_xi [m]
    (the base e_xi ahead of its reference, both at rest)."""
    st = dataclasses.replace(initial_stride(jnp.float64), k=jnp.asarray(k))
    x = k * float(GP.S)
    phase = PhaseInfo(jnp.asarray(1), jnp.asarray(k), jnp.asarray(tau), jnp.asarray(0.0), jnp.asarray(True),
                      jnp.asarray(T0 + k * T + tau))
    reach = kinematics.step_reach(pipeline.default_params().robot, GP.Hz, c.knee_min)
    return recovery.stride_update(c, st, GP, phase, x, 0.0, x - e_xi, 0.0, 1e-3, reach)


def test_timing_gains_gradients_match_central_differences():
    """Reverse-mode gradients of the landing offset and the clock's rate after one update, in t_min, knee_min
    and t_rate, against central differences, where each acts: t_min when the shortest swing binds (a large
    DCM error), knee_min through the reach (the landing foot at its reach), t_rate through the rate's
    approach; and the rate does not depend on t_min where the reach, not the swing, binds."""
    c0 = dataclasses.replace(default_compensator(), footstep=jnp.asarray(1.0), timing=jnp.asarray(1.0))

    def f(name, e_xi):
        def g(v):
            s = _update(dataclasses.replace(c0, **{name: v}), e_xi)
            return jnp.stack([s.delta, s.rate])
        return g

    # (gain, DCM error [m], it acts). The reach R = 0.155 m from the hip, which lands X(Ts) + e_xi ahead of the
    # support foot: fwd = X(Ts) - S + R + e_xi = 0.066 m + e_xi. The swing's shortest rest: 0.6 t_min / Ts.
    cases = (("t_min", 0.15, True), ("knee_min", 0.15, True), ("t_rate", 0.15, True), ("knee_min", 0.03, True),
             ("t_min", 0.03, False))
    for name, e_xi, acts in cases:
        g = f(name, e_xi)
        v = getattr(c0, name)
        jac = np.asarray(jax.jacrev(g)(v))
        fd = (np.asarray(g(v + 1e-6)) - np.asarray(g(v - 1e-6))) / 2e-6
        np.testing.assert_allclose(jac, fd, rtol=1e-5, atol=1e-7, err_msg=name)
        assert (np.max(np.abs(jac)) > 1e-3) == acts, (name, e_xi, jac)
    # where the shortest swing binds, the rate's target runs the rest of the swing as a whole swing of t_min
    # would run it: Ts / t_min
    s = _update(c0, 0.15)
    target = 1.0 + float(s.rate_d) * float(c0.t_rate)
    assert abs(target - TS / float(c0.t_min)) < 1e-9, target


def test_a_push_from_the_front_steps_back_and_a_standing_robot_starts_its_step():
    """The law's directions: a DCM error behind the reference moves the landing foot back (within the reach
    behind the hip); before the walk, a DCM outside the standing feet runs the clock through the hold (so
    that the rear foot's first step is the recovery step), and inside them leaves it at rate 1; in double
    support the clock runs faster only when the base would outrun the rear foot's reach."""
    c0 = dataclasses.replace(default_compensator(), footstep=jnp.asarray(1.0), timing=jnp.asarray(1.0))
    s = _update(c0, -0.03)
    assert float(s.delta) < -0.05 and float(s.rate_d) > 0.0
    st = initial_stride(jnp.float64)
    pre = PhaseInfo(jnp.asarray(0), jnp.asarray(0.0), jnp.asarray(0.0), jnp.asarray(0.0), jnp.asarray(False),
                    jnp.asarray(0.9))
    reach = kinematics.step_reach(pipeline.default_params().robot, GP.Hz, c0.knee_min)
    polygon = (-0.2, 0.1)
    for xd, moves in ((0.2, False), (1.0, True)):
        s = recovery.stride_update(c0, st, GP, pre, -0.08, xd, -0.08, 0.0, 1e-3, reach, polygon)
        assert (float(s.rate) > 1.0) == moves, xd
    # double support: the nominal walk keeps its timing; a base about to outrun the rear foot's reach ends it
    # sooner, at the rate that leaves the double support's rest to the time it has
    k = 2.0
    ds = PhaseInfo(jnp.asarray(0), jnp.asarray(k), jnp.asarray(TS + 0.05), jnp.asarray(0.0), jnp.asarray(True),
                   jnp.asarray(T0 + k * T + TS + 0.05))
    st = dataclasses.replace(initial_stride(jnp.float64), k=jnp.asarray(k))
    x_support = k * float(GP.S)
    for x, xd, target in ((x_support + 0.03, 0.15, 1.0), (x_support + float(reach) - 0.05, 1.0, 0.15 / 0.05)):
        s = recovery.stride_update(c0, st, GP, ds, x, xd, x, xd, 1e-3, reach)
        np.testing.assert_allclose(1.0 + float(s.rate_d) * float(c0.t_rate), target, rtol=1e-9)


def test_a_push_from_the_front_that_fells_none_is_survived_by_stepping_back():
    """A 50 N push from the front for 0.2 s at phase 0.15 of the cycle (early in step 2's single support)
    fells the walk without the step timing (none's critical push there is about 40 N,
    docs/results.md section 3); step_timing lands the swing foot behind its plan, behind the support foot,
    and walks on through the stop (docs/compensator.md section 13)."""
    from jaxbiped.study.single import run_single
    kw = dict(push_force=50.0, push_start=3.5, walk_steps=4, float64=False, overrides={"push.angle": np.pi})
    none = run_single(variant="none", **kw)
    timed = run_single(variant="step_timing", **kw)
    assert none["summary"]["fell"] == 1.0
    assert timed["summary"]["fell"] == 0.0 and timed["summary"]["diverged"] == 0.0
    # the swing (left) foot of step 2 lands behind the right (support) foot at 0.2 m, not 0.1 m ahead of it
    t, left = timed["t"], timed["feet"][:, 0, 0]
    landed = left[(t > 3.9) & (t < 4.1)]
    assert float(landed.min()) < 0.2 - 0.1, float(landed.min())


def test_the_walk_gains_a_step_while_its_last_one_cannot_capture():
    """In the walk's last step (k = walk_steps - 1), a DCM error whose prediction at touch-down lies beyond the
    landing foot's reach adds one step (``Stride.extra``), once; a small error, or the same error in an earlier
    step, adds none. The walk with the added step is the walk planned one step longer
    (docs/compensator.md section 13)."""
    c0 = dataclasses.replace(default_compensator(), footstep=jnp.asarray(1.0), timing=jnp.asarray(1.0))
    n = 4.0
    reach = kinematics.step_reach(pipeline.default_params().robot, GP.Hz, c0.knee_min)

    def update(e_xi, k, st=None):
        st = dataclasses.replace(initial_stride(jnp.float64), k=jnp.asarray(k)) if st is None else st
        x = k * float(GP.S)
        phase = PhaseInfo(jnp.asarray(1), jnp.asarray(k), jnp.asarray(0.2), jnp.asarray(0.0), jnp.asarray(True),
                          jnp.asarray(T0 + k * T + 0.2))
        return recovery.stride_update(c0, st, GP, phase, x, 0.0, x - e_xi, 0.0, 1e-3, reach, n_steps=n)

    assert float(update(0.15, n - 1.0).extra) == 1.0
    assert float(update(0.15, n - 1.0, update(0.15, n - 1.0)).extra) == 1.0  # latched, not counted per step
    assert float(update(0.005, n - 1.0).extra) == 0.0
    assert float(update(0.15, n - 2.0).extra) == 0.0
    # the walk with one added step is the walk planned with n + 1 steps, through its stop
    t = np.linspace(T0 + (n - 1.0) * T, T0 + (n + 1.0) * T + float(GP.t_stop) + 0.5, 200)
    st = initial_stride(jnp.float64)
    added = jax.vmap(lambda tt: gait.walk_reference(GP, tt, n, dataclasses.replace(st, extra=jnp.asarray(1.0))))(t)
    longer = jax.vmap(lambda tt: gait.walk_reference(GP, tt, n + 1.0, st))(t)
    for a, b in zip(jax.tree_util.tree_leaves(added), jax.tree_util.tree_leaves(longer)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
