"""The benchmark's jaxbiped rows: the sweep's own segment program (``engine.lanes``) on a batch of pushed
mid-walk runs, in a worker process of its own per dtype (``JaxbipedSession``), and the start state the workers
share (``warm_state_file``). What is timed: the package's face (``jaxbiped.study.bench``).
"""
from __future__ import annotations

import dataclasses
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxbiped import engine, metrics, pipeline
from jaxbiped.study.bench.measure import (DT, N_CONTACTS, PUSH_MAX_N, WALK_STEPS, WARM_T, guess, hlo_cost,
                                          log_stderr, loadavg, peak_rss_mb, steps_for, timed)


def warm_state_file(path, quick):
    """Write the batch's start state (npz of the State's leaves, float32): mid-walk after a warm-up rollout, or
    the walk's initial standing pose in quick mode."""
    params = pipeline.default_params()
    cfg = pipeline.Config(pipeline.StepConfig(dt=DT, n_contacts=N_CONTACTS), n_steps=int(round(WARM_T / DT)),
                          record_every=100)
    s0 = jax.jit(lambda p: pipeline.initial_state(cfg, p))(params)
    if not quick:
        s0, _ = pipeline.rollout(cfg, params, s0)
    leaves = jax.tree_util.tree_leaves(s0)
    if not all(np.all(np.isfinite(np.asarray(x))) for x in leaves):
        raise RuntimeError("warm-up walk diverged")
    np.savez(path, *[np.asarray(x) for x in leaves])


