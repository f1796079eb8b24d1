"""The engine's plumbing: blocked evaluation equals plain vmap, blocks are aligned where cheap, Pieces equal
one call, the lane pool schedules its runs, and the CLI's CPU-device default obeys the user."""
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbiped import engine, metrics, pipeline
from jaxbiped.engine import batching, devices, options, runtime, segments
from jaxbiped.errors import UsageError


@pytest.mark.parametrize("n", [1, 7, 12])
def test_block_map_equals_vmap_for_any_batch(n):
    f = lambda a, b: {"s": jnp.sin(a) * b[0], "v": b * a}  # noqa: E731
    a = jnp.linspace(0.0, 1.0, n)
    b = jnp.arange(2.0 * n).reshape(n, 2)
    ref = jax.vmap(f)(a, b)
    out = jax.jit(engine.block_map(f, block=5))(a, b)  # 12 -> 3 blocks of 4; 7 -> 2 of 4 (one padded row)
    for k in ref:
        np.testing.assert_allclose(out[k], ref[k], rtol=1e-12)
        assert out[k].shape == ref[k].shape


def test_block_shape_aligns_rows_where_cheap():
    assert engine.block_shape(510, 512) == (1, 544)  # 512 rows would be a power of two: 544
    assert engine.block_shape(2048, 512) == (4, 544)
    assert engine.block_shape(1000, 512) == (2, 544)
    assert engine.block_shape(510, 384) == (2, 256)  # 288 would pad by more than 1/8
    assert engine.block_shape(512, 384) == (2, 288)
    assert engine.block_shape(2048, engine.UNBLOCKED) == (1, 2048)  # a share run whole keeps its rows
    assert engine.BLOCK == 384
    assert engine.block_shape(540) == (2, 288)  # the default map's chunk share per device
    assert engine.block_shape(2048) == (6, 352)  # the benchmark's batch 4096 on 2 devices
    assert engine.block_shape(1) == (1, 8) and engine.block_shape(3) == (1, 8)  # MIN_ROWS: the same bits as a big batch
    assert engine.block_shape(9) == (1, 9)  # padding 9 -> 32 would cost 3.6x: left as is
    assert engine.block_shape(100, 1 << 62) == (1, 100)  # 128 would pad by more than 1/8
    assert engine.block_shape(250, 1 << 62) == (1, 256)
    assert engine.block_shape(12, 5) == (3, 4)  # aligned rows would not fit a block of 5
    assert engine.padded_batch(1020, 2) == 1024 and engine.padded_batch(1020, 1) == 1024
    assert engine.padded_batch(7, 2) == 16 and engine.padded_batch(3, 1) == 8


def test_block_map_pads_to_aligned_rows():
    f = lambda a: {"s": jnp.sin(a) * 2.0}  # noqa: E731
    a = jnp.linspace(0.0, 1.0, 30)
    out = jax.jit(engine.block_map(f, block=1 << 62, align=8))(a)  # 30 -> 32 rows inside, 30 out
    np.testing.assert_allclose(out["s"], np.sin(np.asarray(a)) * 2.0, rtol=1e-6)
    assert out["s"].shape == (30,)


def test_pieces_equal_one_call():
    """engine.Pieces runs a batch as consecutive calls of the one-block program: same values and shapes as
    one call, one compiled program for the piece."""
    f = jax.jit(lambda a, b: {"s": jnp.sin(a) * b[:, 0], "v": b * a[:, None]})
    a = jnp.linspace(0.0, 1.0, 12)
    b = jnp.arange(24.0).reshape(12, 2)
    pieces = engine.Pieces(f, 1, 4)  # 12 rows -> 3 pieces of 4
    compiled = pieces.lower(a, b).compile()
    assert compiled.piece == 4 and compiled.nb == 3
    out, ref = compiled(a, b), f(a, b)
    for k in ref:
        np.testing.assert_allclose(out[k], ref[k], rtol=1e-12)
        assert out[k].shape == ref[k].shape
    assert "HloModule" in compiled.as_text()  # delegated to the piece's program
    for _ in range(2):  # called directly: compiled once for these shapes, then reused
        np.testing.assert_allclose(pieces(a, b)["s"], ref["s"], rtol=1e-12)
    assert len(pieces._compiled) == 1
    assert engine.Pieces(f, 1, 16).lower(a, b).compile()(a, b)["s"].shape == (12,)  # one block: a plain call


