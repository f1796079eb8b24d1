"""The benchmark's MJX rows (``--mjx``): MJX, MuJoCo's physics in JAX (``mujoco-mjx``, its "jax"
implementation), on the MuJoCo rows' task (``mujoco_rollout.ServoTask``), vmapped over the batch on JAX's
default backend, in a worker process of its own (``MjxSession``). MJX is optional: ``mjx_available``.
"""
from __future__ import annotations

import contextlib
import importlib
import io
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxbiped.study.bench.measure import log_stderr, loadavg, peak_rss_mb, steps_for, timed
from jaxbiped.study.bench.mujoco_rollout import ServoTask, import_mujoco

# XLA's CPU runtime (jax 0.10.2) deadlocks in MJX's program from batch 1024 on (every thread idle in its
# second step; 256 runs): MJX rows on a CPU stop at this batch (docs/performance.md section 13)
MJX_CPU_MAX_BATCH = 256


def import_mjx():
    """``mujoco.mjx``, imported on first use (ImportError without ``mujoco-mjx``)."""
    with contextlib.redirect_stdout(io.StringIO()):  # it prints why its optional Warp backend did not load
        return importlib.import_module("mujoco.mjx")


def mjx_available():
    """Whether MJX (``mujoco-mjx``, MuJoCo in JAX) can be imported."""
    try:
        import_mjx()
    except ImportError:
        return False
    return True


class MjxSession:
    """MJX (``mujoco.mjx``, MuJoCo's physics written in JAX, its "jax" implementation) on the C rollout's task
    (``ServoTask``: the same model, initial states and servo targets), vmapped over the batch and jitted on
    JAX's default backend (a GPU where there is one), in the process's default float (float32; float64 under
    ``jax_enable_x64``). A call steps every env ``n`` steps (a runtime argument: one compile per batch size)
    and returns the final (qpos, qvel) (batch, 9) each; the C rollout writes every step's state."""

    def __init__(self, spec):
        self.spec, self.mjx = spec, import_mjx()
        self.task = ServoTask()
        self.mx = self.mjx.put_model(self.task.m, impl="jax")
        self.dx = self.mjx.put_data(self.task.m, self.task.d, impl="jax")
        self.dtype = jnp.asarray(self.dx.qpos).dtype
        self.cache = {}  # batch -> (compiled, compile_s)

    def _program(self, batch):
        if batch not in self.cache:
            mjx, mx = self.mjx, self.mx

            def one(dx, v0, ctrl, n):
                def body(_, d):
                    new = mjx.step(mx, d)  # (put_data's int32 contact indices come back int64 under x64)
                    return jax.tree_util.tree_map(lambda a, b: b.astype(a.dtype), d, new)

                d = jax.lax.fori_loop(0, n, body, dx.replace(qvel=dx.qvel.at[0].set(v0), ctrl=ctrl))
                return d.qpos, d.qvel

            fn = jax.jit(jax.vmap(one, in_axes=(None, 0, 0, None)))
            tc = time.perf_counter()
            with jax.numpy_rank_promotion("allow"):  # (MJX's own code broadcasts ranks implicitly)
                compiled = fn.lower(self.dx, *self._inputs(batch), jnp.int32(1)).compile()
            self.cache[batch] = compiled, time.perf_counter() - tc
        return self.cache[batch]

    def _inputs(self, batch):
        return (jnp.asarray(self.task.base_speeds(batch), self.dtype),
                jnp.asarray(self.task.targets(batch), self.dtype))

    def run(self, batch, n_steps):
        """(qpos, qvel), each (batch, 9) numpy, after ``n_steps`` steps of every env."""
        compiled, _ = self._program(batch)
        return tuple(np.asarray(x) for x in jax.block_until_ready(
            compiled(self.dx, *self._inputs(batch), jnp.int32(n_steps))))

    def measure(self, batch):
        """One record, or None for a batch past ``MJX_CPU_MAX_BATCH`` on a CPU."""
        mujoco, _ = import_mujoco()
        if jax.default_backend() == "cpu" and batch > MJX_CPU_MAX_BATCH:
            log_stderr(f"  mjx      batch {batch:6d}: skipped (on a CPU MJX runs batches up to {MJX_CPU_MAX_BATCH}: "
                       "XLA's CPU runtime deadlocks in its program at larger ones)")
            return None
        compiled, compile_s = self._program(batch)
        args = (self.dx,) + self._inputs(batch)
        fixed = self.spec.get("n_steps")
        probe = 10
        tf = time.perf_counter()
        jax.block_until_ready(compiled(*args, jnp.int32(probe)))  # the first call, and a rate to size the rest
        first_s = time.perf_counter() - tf
        n_steps = fixed or steps_for(batch * probe / first_s, batch, self.spec["target_s"])
        jax.block_until_ready(compiled(*args, jnp.int32(n_steps)))  # untimed
        timing, out = timed(lambda: jax.block_until_ready(compiled(*args, jnp.int32(n_steps))), batch, n_steps,
                            self.spec["repeats"])
        fin = np.isfinite(np.asarray(out[0])).all(axis=1) & np.isfinite(np.asarray(out[1])).all(axis=1)
        dev = jax.local_devices()[0]
        rec = dict(engine="mjx", dtype=np.dtype(self.dtype).name, batch=batch, **timing,
                   compile_s=compile_s, peak_rss_mb=peak_rss_mb(), n_steps=n_steps, first_call_s=first_s,
                   controller="position servo (PD)", impl="jax", mujoco_version=mujoco.__version__,
                   backend=jax.default_backend(), device_kind=dev.device_kind, jax_version=jax.__version__,
                   xla_flags=os.environ.get("XLA_FLAGS", ""), diverged_fraction=float(1.0 - fin.mean()),
                   experiment="main", loadavg_1m=loadavg())
        log_stderr(f"  mjx      {rec['dtype']} batch {batch:6d}: {rec['env_steps_per_s']:.3e} env-steps/s "
                   f"(n_steps {n_steps}, {rec['backend']}, compile {compile_s:.1f} s, "
                   f"times {', '.join(f'{t:.3f}' for t in rec['times_s'])} s)")
        return rec


def mjx_session(spec):
    """(measure(batch) -> record, extra() -> {}) of the MJX worker (``MjxSession``)."""
    session = MjxSession(spec)
    return session.measure, lambda: {}