class JaxbipedSession:
    """The jaxbiped side of a worker, set up in its fresh process (XLA_FLAGS and x64 are read when JAX starts):
    ``measure(batch)`` -> record, ``extra()`` -> HLO costs of one unbatched step."""

    def __init__(self, spec):
        self.spec = spec
        self.dtype_name = spec["dtype"]
        if self.dtype_name == "float64":  # this worker's own process: before any of its arrays exist
            jax.config.update("jax_enable_x64", True)
        self.dtype = jnp.float64 if self.dtype_name == "float64" else jnp.float32
        self.controller = spec.get("controller", "walk")
        self.constant = spec.get("params", "batched") == "constant"
        params = pipeline.default_params()
        # A walk long enough for every call (batch 1 runs ~30 s of simulated time): no stop transition in the window.
        self.params = pipeline.canonical(dataclasses.replace(params, walk_steps=jnp.asarray(WALK_STEPS)), self.dtype)
        # the step of a sweep without the push-recovery baselines and the compensator's refinements, on flat
        # ground (the default map's): StepConfig.recovery, .refinements and .terrain off
        step = pipeline.StepConfig(dt=DT, n_contacts=N_CONTACTS, controller=self.controller, recovery=False,
                                   refinements=False, terrain=False)
        self.cfg0 = pipeline.Config(step, n_steps=1, record_every=1)
        template = jax.eval_shape(lambda p: pipeline.initial_state(self.cfg0, p), self.params)
        with np.load(spec["state_file"]) as z:
            leaves = [z[f"arr_{i}"] for i in range(len(z.files))]
        self.s0 = pipeline.canonical(jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(template), leaves),
                                     self.dtype)
        self.t0 = float(self.s0.t)
        self.cache = {}  # batch -> the compiled call, reused when a batch is measured again (interleaved rounds)

    def one_step_cost(self):
        """HLO costs of one unbatched step of the sweep's loop (the step and the metrics observer; the lanes do
        not freeze an ended run's state, ``engine.lanes``) with the new state kept (a loop of one step whose
        state is dropped would let XLA drop the dynamics)."""
        cfg = self.cfg0
        obs = metrics.observer()

        def one(p, s, acc):
            s_new, out = pipeline.step(cfg, p, s)
            return s_new, obs.update(acc, p, out, 1)  # not the first step

        return hlo_cost(engine.jit(one).lower(self.params, self.s0, metrics.init(self.dtype)).compile(), 1)

    def build(self, n_steps, n_dev):
        """The program timed: the sweep's own segment program (``engine.lanes``: every parameter runtime data,
        one value per env, sharded over the devices in blocks of engine.THROUGHPUT_BLOCK), compiled for throughput
        as a long sweep's is, here one segment of the whole window, or with constant parameters a plain vmap."""
        cfg = dataclasses.replace(self.cfg0, n_steps=n_steps)
        if not self.constant:
            return engine.lanes(cfg, n_steps, metrics.observer, n_dev, throughput=True, dtype=self.dtype_name)
        params, dtype = self.params, self.dtype

        def run_c(force, angle, start, s):  # the default parameters as compile-time constants
            push = dataclasses.replace(params.push, force=force, angle=angle, start=start,
                                       duration=jnp.asarray(0.1, dtype))
            return metrics.evaluate(cfg, dataclasses.replace(params, push=push), s)

        return engine.jit(jax.vmap(run_c, (0, 0, 0, None)), throughput=True)

    def inputs(self, batch, n_steps):
        """A different push (0-30 N, from behind or in front, 0.1 s) for every env, from the mid-walk state."""
        rng = np.random.default_rng(batch)
        force = rng.uniform(0.0, PUSH_MAX_N, batch)
        angle = np.where(rng.random(batch) < 0.5, 0.0, np.pi) + rng.uniform(-0.3, 0.3, batch)
        start = self.t0 + rng.uniform(0.0, 0.5 * n_steps * DT, batch)
        push = tuple(jnp.asarray(a, self.dtype) for a in (force, angle, start))
        if self.constant:
            return push + (self.s0,)
        pb = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), self.params)
        pb = dataclasses.replace(pb, push=dataclasses.replace(pb.push, force=push[0], angle=push[1], start=push[2],
                                                               duration=jnp.full(batch, 0.1, self.dtype)))
        sb = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), self.s0)
        carry = jax.vmap(metrics.observer().init)(pb, sb)
        return pb, sb, carry, jnp.zeros(batch, jnp.int32)

    def n_devices(self, batch):
        """The batch sharded over the local devices (the CLI makes one CPU device per core), as sweeps do; a
        batch that does not divide runs on one device."""
        if self.constant:
            return 1
        n = int(self.spec.get("n_devices") or len(jax.local_devices()))
        return n if batch % n == 0 else 1

    def prepare(self, batch):
        """Compile the call for ``batch`` and size its step count so that a call takes about target_s."""
        spec = self.spec
        fixed = spec.get("n_steps")
        n_steps = fixed or steps_for(guess("jaxbiped", batch) * (0.6 if self.dtype_name == "float64" else 1.0),
                                     batch, spec["target_s"])
        for attempt in range(2):
            args = self.inputs(batch, n_steps)
            tc = time.perf_counter()
            compiled = self.build(n_steps, self.n_devices(batch)).lower(*args).compile()
            compile_s = time.perf_counter() - tc
            tf = time.perf_counter()
            m = _metrics(jax.block_until_ready(compiled(*args)))
            first_s = time.perf_counter() - tf
            if fixed or attempt or 0.4 * spec["target_s"] <= first_s <= 2.5 * spec["target_s"]:
                break
            n_steps = steps_for(batch * n_steps / first_s, batch, spec["target_s"])
            log_stderr(f"  jaxbiped {self.dtype_name} batch {batch}: first call {first_s:.2f} s, resizing to "
                       f"{n_steps} steps")
        return compiled, args, n_steps, compile_s, first_s, m

    def measure(self, batch):
        """One record: the median of ``repeats`` timed calls after the untimed first one."""
        if batch not in self.cache:
            self.cache[batch] = self.prepare(batch)
        compiled, args, n_steps, compile_s, first_s, m = self.cache[batch]
        timing, _ = timed(lambda: jax.block_until_ready(compiled(*args)), batch, n_steps, self.spec["repeats"])
        n_dev = self.n_devices(batch)
        rec = dict(engine="jaxbiped", dtype=self.dtype_name, batch=batch, **timing,
                   compile_s=compile_s, peak_rss_mb=peak_rss_mb(), n_steps=n_steps, first_call_s=first_s,
                   controller=self.controller, xla_flags=os.environ.get("XLA_FLAGS", ""), n_devices=n_dev,
                   emitters="mlir" if engine.compiler_options(True)["xla_cpu_use_fusion_emitters"] else "classic",
                   backend=jax.default_backend(), jax_version=jax.__version__,
                   fell_fraction=float(np.mean(np.asarray(m.fell))),
                   diverged_fraction=float(np.mean(np.asarray(m.diverged))),
                   experiment=self.spec.get("experiment", "main"), loadavg_1m=loadavg())
        # XLA's cost analysis counts a while loop's body once (not times its trip count): per env-step = / batch.
        # The program is sharded (the analysis is per device) and runs a device's share in blocks of at most
        # engine.THROUGHPUT_BLOCK runs (a loop whose body, one block, is also counted once): per env-step = / rows.
        # blocks as engine.lanes runs them (CPU devices only)
        rows = engine.block_shape(batch // n_dev, engine.UNBLOCKED if self.constant
                                  else engine.block_rows(n_dev, None, True, self.dtype_name))[1]
        loop = " while(" in compiled.as_text()
        per_step = hlo_cost(compiled, rows * (1 if loop else n_steps))
        rec.update({f"hlo_{k}_per_env_step": v for k, v in per_step.items()})
        log_stderr(f"  jaxbiped {self.dtype_name:7s} batch {batch:6d}: {rec['env_steps_per_s']:.3e} env-steps/s "
                   f"(n_steps {n_steps}, compile {compile_s:.1f} s, "
                   f"times {', '.join(f'{t:.3f}' for t in rec['times_s'])} s)")
        return rec

    def extra(self):
        return {f"hlo_{k}_one_step": v for k, v in self.one_step_cost().items()}


def _metrics(out):
    """The ``Metrics`` of a timed call's result (the segment program returns (states, observer carry))."""
    return out if isinstance(out, metrics.Metrics) else out[1].m


def jaxbiped_session(spec):
    """(measure(batch) -> record, extra() -> dict of HLO costs of one unbatched step), see ``JaxbipedSession``."""
    session = JaxbipedSession(spec)
    return session.measure, session.extra
