"""The one loop (``pipeline.simulate``): a stop freezes the state, and the metrics do not depend on whether the
run is frozen at its end. (``rollout`` is ``simulate`` recording every sample's output; tests/pipeline/test_walk.py.)"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxbiped import metrics, pipeline


def _pushed(params, force):
    return dataclasses.replace(params, push=dataclasses.replace(params.push, force=jnp.asarray(force),
                                                                start=jnp.asarray(1.25)))


def test_observer_recording_and_freeze(params):
    """Two runs, one pushed to a fall: (1) the metrics observed with and without freezing are the same;
    (2) frozen, the state stops changing at the fall, not frozen the fall goes on; (3) the survivor's run is
    the same either way."""
    cfg = pipeline.Config(n_steps=1700, record_every=10)  # the 150 N push (from 1.25 s) fells it at about 1.53 s
    pb = jax.tree_util.tree_map(lambda *x: jnp.stack(x), _pushed(params, 10.0), _pushed(params, 150.0))
    s0 = jax.vmap(lambda p: pipeline.initial_state(cfg, p))(pb)

    @jax.jit
    @jax.vmap
    def run(p, s):
        free = pipeline.simulate(cfg, p, s, metrics.observer(freeze=False), record=lambda s, o: o.q)
        frozen = pipeline.simulate(cfg, p, s, metrics.observer(freeze=True), record=lambda s, o: o.q)
        return free, frozen

    (s_free, acc_free, q_free), (s_frozen, acc_frozen, q_frozen) = run(pb, s0)
    fell = np.asarray(acc_free.m.fell)
    assert fell.tolist() == [False, True]
    # the survivor: the same up to round-off in both programs (two programs in one jit, fused differently)
    for name, a, b in zip(metrics.FIELDS, acc_free.m, acc_frozen.m):
        np.testing.assert_allclose(np.asarray(a, float)[0], np.asarray(b, float)[0], err_msg=name, rtol=1e-4,
                                   atol=2e-4)
    # the falling run: a fall amplifies round-off, and float32 fusion differs between the programs
    # (docs/design-notes.md section 9), so its metrics agree only loosely: the fall time within a few steps
    # (measured 4 ms), the ZMP extremes (taken where the ZMP runs off the sole) within 2 mm (measured 0.56 mm),
    # the rest within 2 %
    for name, a, b in zip(metrics.FIELDS, acc_free.m, acc_frozen.m):
        tol = dict(t_fall=dict(rtol=0, atol=6e-3)).get(name, dict(rtol=2e-2, atol=2e-3))
        np.testing.assert_allclose(np.asarray(a, float)[1], np.asarray(b, float)[1], err_msg=name, **tol)
    t_fall = float(acc_frozen.m.t_fall[1])
    k = int(np.ceil((t_fall + 1e-9) / (cfg.step.dt * cfg.record_every)))  # first recorded sample after the fall
    q = np.asarray(q_frozen[1])
    assert np.all(q[k + 1:] == q[k])  # frozen
    assert not np.all(np.asarray(q_free[1])[k + 1:] == np.asarray(q_free[1])[k])  # not frozen: the fall goes on
    np.testing.assert_allclose(np.asarray(s_frozen.q[0]), np.asarray(s_free.q[0]), rtol=1e-5, atol=1e-6)  # the survivor
