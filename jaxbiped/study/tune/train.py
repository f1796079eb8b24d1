"""The optimization: optax on the unconstrained gains z (``jaxbiped.study.tune.spec``), the jitted update and
the loop (``tune``).

Gradient handling:

* Forward mode: one tangent per tuned gain, carried along the walk with it (vmapped over the gains); no
  state is stored, so memory does not grow with the window. For the few gains a spec tunes (at most 8) it
  is cheaper than reverse mode in every way: on the paper compensator's spec (24 runs, 4 gains by AD, 0.8 s
  windows) an iteration takes 1.5 s against 6.3 s and the update compiles in about a third of the time,
  with the same iterates to round-off (docs/performance.md section 11).
* Per-run gradients (vmapped over the runs) are norm-clipped at ``clip_run`` before the batch mean, so no
  single run near a fall (norms up to ~20 against a median ~0.05) steers the update; optax then clips the
  mean's norm (``clip_by_global_norm``) and skips a non-finite update (``apply_if_finite``).
* The discrete parts of the compensator's state machine: the dead-zone start (|d| > d0) and the ZMP trigger
  (|d| <= d0) are events whose time does not move under automatic differentiation, but f(d) and f'(d) vanish
  at d0, so the command is continuous across them and d0's gradient (through f's shape) is the exact
  derivative of the time-discretized objective between events. The height trigger |u| >= h_max is a pure
  comparison: the automatic gradient with respect to ``h_max`` is exactly 0. A parameter given
  ``grad = "fd"`` in the spec gets its gradient from a central difference of each run's objective instead
  (z step ``fd_step``; the 2k perturbed points in one vmapped forward pass of the same jitted update); the
  default spec does so for ``h_max``, ``--grad fd`` for every gain.
"""
from __future__ import annotations

import dataclasses
import math
import time
from typing import NamedTuple

import numpy as np

import jax
import jax.numpy as jnp
import optax

from jaxbiped import engine
from jaxbiped.errors import SpecError
from jaxbiped.study.tune.objective import make_run_objective, prefix_states
from jaxbiped.study.tune.spec import (DCM_GAINS, STEP_GAINS, TERMS, TuneSpec, batch_params, gains, initial_z)

def make_optimizer(spec: TuneSpec, learning_rate=None, optimizer=None):
    """optax: clip the (batch mean) gradient's global norm at ``clip_norm``, then the optimizer; an update with
    a non-finite gradient is skipped (``apply_if_finite``) up to 5 times in a row."""
    lr = spec.learning_rate if learning_rate is None else learning_rate
    name = spec.optimizer if optimizer is None else optimizer
    base = getattr(optax, name)(lr)
    return optax.apply_if_finite(optax.chain(optax.clip_by_global_norm(spec.clip_norm), base), 5)


class StepInfo(NamedTuple):
    """What one tuning update reports (before the update: J, terms and gradients are at the input z)."""

    J: object  # () batch mean objective
    terms: object  # (3,) batch mean of the unweighted terms
    fell: object  # (B,) bool
    grad: object  # (n,) the gradient handed to optax (per-run clipped, batch mean)
    grad_raw: object  # (n,) the batch mean gradient before the per-run clip
    run_grads: object  # (B, n) per-run gradients before the clip
    run_grad_norm: object  # (B,) per-run gradient norms before the clip
    J_runs: object  # (B,) per-run objectives