def test_cpu_devices_flag():
    assert "count=3" in runtime.cpu_devices_flag({"JAXBIPED_CPU_DEVICES": "3"})
    assert runtime.cpu_devices_flag({"JAXBIPED_CPU_DEVICES": "1"}) == ""
    user = "--xla_force_host_platform_device_count=5"
    assert runtime.cpu_devices_flag({"XLA_FLAGS": user, "JAXBIPED_CPU_DEVICES": "2"}) == user  # the user's flag wins
    assert runtime.cpu_devices_flag({"XLA_FLAGS": "--xla_foo=1", "JAXBIPED_CPU_DEVICES": "2"}).startswith("--xla_foo=1 ")
    for bad in ("0", "two", "-1"):
        with pytest.raises(UsageError, match="JAXBIPED_CPU_DEVICES"):
            runtime.cpu_devices_flag({"JAXBIPED_CPU_DEVICES": bad})


class _Toy:
    """A stand-in segment program for ``engine.LanePool``: a lane's state counts its steps, and its run
    falls after ``life`` steps (its parameter); the carry is ``metrics``' accumulator, so ``metrics.ended``
    (the pool's ``ended``) reads it. Records every call's live lanes."""

    def __init__(self, seg):
        self.seg, self.calls = seg, []

    def __call__(self, p, s, carry, i):
        live = ~np.asarray(metrics.ended(carry))
        n = np.where(live, np.minimum(self.seg, np.maximum(p["life"] - s["n"], 0)), 0)
        s = {"n": s["n"] + n}
        fell = carry.m.fell | (s["n"] >= p["life"])
        self.calls.append(int(live.sum()))
        return s, carry._replace(m=carry.m._replace(fell=fell, t_fall=np.where(fell & ~carry.m.fell, s["n"],
                                                                               carry.m.t_fall)))


def _toy_carry(p, s):
    one = metrics.init(np.float64)
    n = len(p["life"])
    return jax.tree_util.tree_map(lambda a: np.repeat(np.asarray(a)[None], n, 0), one)


