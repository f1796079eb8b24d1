"""The critical push of each training run and its gradient in the tuned gains, by the implicit function theorem
on a smooth fall margin (docs/metrics.md section 11).

Each run (a push phase and an ensemble member) has its own critical force F*: the push force at which it
starts to fall. Its margin G(F, z) is the least ``metrics.fall_margin`` over the walk from ``lead`` before
the push to the end of the window: positive while the run stands, negative once ``metrics.fall_test`` says
it fell (the run is frozen there). ``bisect`` finds F* per run to a tolerance, all runs in one batch per
probe; ``ift`` differentiates it where G is smooth across the crossing:

    G(F*(z), z) = 0   =>   dF*/dz = -(dG/dz) / (dG/dF),

both partial derivatives by forward mode at the bisection's last surviving force (one tangent per gain and
one for the force, the primal walk once). The ensemble's F50 at a phase is the upper median of its members'
F* (``f50``): the force at which half of them fall, which is what ``jaxbiped boundary`` bisects on the
ensemble's success rate. Its gradient is the median member's.
"""
from __future__ import annotations

import dataclasses
import time
from typing import NamedTuple

import numpy as np

import jax
import jax.numpy as jnp

from jaxbiped import engine, metrics, pipeline
from jaxbiped.study import runner
from jaxbiped.errors import SpecError
from jaxbiped.study.tune.objective import prefix_states
from jaxbiped.study.tune.train import check_prefix
from jaxbiped.study.tune.spec import TuneSpec, apply_values, batch_params


def member_phases(phases, members, seed, cell):
    """(P, M) push phases: each of the P ``phases`` jittered by a uniform draw within +-cell/2, M ``members``
    per phase, seeded (the held-out set uses another seed)."""
    u = np.random.default_rng(seed).uniform(-0.5, 0.5, (len(phases), members))
    return np.asarray(phases, float)[:, None] + u * float(cell)


def margin_observer() -> pipeline.Observer:
    """The run's fall margin G (``metrics.fall_margin``, its least value so far; -1 once diverged) as a
    ``pipeline.Observer``; the run is frozen once G < 0 (it fell, as ``metrics.observer`` freezes it)."""
    def init(params, state):
        return jnp.ones((), state.q.dtype)

    def update(g, params, out, i):
        fell, diverged = metrics.fall_test(params, out)
        m = jnp.where(diverged, -1.0, metrics.fall_margin(params, out))
        return jnp.where(g < 0.0, g, jnp.minimum(g, m))

    return pipeline.Observer(init, update, lambda g: g < 0.0)


def make_margin(spec: TuneSpec, params):
    """G(z, F, params_i, state_i) -> () for ONE run (unbatched, not jitted): the run's fall margin over the
    window from its saved state, with the tuned gains from z and the push force F [N]. The step carries the
    code the runs use (``runner.step_options`` of the batched ``params``)."""
    step = pipeline.StepConfig(dt=spec.dt, **runner.step_options(params))
    cfg = pipeline.Config(step, n_steps=spec.n_window, record_every=spec.chunk)

    def G(z, force, p, state):
        p = apply_values(p, spec.params, z)
        p = dataclasses.replace(p, push=dataclasses.replace(p.push, force=force.astype(p.push.force.dtype)))
        _, g, _ = pipeline.simulate(cfg, p, state, margin_observer())
        return g

    return G


class Runs(NamedTuple):
    """The runs of a critical-push objective: batched Params (n_runs,), their window start states, and the
    (G, M) push phases of the G groups (a push direction and a phase) with M members each, the groups' push
    angles (G,) [rad] (run r is group r // M, member r % M)."""

    params: object
    states: object
    phases: np.ndarray
    angles: np.ndarray


def runs(spec: TuneSpec, phases, members, seed, cell, angles=None, z=None):
    """The runs of ``member_phases`` for every push angle in ``angles`` [rad] (0: from behind, pi: from the
    front; None: the [defaults]' angle; the angle-major groups share their members' phases) as batched
    Params, and their states ``spec.lead`` before each push (``objective.prefix_states``, without gradients;
    the push has not begun there, so the states do not depend on its angle), simulated with the
    unconstrained gains z (default: the spec's start values). With the paper compensator they do not depend
    on its gains (it is idle there; SpecError otherwise, ``train.check_prefix``). The step timing can move
    the undisturbed walk's footsteps by millimetres (and change that walk at the ends of the ranges), so the
    states are exact only for the gains they were simulated with: training evaluates every gain point from
    the start gains' states, the held-out evaluation simulates each gain set's own (``f50.evaluate``)."""
    ph = member_phases(phases, members, seed, cell)
    one = dataclasses.replace(spec, train={"push.phase": [float(x) for x in ph.ravel()], "push.force": [1.0]})
    params, _, _ = batch_params(one, "train")
    if z is not None:  # the walk before the pushes with these gains
        params = apply_values(params, spec.params, jnp.asarray(z, params.comp.d0.dtype))
    states, dmax, mode = prefix_states(one, params)
    check_prefix(one, params, states, dmax, mode, time.time(), lambda m: None, footsteps=False)
    if angles is None:  # the [defaults]' push angle
        return Runs(params, states, ph, np.asarray(params.push.angle, float).reshape(ph.shape)[:, 0])
    a = np.asarray(angles, float)
    params, states = tiled(params, a.size), tiled(states, a.size)
    push = dataclasses.replace(params.push, angle=jnp.asarray(np.repeat(a, ph.size), params.push.angle.dtype))
    return Runs(dataclasses.replace(params, push=push), states, np.tile(ph, (a.size, 1)), np.repeat(a, ph.shape[0]))