def make_train_step(spec: TuneSpec, opt):
    """The jitted update: (z, opt_state, params, states) -> (z, opt_state, StepInfo).

    Per-run gradients (vmapped over the runs), in forward mode for the "ad" parameters (one JVP per parameter,
    vmapped over them, the primal walk computed once) and a central difference of the run's objective (z step
    ``fd_step``) for the "fd" ones; each run's gradient norm is clipped at ``clip_run`` (a run through a
    fall's contact chaos has gradients ~30x the others'), then averaged and handed to optax (which clips the
    mean's norm at ``clip_norm``)."""
    Ji = make_run_objective(spec)
    fd_idx = [i for i, p in enumerate(spec.params) if p.grad == "fd"]
    ad_idx = [i for i, p in enumerate(spec.params) if p.grad == "ad"]

    E = np.eye(len(spec.params))[ad_idx]  # the tangents: one unit vector per "ad" parameter

    def value_and_grad(z, params, state):  # the tangents vmapped; the primal walk runs once
        v, dv, aux = jax.vmap(lambda t: jax.jvp(lambda zz: Ji(zz, params, state), (z,), (t,), has_aux=True),
                              out_axes=(None, 0, None))(jnp.asarray(E, z.dtype))
        return (v, aux), jnp.zeros(z.shape, z.dtype).at[jnp.asarray(ad_idx)].set(dv)

    vg = jax.vmap(value_and_grad, in_axes=(None, 0, 0))
    fwd = jax.vmap(Ji, in_axes=(None, 0, 0))
    h = spec.fd_step
    c = spec.clip_run

    def train_step(z, opt_state, params, states):
        if ad_idx:
            (v, (terms, fell)), g = vg(z, params, states)
        else:  # all by finite differences: no tangents
            v, (terms, fell) = fwd(z, params, states)
            g = jnp.zeros(v.shape + z.shape, z.dtype)
        if fd_idx:  # all 2k perturbed points in one vmapped forward pass (one copy of the window in the graph)
            E = jnp.zeros((len(fd_idx), z.shape[0]), z.dtype).at[jnp.arange(len(fd_idx)), jnp.asarray(fd_idx)].set(h)
            Z = jnp.concatenate([z[None] + E, z[None] - E], axis=0)
            Jpm = jax.vmap(lambda zz: fwd(zz, params, states)[0])(Z)  # (2k, B)
            k = len(fd_idx)
            g = g.at[:, jnp.asarray(fd_idx)].set(((Jpm[:k] - Jpm[k:]) / (2.0 * h)).T)
        n = jnp.sqrt(jnp.sum(g * g, axis=1))
        scale = jnp.where(n > c, c / jnp.where(n > 0, n, 1.0), 1.0)
        g_mean = jnp.mean(g * scale[:, None], axis=0)
        updates, opt_state = opt.update(g_mean, opt_state, z)
        z = optax.apply_updates(z, updates)
        info = StepInfo(jnp.mean(v), jnp.mean(terms, axis=0), fell, g_mean, jnp.mean(g, axis=0), g, n, v)
        return z, opt_state, info

    return engine.jit(train_step)


@dataclasses.dataclass
class TuneResult:
    """What ``tune`` returns: the kept point z (n_params,) and its gains {path: SI value}, the start gains, and
    the iterations' records."""

    z: np.ndarray
    gains: dict
    default_gains: dict
    history: list  # per iteration: dict(iteration, J, terms, fell, grad(_norm, _raw), run_grad_norm, gains, wall_s)
    best_iteration: int
    wall_s: float
    step_fn: object  # the jitted update (z, opt_state, params, states) -> (z, opt_state, StepInfo)
    opt: object  # the optax transformation (opt.init(z) gives a state for step_fn)
    params: object  # batched training Params
    states: object  # batched window start states
    d_prefix_max: float


def tune(spec: TuneSpec, iterations=None, learning_rate=None, optimizer=None, log=print):
    """Run the optimization on the training pushes. Returns a TuneResult; the gains kept are those of the
    iteration with the lowest objective (the last evaluated point included)."""
    try:
        engine.require_x64(spec.dtype)
    except ValueError as e:
        raise SpecError(f"tune.dtype = 'float64': {e}")
    dtype = jnp.float64 if spec.dtype == "float64" else jnp.float32
    t0 = time.time()
    params, cols, _ = batch_params(spec, "train")
    n = int(params.comp.d0.shape[0])
    log(f"tune {spec.name!r}: {n} training pushes, window {spec.window:g} s from {spec.lead:g} s before each push "
        f"({spec.n_window} steps), {spec.dtype}")
    states, dmax, mode = prefix_states(spec, params)
    check_prefix(spec, params, states, dmax, mode, t0, log)
    opt = make_optimizer(spec, learning_rate, optimizer)
    step_fn = make_train_step(spec, opt)
    z = jnp.asarray(initial_z(spec), dtype)
    opt_state = opt.init(z)
    iters = spec.iterations if iterations is None else iterations
    hist = []
    best = (math.inf, None, -1)
    for it in range(iters + 1):
        ti = time.time()
        # the last pass only evaluates the final point (its update is discarded)
        z_new, opt_state_new, info = step_fn(z, opt_state, params, states)
        rec = _record(spec, it, jax.tree_util.tree_map(np.asarray, info), z, ti)
        hist.append(rec)
        if math.isfinite(rec["J"]) and rec["J"] < best[0]:
            best = (rec["J"], np.asarray(z), it)
        _log_iteration(rec, n, log)
        z, opt_state = z_new, opt_state_new
    zb = best[1] if best[1] is not None else np.asarray(initial_z(spec))
    return TuneResult(zb, gains(spec, zb), gains(spec, initial_z(spec)), hist, best[2], time.time() - t0, step_fn,
                      opt, params, states, float(dmax.max()))


