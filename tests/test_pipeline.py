"""Integrator order, energy conservation in free flight, batching and compilation behaviour."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxbiped import integrator, model, pipeline


def _free_flight(dt, t_end=0.4):
    cfg = pipeline.Config(dt=dt, n_steps=int(round(t_end / dt)), record_every=1, controller="pd")
    params = pipeline.default_params()
    params = dataclasses.replace(params, pd=pipeline.PDGains(jnp.zeros(6), jnp.zeros(6), jnp.zeros(6)))
    q0 = jnp.array([0.0, 3.0, 0.2, 0.3, 0.5, -0.2, -0.4, 0.8, 0.1])
    qd0 = jnp.array([0.5, 1.0, 1.0, -2.0, 3.0, 1.0, 2.0, -1.0, 4.0])
    _, out = pipeline.rollout(cfg, params, pipeline.initial_state(cfg, params, q0, qd0))
    E = jax.jit(jax.vmap(lambda q, qd: sum(integrator.energy(params.robot, q, qd))))(out.q, out.qd)
    assert float(jnp.min(out.fz[:, 0])) == 0.0  # never touches the ground
    return float(jnp.max(jnp.abs(E - E[0])))


def test_free_flight_conserves_energy_at_first_order():
    errs = [_free_flight(dt) for dt in (1e-3, 5e-4, 2.5e-4)]
    assert errs[0] < 0.5  # J, of ~ 450 J total (relative 6e-4 at dt = 1 ms)
    ratios = [errs[0] / errs[1], errs[1] / errs[2]]
    np.testing.assert_allclose(ratios, 2.0, rtol=0.15)  # semi-implicit Euler: error O(dt)


def _stand(cfg):
    params = pipeline.default_params()
    q0 = model.standing_pose(params.robot, 0.6)
    return params, pipeline.initial_state(cfg, params, q0)


def test_vmapped_batch_equals_python_loop():
    cfg = pipeline.Config(n_steps=300, record_every=30, controller="pd")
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
    cfg = pipeline.Config(n_steps=20, record_every=10, controller="pd")
    params, s0 = _stand(cfg)
    pipeline.rollout(cfg, params, s0)
    before = pipeline.rollout._cache_size()
    p2 = dataclasses.replace(params, ground=dataclasses.replace(params.ground, k_n=jnp.array(3e6)),
                             push=dataclasses.replace(params.push, force=jnp.array(7.0)))
    pipeline.rollout(cfg, p2, dataclasses.replace(s0, q=s0.q + 1e-3))
    assert pipeline.rollout._cache_size() == before


def test_float32_rollout_runs_and_agrees_with_float64():
    cfg = pipeline.Config(n_steps=500, record_every=50, controller="pd")
    params, s0 = _stand(cfg)
    ref = pipeline.rollout(cfg, params, s0)[0].q
    cast = lambda tree: jax.tree_util.tree_map(lambda x: x.astype(jnp.float32), tree)
    q32 = pipeline.rollout(cfg, cast(params), cast(s0))[0].q
    assert q32.dtype == jnp.float32
    np.testing.assert_allclose(q32, ref, atol=2e-4)


def test_float32_step_stays_float32_with_x64_enabled():
    """The tests run with x64 on: no value of a float32 step may be a (strongly typed) float64, which would
    promote the run to float64 (the stacked stages of jaxbiped.soa once did that to weakly typed leaves)."""
    p = pipeline.canonical(pipeline.default_params(), jnp.float32)
    cfg = pipeline.Config(n_steps=1, record_every=1)
    s0 = pipeline.canonical(pipeline.initial_state(cfg, p, pipeline.walk_initial_pose(p)), jnp.float32)

    def strong_f64(jaxpr):  # the step's own equations (a jnp call's outputs are among them)
        return sum(getattr(v.aval, "dtype", None) == jnp.float64 and not v.aval.weak_type
                   for e in jaxpr.eqns for v in e.outvars)

    jx = jax.make_jaxpr(lambda p, s: pipeline._step(cfg, p, s))(p, s0)
    assert strong_f64(jx.jaxpr) == 0
    with jax.numpy_dtype_promotion("strict"):
        s1, out = jax.jit(lambda p, s: pipeline.step(cfg, p, s))(p, s0)
    assert all(x.dtype in (jnp.float32, jnp.int32, jnp.bool_) for x in jax.tree_util.tree_leaves((s1, out)))
