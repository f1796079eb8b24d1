"""Integrator order, energy conservation in free flight, batching and compilation behaviour."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxbiped.physics import integrator
from jaxbiped import pipeline
from jaxbiped.study import paths
from jaxbiped.physics import kinematics
from jaxbiped import params as jparams


def _free_flight(dt, t_end=0.4):
    cfg = pipeline.Config(pipeline.StepConfig(dt=dt, controller="pd"), n_steps=int(round(t_end / dt)),
                          record_every=1)
    params = pipeline.default_params()
    params = dataclasses.replace(params, pd=jparams.PDGains(jnp.zeros(6), jnp.zeros(6), jnp.zeros(6)))
    q0 = jnp.array([0.0, 3.0, 0.2, 0.3, 0.5, -0.2, -0.4, 0.8, 0.1])
    qd0 = jnp.array([0.5, 1.0, 1.0, -2.0, 3.0, 1.0, 2.0, -1.0, 4.0])
    _, out = pipeline.rollout(cfg, params, pipeline.initial_state(cfg, params, q0, qd0))
    E = jax.jit(jax.vmap(lambda q, qd: sum(integrator.energy(params.robot, q, qd))))(out.q, out.qd)
    assert float(jnp.min(out.fz[:, 0])) == 0.0  # never touches the ground
    return float(jnp.max(jnp.abs(E - E[0])))


def test_free_flight_conserves_energy_at_first_order():
    errs = [_free_flight(dt) for dt in (1e-3, 5e-4)]  # (dt is static: a program per value)
    assert errs[0] < 0.5  # J, of ~ 450 J total (relative 6e-4 at dt = 1 ms)
    np.testing.assert_allclose(errs[0] / errs[1], 2.0, rtol=0.15)  # semi-implicit Euler: error O(dt)


def _stand(cfg):
    params = pipeline.default_params()
    q0 = kinematics.standing_pose(params.robot, 0.6)
    return params, pipeline.initial_state(cfg, params, q0)


def test_vmapped_batch_equals_python_loop():
    cfg = pipeline.Config(pipeline.StepConfig(controller="pd"), n_steps=300, record_every=30)
    params, s0 = _stand(cfg)
    forces = jnp.array([0.0, 20.0, -35.0, 50.0])
    push = dataclasses.replace(params.push, start=jnp.array(0.05), duration=jnp.array(0.1))

    def run(f):
        p = dataclasses.replace(params, push=dataclasses.replace(push, force=f))
        return pipeline.rollout(cfg, p, s0)[0].q

    batched = jax.jit(jax.vmap(run))(forces)
    for i, f in enumerate(forces):
        np.testing.assert_allclose(batched[i], run(f), rtol=1e-12, atol=1e-12)
    assert float(jnp.abs(batched[3] - batched[0]).max()) > 1e-3  # the push did something


def test_new_values_do_not_recompile():
    cfg = pipeline.Config(pipeline.StepConfig(controller="pd"), n_steps=20, record_every=10)
    params, s0 = _stand(cfg)
    pipeline.rollout(cfg, params, s0)
    before = pipeline.rollout._cache_size()
    p2 = dataclasses.replace(params, ground=dataclasses.replace(params.ground, k_n=jnp.array(3e6)),
                             push=dataclasses.replace(params.push, force=jnp.array(7.0)))
    pipeline.rollout(cfg, p2, dataclasses.replace(s0, q=s0.q + 1e-3))
    assert pipeline.rollout._cache_size() == before


def test_float32_rollout_runs_and_agrees_with_float64():
    cfg = pipeline.Config(pipeline.StepConfig(controller="pd"), n_steps=500, record_every=50)
    params, s0 = _stand(cfg)
    ref = pipeline.rollout(cfg, params, s0)[0].q
    cast = lambda tree: jax.tree_util.tree_map(lambda x: x.astype(jnp.float32), tree)
    q32 = pipeline.rollout(cfg, cast(params), cast(s0))[0].q
    assert q32.dtype == jnp.float32
    np.testing.assert_allclose(q32, ref, atol=2e-4)


def test_float32_step_stays_float32_with_x64_enabled():
    """The tests run with x64 on: no value of a float32 step may be a (strongly typed) float64, which would
    promote the run to float64 (the stacked stages of jaxbiped.physics.algebra once did that to weakly typed leaves)."""
    p = pipeline.canonical(pipeline.default_params(), jnp.float32)
    cfg = pipeline.Config(n_steps=1, record_every=1)
    s0 = pipeline.canonical(pipeline.initial_state(cfg, p, pipeline.walk_initial_pose(p)), jnp.float32)

    def strong_f64(jaxpr):  # the step's own equations (a jnp call's outputs are among them)
        return sum(getattr(v.aval, "dtype", None) == jnp.float64 and not v.aval.weak_type
                   for e in jaxpr.eqns for v in e.outvars)

    jx = jax.make_jaxpr(lambda p, s: pipeline._step(cfg.step, p, s))(p, s0)
    assert strong_f64(jx.jaxpr) == 0
    with jax.numpy_dtype_promotion("strict"):
        s1, out = jax.jit(lambda p, s: pipeline.step(cfg, p, s))(p, s0)
    assert all(x.dtype in (jnp.float32, jnp.int32, jnp.bool_) for x in jax.tree_util.tree_leaves((s1, out)))


def _hetero_batch(n):
    """n runs that differ in every kind of parameter the step reads (robot masses and lengths, gait, ground,
    gains, push, compensator kind and order), from standing: a batch layout error (a reduction over the
    batch, a run reading another's parameters) changes their values."""
    
    p = pipeline.default_params()
    pb = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), p)
    rng = np.random.default_rng(1)

    def vary(path, rel):  # every entry of the leaf scaled by its own random factor in [1 - rel, 1 + rel]
        nonlocal pb
        group, field = path.split(".")
        obj = getattr(pb, group)
        x = np.asarray(getattr(obj, field))
        x = jnp.asarray(x * (1.0 + rel * rng.uniform(-1.0, 1.0, x.shape)))
        pb = dataclasses.replace(pb, **{group: dataclasses.replace(obj, **{field: x})})

    for path, rel in [("robot.m_seg", 0.1), ("robot.m_base", 0.1), ("robot.l_shank", 0.02), ("gait.T", 0.05),
                      ("ground.k_n", 0.3), ("ground.mu", 0.2), ("imp.Ku", 0.1)]:
        vary(path, rel)
    pb = paths.set_path(pb, "push.force", jnp.asarray(np.linspace(0.0, 90.0, n)))
    pb = paths.set_path(pb, "push.start", jnp.asarray(np.linspace(1.5, 1.7, n)))
    pb = paths.set_path(pb, "comp.kind", jnp.asarray(np.arange(n) % 3, float))
    pb = paths.set_path(pb, "comp.order", jnp.asarray(np.where(np.arange(n) % 2, 3.0, 5.0)))
    cfg = pipeline.Config(pipeline.StepConfig(dt=1e-3), n_steps=1, record_every=1)
    s0 = jax.vmap(lambda q: pipeline.initial_state(cfg, q, pipeline.walk_initial_pose(q)))(pb)
    return pb, s0