class Critical(NamedTuple):
    """Each run's critical force: ``force`` = (lo + hi) / 2 of its final bracket [N] (lo survived, hi fell),
    ``margin_lo`` G at lo, ``bracket`` 0 inside the range, -1 fell already at the range's low end, +1 stood
    at its high end (force then the range's end); ``walks`` simulated."""

    force: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    margin_lo: np.ndarray
    bracket: np.ndarray
    walks: int


def n_probes(lo, hi, tolerance):
    """Bisection probes after the bracket's two ends until it is at most ``tolerance`` [N] wide."""
    return max(int(np.ceil(np.log2((hi - lo) / tolerance) - 1e-12)), 0)


def bisect(margins, Z, params, states, lo, hi, tolerance) -> Critical:
    """Per run, bisect the push force over [lo, hi] [N] on the sign of its margin (> 0: stands) to
    ``tolerance`` [N]. Z: (n_runs, n_params) each run's unconstrained gains; every probe is one call of
    ``margins(Z, forces (n_runs,), params, states) -> (n_runs,)`` (``make_margins``: jitted, vmapped over
    the runs)."""
    Z = jnp.asarray(Z)
    n = int(Z.shape[0])
    dtype = np.dtype(Z.dtype)
    f_lo, f_hi = np.full(n, float(lo), dtype), np.full(n, float(hi), dtype)
    g_lo = np.asarray(margins(Z, jnp.asarray(f_lo), params, states))
    g_hi = np.asarray(margins(Z, jnp.asarray(f_hi), params, states))
    bracket = np.where(g_lo <= 0.0, -1, np.where(g_hi > 0.0, 1, 0))
    l, h, gl = f_lo.copy(), f_hi.copy(), g_lo.copy()
    k = n_probes(lo, hi, tolerance)
    for _ in range(k):
        m = (0.5 * (l + h)).astype(dtype)
        g = np.asarray(margins(Z, jnp.asarray(m), params, states))
        up = g > 0.0
        l, gl = np.where(up, m, l), np.where(up, g, gl)
        h = np.where(up, h, m)
    force = np.where(bracket < 0, lo, np.where(bracket > 0, hi, 0.5 * (l + h)))
    return Critical(force, l, h, gl, bracket, n * (2 + k))


_PROGRAMS = {}


def _program(kind, spec: TuneSpec, params, build):
    """The jitted program ``kind`` of a spec's window, built once per window, tuned gains and step code (the
    key), so that push sets and gain sets of one tuning share its compilations."""
    key = (kind, spec.dt, spec.n_window, spec.chunk, spec.params, tuple(sorted(runner.step_options(params).items())))
    if key not in _PROGRAMS:
        _PROGRAMS[key] = build()
    return _PROGRAMS[key]


def make_margins(spec: TuneSpec, params):
    """The jitted margins of a batch of runs: (Z (n_runs, n_params), forces (n_runs,), params, states) ->
    (n_runs,) (``make_margin`` vmapped over the runs, each with its own gains)."""
    return _program("margins", spec, params,
                    lambda: engine.jit(jax.vmap(make_margin(spec, params), in_axes=(0, 0, 0, 0))))


def tiled(tree, k):
    """A batched pytree (leading run axis) repeated k times along that axis: the runs of k gain points, point
    j's runs at [j n_runs, (j + 1) n_runs)."""
    return jax.tree_util.tree_map(lambda a: jnp.concatenate([jnp.asarray(a)] * k, axis=0), tree)


def implicit_gradient(h, z, force):
    """(dF*/dz (n,), dG/dF (), G ()) of one run whose margin is h(z, F) -> (), at the force F: the implicit
    function theorem on G(F*(z), z) = 0, dF*/dz = -(dG/dz) / (dG/dF), by forward mode (one tangent per entry
    of z and one for F, vmapped; the primal evaluated once). Exact at a root of h; at the bisection's last
    surviving force it is off by the curvature times the bracket's width."""
    n = z.shape[0]
    v0 = jnp.concatenate([z, jnp.reshape(force, (1,)).astype(z.dtype)])
    g, dg = jax.vmap(lambda t: jax.jvp(lambda v: h(v[:n], v[n]), (v0,), (t,)),
                     out_axes=(None, 0))(jnp.eye(n + 1, dtype=z.dtype))
    dg_dz, dg_df = dg[:n], dg[n]
    return -dg_dz / jnp.where(dg_df == 0.0, -jnp.inf, dg_df), dg_df, g


def make_ift(spec: TuneSpec, params):
    """The jitted implicit gradient of all runs on the simulator: (z, forces (n_runs,), params, states) ->
    (dF*/dz (n_runs, n_params) [N per unit z], dG/dF (n_runs,) [1/N], G (n_runs,)) (``implicit_gradient``
    of ``make_margin`` at each run's force, vmapped over the runs, each with its own gains Z (n_runs,
    n_params))."""
    G = make_margin(spec, params)

    def one(z, force, p, state):
        return implicit_gradient(lambda zz, f: G(zz, f, p, state), z, force)

    return _program("ift", spec, params, lambda: engine.jit(jax.vmap(one, in_axes=(0, 0, 0, 0))))


def f50(force, members):
    """(P,) the ensemble's F50 per phase from its runs' critical forces (P * M,), and (P,) the run that sets
    it: the upper median of each phase's M members, the force at which half of them have fallen (for M
    even, the (M/2 + 1)-th smallest; the bisection of ``jaxbiped boundary`` on the success rate >= 50 %
    converges to it)."""
    f = np.asarray(force).reshape(-1, members)
    order = np.argsort(f, axis=1, kind="stable")
    j = order[:, members // 2]
    rows = np.arange(f.shape[0])
    return f[rows, j], rows * members + j
