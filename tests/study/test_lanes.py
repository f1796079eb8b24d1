"""Lane compaction (engine.LanePool through the sweep's Evaluator): a walk's result does not depend on the
lane it runs in, its neighbours, the segment at which it entered the pool or the segment length: bit for bit
the same as the walk run alone through the same program (tests/study/test_sweep.py compares sweeps with
one-run programs; tests/pipeline/test_engine.py has the pool's scheduling)."""
import dataclasses

import jax
import numpy as np
import pytest

from jaxbiped import engine, metrics
from jaxbiped.engine import options, segments
from jaxbiped.study import runner
from jaxbiped.study import spec as specs


def _pool_run(ev, program, params, states, order, batch, piece, n_pieces, seg):
    pool = engine.LanePool(program, piece, n_pieces, ev.horizon, seg, runner.fresh_carry, metrics.ended)
    got = {}

    def done(ids, carry):
        for j, r in enumerate(ids):
            got[int(r)] = tuple(np.asarray(getattr(carry.m, n))[j] for n in runner.FIELDS)

    rows = lambda t, idx: jax.tree_util.tree_map(lambda a: a[idx], t)  # noqa: E731
    pool.run(((order[k:k + batch], rows(params, order[k:k + batch]), rows(states, order[k:k + batch]))
              for k in range(0, len(order), batch)), done)
    return np.array([got[int(r)] for r in np.sort(order)], dtype=object), pool  # by run id


def test_a_walk_in_the_pool_is_bit_identical_to_the_walk_alone(lanes_spec):
    spec = specs.load_spec(lanes_spec)
    cols = specs.point_table(spec)
    ev = runner.Evaluator(spec, cols, runner.check(spec, cols), progress=False)
    # 650 steps: segments of 200, 200, 200 and 50
    assert (ev.piece, ev.n_pieces, ev.horizon, ev.seg_cfg.n_steps) == (12, 1, 650, 200)
    n = spec.n_runs  # 24: two chunks of 12 through a pool of 12 lanes
    swept = {}
    ev.run(cols, [slice(0, 12), slice(12, 24)], lambda k, m: swept.update({k: m}))
    res = {m: np.concatenate([swept[0][m], swept[1][m]]) for m in runner.FIELDS}
    assert res["fell"].any() and not res["fell"].all() and not res["diverged"].any()
    assert ev.lane_steps < n * ev.horizon  # the falls' lanes were refilled
    params, states = ev.inputs(cols, slice(0, n))
    program = ev.compiled()
    ref = np.array([[res[m][r] for m in runner.FIELDS] for r in range(n)], dtype=object)
    # shuffled and fed 5 at a time: other lanes, other neighbours, other entry segments
    order = np.random.default_rng(0).permutation(n)
    shuffled, _ = _pool_run(ev, program, params, states, order, 5, 12, 1, 200)
    np.testing.assert_array_equal(shuffled.astype(float), ref.astype(float))
    # alone: the only live lane of its pool
    for r in (0, 7, 19):
        alone, _ = _pool_run(ev, program, params, states, np.array([r]), 1, 12, 1, 200)
        np.testing.assert_array_equal(alone[0].astype(float), ref[r].astype(float), err_msg=f"run {r}")
    # one segment of the whole horizon: the same arithmetic as 200 + 200 + 200 + 50
    whole = dataclasses.replace(ev.seg_cfg, n_steps=ev.horizon)
    once = runner._compile_evaluator(engine.lanes(whole, ev.horizon, metrics.observer, 1), spec, cols, 12, runner.config(spec))[0]
    one, _ = _pool_run(ev, once, params, states, np.arange(n), 12, 12, 1, ev.horizon)
    np.testing.assert_array_equal(one.astype(float), ref.astype(float))


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_a_walk_gives_the_same_bits_at_any_chunk_size_and_workload(lanes_spec, monkeypatch, dtype):
    """The same sweep in chunks of 12 (a pool of 12 lanes) and of 7 (a pool of 8: ``engine.MIN_ROWS``
    rounding), compile-bound and throughput-bound (engine.THROUGHPUT_LANE_STEPS): every run's outcome, fall
    time and margins bit for bit the same, in float32 and float64, with the step timing's walks among them
    (XLA's default emitters, docs/performance.md section 7; the suite compiles with the classic emitters,
    conftest.py)."""
    monkeypatch.setenv("JAXBIPED_EMITTERS", "mlir")
    lanes_spec.write_text(lanes_spec.read_text().replace('dtype = "float32"', f'dtype = "{dtype}"'))
    spec = specs.load_spec(lanes_spec)
    cols = specs.point_table(spec)
    all_p = runner.check(spec, cols)
    res = {}
    for big, chunk in ((False, 12), (True, 7)):
        monkeypatch.setattr(options, "THROUGHPUT_LANE_STEPS", 1 if big else 1e18)
        spec.chunk_size = chunk
        ev = runner.Evaluator(spec, cols, all_p, progress=False)
        assert ev.throughput is big
        assert ("lanes", ev.seg_cfg, ev.horizon, metrics.observer, ev.n_dev, big, dtype, "mlir") in segments.PROGRAMS
        got = {}
        chunks = [slice(k, min(k + chunk, spec.n_runs)) for k in range(0, spec.n_runs, chunk)]
        ev.run(cols, chunks, lambda k, m: got.update({k: m}))
        res[big] = {m: np.concatenate([got[k][m] for k in range(len(chunks))]) for m in runner.FIELDS}
    assert res[False]["fell"].any() and not res[False]["fell"].all()
    for m in runner.FIELDS:
        np.testing.assert_array_equal(res[True][m], res[False][m], err_msg=m)