def test_batch_last_evaluate_equals_vmapped_evaluate():
    """metrics.evaluate_batch (the sweep's path: the step traced on per-run vectors, batch-last) gives the
    same metrics as vmap(metrics.evaluate), for runs that differ in every
    kind of parameter, over the start transition, a push and the compensator, to 1e-9 (float64; this test
    process raises on rank promotion, so a per-run vector meeting a batch-last array unbatched is an error).
    The metrics fold every step's state and contact, so a layout error in any step shows in them."""
    from jaxbiped import metrics

    n = 5
    pb, s0 = _hetero_batch(n)
    cfg = pipeline.Config(pipeline.StepConfig(dt=1e-3), n_steps=2200, record_every=1)
    ref = jax.jit(jax.vmap(lambda p, s: metrics.evaluate(cfg, p, s)))(pb, s0)
    got = jax.jit(lambda p, s: metrics.evaluate_batch(cfg, p, s))(pb, s0)
    assert bool(np.any(np.asarray(ref.fell))) and not bool(np.all(np.asarray(ref.fell)))  # a mixed batch
    # atol 1e-9 (a nanometre, a nanosecond): the two programs round differently, and the falling run's minimum
    # margin amplifies it to ~1e-10 (a layout error changes values at the millimetre scale); the peak torque
    # of the falling run [N m] moves by 3e-8 relative
    for k in ref._fields:
        tol = 1e-7 if k == "tau_max_Nm" else 1e-9
        np.testing.assert_allclose(np.asarray(getattr(got, k), float), np.asarray(getattr(ref, k), float),
                                   rtol=tol, atol=1e-9, err_msg=k)
    # a batch of one (the benchmark's batch 1): (batch,) = (1,) broadcasts with anything, so only values tell
    one = jax.tree_util.tree_map(lambda x: x[3:4], (pb, s0))
    got1 = jax.jit(lambda p, s: metrics.evaluate_batch(cfg, p, s))(*one)
    for k in ref._fields:
        assert np.shape(getattr(got1, k)) == (1,), k
        np.testing.assert_allclose(np.asarray(getattr(got1, k), float), np.asarray(getattr(ref, k), float)[3:4],
                                   rtol=1e-9, atol=1e-9, err_msg=k)


def test_hold_false_keeps_the_carry_and_lets_an_ended_runs_state_go_on():
    """simulate(hold=False), the sweep's lanes (engine.lanes): the metrics are those of the frozen runs, the
    runs that did not end have the same final state, and a run that fell goes on stepping (its state is
    discarded by the caller), with a horizon cutting the runs short too. To 1e-9, not bit for bit: the two are
    different programs, which XLA fuses differently (measured: 4e-15 m on a margin)."""
    from jaxbiped import metrics

    pb, s0 = _hetero_batch(5)
    cfg = pipeline.Config(pipeline.StepConfig(dt=1e-3), n_steps=2200, record_every=1)

    def run(hold, horizon=None):
        return jax.jit(lambda p, s: pipeline.simulate(cfg, p, s, metrics.observer(), batch_last=True,
                                                      horizon=horizon, hold=hold)[:2])(pb, s0)

    (s_h, c_h), (s_g, c_g) = run(True), run(False)
    fell = np.asarray(c_h.m.fell)
    assert fell.any() and not fell.all()
    same = lambda a, b: np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float),  # noqa: E731
                                                   rtol=1e-9, atol=1e-9)
    jax.tree_util.tree_map(same, c_h, c_g)
    same(np.asarray(s_g.q)[~fell], np.asarray(s_h.q)[~fell])
    # the fallen runs' frozen state is where they fell; without hold they went on from there
    assert np.all(np.abs(np.asarray(s_g.q)[fell] - np.asarray(s_h.q)[fell]).max(axis=1) > 1e-3)
    # past a horizon (1500 steps) the carry is kept either way; the state goes on only without hold
    (s_h, c_h), (s_g, c_g) = run(True, 1500), run(False, 1500)
    jax.tree_util.tree_map(same, c_h, c_g)
    np.testing.assert_allclose(np.asarray(s_h.t), 1.5, rtol=1e-12)  # t: a sum of 1500 steps of 1 ms
    np.testing.assert_allclose(np.asarray(s_g.t), 2.2, rtol=1e-12)