@pytest.mark.parametrize("batch", [5, 17])  # feed batches smaller and larger than the pool's 12 lanes
def test_lane_pool_refills_and_packs_lanes(batch):
    """Every run ends once with its own result; ended lanes take pending runs, live lanes are packed into
    the fewest calls and calls without a live lane are skipped, so the lane-steps run are close to the runs'
    own lengths."""
    rng = np.random.default_rng(0)
    horizon, seg, piece, n_pieces = 300, 50, 4, 3
    life = rng.integers(20, 600, 41)  # lives beyond the horizon: the run reaches its end
    toy = _Toy(seg)
    pool = engine.LanePool(toy, piece, n_pieces, horizon, seg, _toy_carry, metrics.ended)
    got = {}

    def done(ids, carry):
        for r, f, t in zip(ids, carry.m.fell, carry.m.t_fall):
            assert r not in got
            got[int(r)] = (bool(f), float(t))

    feed = ((np.arange(k, min(k + batch, 41)), {"life": life[k:k + batch]},
             {"n": np.zeros(len(life[k:k + batch]), int)}) for k in range(0, 41, batch))
    pool.run(feed, done)
    assert sorted(got) == list(range(41))
    for r in range(41):
        assert got[r] == ((True, float(life[r])) if life[r] <= horizon else (False, np.inf)), r
    used = -(-np.minimum(life, horizon) // seg) * seg  # each run occupies its lane in whole segments
    assert pool.lane_steps == piece * seg * len(toy.calls) == piece * seg * pool.calls
    assert used.sum() <= pool.lane_steps <= used.sum() + n_pieces * piece * horizon // 2
    assert pool.lane_steps < 41 * horizon  # against every run taking its lane to the horizon
    assert min(toy.calls) >= 1  # no call without a live lane


def test_lane_pool_feed_makes_runs_from_ended_ones():
    """A feed that yields None ("nothing ready") and makes each chain's next run from its last one's result
    (as a per-point search would): every chain runs to its end, its runs one after the other, while the
    other chains use the free lanes; a feed that waits with nothing in flight is an error."""
    horizon, seg = 300, 50
    chains = {c: [] for c in range(3)}  # chain c: runs of lives 60, 120, 180, ... (c + 2 runs)
    ready, next_id = [], [0]
    owner = {}

    def start(c):
        life = 60 * (len(chains[c]) + 1)
        owner[next_id[0]] = c
        ready.append((np.array([next_id[0]]), {"life": np.array([life])}, {"n": np.zeros(1, int)}))
        next_id[0] += 1

    def feed():
        for c in chains:
            start(c)
        while any(len(chains[c]) < c + 2 for c in chains) or ready:
            yield ready.pop(0) if ready else None

    def done(ids, carry):
        for r, t in zip(ids, carry.m.t_fall):
            c = owner[int(r)]
            chains[c].append(float(t))
            if len(chains[c]) < c + 2:
                start(c)

    pool = engine.LanePool(_Toy(seg), 2, 2, horizon, seg, _toy_carry, metrics.ended)
    pool.run(feed(), done)
    assert chains == {c: [60.0 * (k + 1) for k in range(c + 2)] for c in chains}
    with pytest.raises(RuntimeError, match="nothing ready"):
        engine.LanePool(_Toy(seg), 2, 2, horizon, seg, _toy_carry, metrics.ended).run(iter([None]), done)


REPLICATED = r"""
import os, sys
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
import jax, jax.numpy as jnp, numpy as np
from jaxbiped import engine
from jaxbiped.engine import batching, devices
engine.enable_compilation_cache(sys.argv[1])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)

def f(a, b):  # a while loop, a bool and an int leaf, a leaf the result does not use
    s = jax.lax.fori_loop(0, 50, lambda i, x: jnp.sin(x) * 1.01 + b["w"][:, 0], a)
    return {"s": s, "n": b["k"] + 1, "up": s > 0.5}

n = 16
a = np.linspace(0.0, 1.0, n, dtype=np.float32)
b = {"w": np.arange(2.0 * n, dtype=np.float32).reshape(n, 2) / n, "k": np.arange(n, dtype=np.int32),
     "unused": np.ones((n, 3), np.float32)}
rep = engine.Replicated(f, jax.devices())
c = rep.lower(a, b).compile()
out = c(a, b)
ref = jax.jit(f)(a, b)
for k in ref:
    assert isinstance(out[k], np.ndarray) and out[k].shape == ref[k].shape and out[k].dtype == ref[k].dtype, k
    np.testing.assert_allclose(out[k], np.asarray(ref[k]), rtol=1e-6, atol=1e-6, err_msg=k)
# each replica ran its own half: the halves' results are those of the function on each half alone
half = jax.jit(f)(a[n // 2:], {k: v[n // 2:] for k, v in b.items()})
np.testing.assert_array_equal(out["s"][n // 2:], np.asarray(half["s"]))
assert "HloModule" in c.as_text() and c.as_text().count("ENTRY") == 1
try:
    rep.lower(a[:15], {k: v[:15] for k, v in b.items()})
    raise SystemExit("an odd batch was accepted")
except ValueError as e:
    assert "does not split over 2 devices" in str(e)
# the accelerators' path (one SPMD program over the devices, unblocked), taken here on the CPU devices
spmd = devices.sharded(lambda a, b: f(a, b), 2, platform="gpu")
assert not isinstance(spmd, devices.Pieces) and batching.block_rows(2, "gpu") == batching.UNBLOCKED
got = spmd(a, b)
for k in ref:
    np.testing.assert_allclose(np.asarray(got[k]), np.asarray(ref[k]), rtol=1e-6, atol=1e-6, err_msg=k)
assert len(got["s"].sharding.device_set) == 2  # left on the devices, split over them
print("cache entries", len(os.listdir(sys.argv[1])))
np.save(sys.argv[2], out["s"])
"""


@pytest.mark.slow
def test_replicated_runs_each_share_on_its_device_and_loads_from_the_cache(tmp_path):
    """engine.Replicated on 2 CPU devices (a fresh interpreter): the results equal the function's, each
    device's share computed as the function on that share alone; JAX's persistent cache holds the program,
    and a second process that loads it from there gets the same results bit for bit. The accelerators' path
    of ``engine.devices.sharded`` (SPMD, unblocked, results left on the devices) gives the same values."""
    import subprocess
    import sys

    script = tmp_path / "rep.py"
    script.write_text(REPLICATED)
    cache = tmp_path / "cache"
    outs = []
    for k in range(2):
        r = subprocess.run([sys.executable, str(script), str(cache), str(tmp_path / f"s{k}.npy")],
                           capture_output=True, text=True, timeout=300, env=dict(os.environ, JAX_PLATFORMS="cpu"))
        assert r.returncode == 0, r.stderr[-3000:]
        outs.append(np.load(tmp_path / f"s{k}.npy"))
    assert "cache entries 0" not in r.stdout
    np.testing.assert_array_equal(outs[0], outs[1])


def test_compiler_options_are_xla_defaults_unless_forced_and_blocks_follow_the_workload(monkeypatch):
    monkeypatch.delenv("JAXBIPED_EMITTERS", raising=False)
    monkeypatch.delenv("JAXBIPED_XLA_DEFAULTS", raising=False)
    # XLA's default (MLIR) emitters for every program: lanes give the same bits at any batch size
    assert engine.compiler_options() == engine.compiler_options(throughput=True) == {"xla_cpu_use_fusion_emitters": True}
    # the default map (3240 walks of 3000 steps) is compile-bound; a study of 10^9 lane-steps is not
    assert not engine.throughput_bound(3240 * 3000) and engine.throughput_bound(10**9)
    # a throughput-bound program's blocks follow its dtype (CPU devices); a compile-bound one's do not
    assert engine.lane_shape(4096, 2, True, "float32") == (1408, 3)
    assert engine.lane_shape(4096, 2, True, "float64") == engine.lane_shape(4096, 2) == (704, 6)
    monkeypatch.setenv("JAXBIPED_EMITTERS", "classic")
    assert engine.compiler_options(throughput=True) == engine.XLA_OPTIONS
    monkeypatch.setenv("JAXBIPED_EMITTERS", "mlir")
    assert engine.compiler_options() == engine.THROUGHPUT_OPTIONS
    monkeypatch.setenv("JAXBIPED_EMITTERS", "fast")
    with pytest.raises(UsageError, match="JAXBIPED_EMITTERS"):
        engine.compiler_options()


def test_the_package_face_re_exports_its_modules_names():
    """``jaxbiped.engine`` re-exports its modules' public names (the same objects, none private)."""
    assert engine.cpu_devices_flag is runtime.cpu_devices_flag and engine.jit is options.jit
    assert engine.compilation_cache_dir is runtime.compilation_cache_dir
    assert engine.enable_compilation_cache is runtime.enable_compilation_cache
    assert engine.lanes is segments.lanes and engine.LanePool is segments.LanePool
    assert engine.PROGRAMS is segments.PROGRAMS and engine.segment is segments.segment
    assert engine.pad_rows is batching.pad_rows and engine.Replicated is devices.Replicated
    for name in engine.__all__:
        assert not name.startswith("_") and hasattr(engine, name), name


def test_a_programs_cache_key_holds_its_observer():
    """``lanes`` and ``segment`` are cached per observer: the same factory shares a program, another does not
    (nothing is traced or compiled here)."""
    cfg = pipeline.Config(pipeline.StepConfig(dt=1e-3), n_steps=10, record_every=10)

    def other():
        return metrics.observer(freeze=False)

    a = engine.lanes(cfg, 30, metrics.observer, 1)
    assert engine.lanes(cfg, 30, metrics.observer, 1) is a
    assert engine.lanes(cfg, 30, other, 1) is not a
    assert engine.segment(cfg, metrics.observer, 1) is engine.segment(cfg, metrics.observer, 1)
    assert engine.segment(cfg, metrics.observer, 1) is not engine.segment(cfg, other, 1)