def check_prefix(spec: TuneSpec, params, states, dmax, mode, t0, log, footsteps=True):
    """SpecError unless the walk before every window is independent of the tuned gains: the paper compensator
    idle with |d| below d0's lower bound, and (with ``footsteps``) the footsteps unmoved; logs what was
    checked. dmax: (n_runs,) [m], mode: (n_runs,) the compensator's mode at the window's start; t0: the
    tuning's start (time.time())."""
    d0_lo = [p.lo for p in spec.params if p.path == "comp.d0"]
    d0_min = d0_lo[0] if d0_lo else float(params.comp.d0[0])
    paper_on = bool(np.any(np.asarray(params.comp.kind) == 1.0))
    if paper_on and (np.any(mode != 0) or float(dmax.max()) >= d0_min):
        raise SpecError(f"the compensator acts before the tuning window (largest single-support |d| before the "
                        f"pushes = {100 * float(dmax.max()):.2f} cm, d0 may go down to {100 * d0_min:.2f} cm): raise "
                        f"the lower bound of comp.d0 above it")
    moved = np.abs(np.asarray(states.comp.stride.shift)) + np.abs(np.asarray(states.comp.stride.delta))
    if footsteps and any(p.path in STEP_GAINS for p in spec.params) and float(moved.max()) > 0.0:
        raise SpecError(f"the footsteps move before the tuning window (by up to {100 * float(moved.max()):.2f} cm): "
                        f"raise the lower bound of comp.step_dead")
    if any(p.path in STEP_GAINS for p in spec.params):
        log(f"prefix: {time.time() - t0:.1f} s (the footsteps do not move before the windows: the saved states do "
            f"not depend on the capture step's gains)")
    if paper_on:
        log(f"prefix: {time.time() - t0:.1f} s (largest |d| before the window {100 * float(dmax.max()):.2f} cm < d0 "
            f"lower bound {100 * d0_min:.2f} cm: the saved states do not depend on the gains)")
    if any(p.path in DCM_GAINS for p in spec.params):
        log("prefix: the walk before each window runs with the starting comp.k_dcm (the DCM law acts on the "
            "undisturbed walk's sub-millimetre errors there; their dependence on k_dcm is not differentiated)")


def _record(spec: TuneSpec, it, info, z, ti):
    """One iteration's history record from its ``StepInfo`` (numpy) at the point z; ti: its start (time.time())."""
    rg = info.run_grad_norm
    return dict(iteration=it, J=float(info.J), terms=dict(zip(TERMS, map(float, info.terms))),
                fell=int(np.sum(info.fell)), grad=[float(x) for x in info.grad],
                grad_norm=float(np.linalg.norm(info.grad)), grad_raw=[float(x) for x in info.grad_raw],
                run_grad_norm=dict(median=float(np.median(rg)), max=float(np.max(rg)),
                                   clipped=int(np.sum(rg > spec.clip_run))),
                gains=gains(spec, z), wall_s=time.time() - ti)


def _log_iteration(rec, n, log):
    """The iteration's line: objective and terms, falls of the n runs, gradient norms, gains, wall time."""
    gs = " ".join(f"{k.split('.')[1]}={v:.4g}" for k, v in rec["gains"].items())
    log(f"it {rec['iteration']:3d}  J={rec['J']:.5f}  (zmp {rec['terms']['zmp']:.4f} tilt {rec['terms']['tilt']:.4f} "
        f"rise {rec['terms']['rise']:.4f})  fell {rec['fell']}/{n}  |g|={rec['grad_norm']:.3g} "
        f"(runs: median {rec['run_grad_norm']['median']:.3g}, max {rec['run_grad_norm']['max']:.3g}, "
        f"{rec['run_grad_norm']['clipped']} clipped)  {gs}  [{rec['wall_s']:.1f} s]")
