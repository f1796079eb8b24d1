"""Test configuration and shared fixtures.

Physics comparisons run in float64 and silent rank broadcasting is an error (a per-run vector meeting a
batch axis unbatched fails loudly). Tests that start fresh interpreters (the CLI as a user runs it, SIGKILL,
several processes) are marked ``slow``; CI runs them too (``-m "not slow"`` skips them locally)."""
import os
import tempfile
import textwrap

from jaxbiped.engine import XLA_OPTIONS  # noqa: E402  (imports JAX, creates no backend)

# The package compiles its compile-bound programs with XLA_OPTIONS (engine.compiler_options; throughput-bound
# ones with THROUGHPUT_OPTIONS, per compilation, which overrides these flags); the tests' own jax.jit programs
# get XLA_OPTIONS as flags (a third less compile time than XLA's defaults). The tests also compile with LLVM's
# optimizations off (xla_backend_optimization_level=0) and without its expensive passes: most of the suite's
# time is XLA compiling programs that then run for a second or less, and at level 0 they compile in about half
# the time and run about 3x slower (measured: suite 24 -> 15 minutes on 2 cores, docs/performance.md
# section 14). The arithmetic is the same IEEE arithmetic either way (no fast-math reassociation at any level),
# and every comparison in the suite is between programs compiled with the same flags or within a tolerance.
# Set before JAX creates its backend, and inherited by the CLI processes the tests start.
os.environ["XLA_FLAGS"] = " ".join([os.environ.get("XLA_FLAGS", ""), "--xla_backend_optimization_level=0",
                                    "--xla_llvm_disable_expensive_passes=true"]
                                   + [f"--{k}={str(v).lower()}" for k, v in XLA_OPTIONS.items()]).strip()

import jax
import jax.numpy as jnp
import numpy as np
import pytest

# The CLI's compilation cache (jaxbiped.engine.compilation_cache_dir): CLI runs in tests (in process and as
# subprocesses) use a shared cache in the temp directory, not the user's ~/.cache.
os.environ.setdefault("JAXBIPED_CACHE_DIR", os.path.join(tempfile.gettempdir(), f"jaxbiped-test-xla-cache-{os.getuid()}"))
# The package's programs are compiled with XLA's classic CPU fusion emitters in the suite: they compile the
# step about a third faster (the suite took 15.5 min with the default, MLIR emitters, against ~10 min), and
# what the tests check does not depend on them, except the bits of a lane at another batch size
# (docs/performance.md section 7), which tests/study/test_lanes.py checks under the default emitters
os.environ.setdefault("JAXBIPED_EMITTERS", "classic")

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
# The backend is created now, with the flags above (one CPU device): a CLI run in process later sets its own
# XLA_FLAGS (a device per core), which would otherwise decide the device count of every test after it
jax.devices()

from jaxbiped import cli, engine, pipeline  # noqa: E402

# In-process tests share the same cache: a program compiled by one test (or xdist worker) is loaded by the
# next that builds it (most of the suite's time is XLA compiling the walk's step).
engine.enable_compilation_cache(engine.compilation_cache_dir())
from jaxbiped.params import default_robot  # noqa: E402


@pytest.fixture
def robot():
    """The default robot, float64."""
    return default_robot()


@pytest.fixture
def params():
    """The package's default parameters, float64."""
    return pipeline.default_params()


@pytest.fixture
def random_states(robot):
    """Five random configurations and velocities (q, qd), each (5, 9): legs bent within their range, base
    pitched and moving; for comparisons against an independent reference."""
    rng = np.random.default_rng(7)
    q = rng.uniform(-0.5, 0.5, (5, 9))
    q[:, 1] = rng.uniform(0.5, 0.7, 5)
    q[:, [4, 7]] = rng.uniform(0.1, 1.2, (5, 2))  # knees flexed
    qd = rng.normal(0.0, 1.0, (5, 9))
    return jnp.asarray(q), jnp.asarray(qd)


TINY_SPEC = """
[sweep]
name = "tiny"
duration = 1.6
cycle_step = 0
chunk_size = 4
[defaults]
walk_steps = 1
"push.start" = 1.2
[[axis]]
name = "push.force"
values = [0.0, 10.0]
[[axis]]
name = "comp.variant"
values = ["none", "quintic"]
"""


@pytest.fixture
def tiny_spec(tmp_path):
    """Path of a 4-run sweep file (2 forces x 2 compensator variants, 1.6 s each)."""
    p = tmp_path / "tiny.toml"
    p.write_text(textwrap.dedent(TINY_SPEC))
    return p


@pytest.fixture
def run_cli(capsys):
    """Run the CLI in this process: run_cli(argv) -> (exit status, stdout, stderr)."""
    def run(argv):
        try:
            rc = cli.main(argv)
        except SystemExit as e:  # argparse's own errors
            rc = e.code
        out = capsys.readouterr()
        return rc, out.out, out.err

    return run



# A warm-started float32 map whose strong pushes fall within its 0.65 s walks: lane compaction refills lanes.
# tests/study/test_lanes.py and the bench's study row run it through the same compiled program (shared
# through the compilation cache).
LANES_SPEC = """
[sweep]
name = "lanes"
dtype = "float32"
seed = 1
chunk_size = 12
cycle_step = 2
warm_start = 0.05
duration = 0.65
[defaults]
walk_steps = 6
"push.duration" = 0.2
[[axis]]
name = "comp.variant"
values = ["none", "step_timing"]
[[axis]]
name = "push.force"
values = [20.0, 160.0, 300.0]
[[axis]]
name = "push.phase"
values = [0.1, 0.6]
[ensemble]
n = 2
[ensemble.perturb]
"push.force" = {cell = 1.0}
"""


@pytest.fixture
def lanes_spec(tmp_path):
    """Path of a 24-run warm-started float32 sweep file (chunks of 12, 0.65 s walks; most of its pushes fall
    within them)."""
    p = tmp_path / "lanes.toml"
    p.write_text(LANES_SPEC)
    return p
