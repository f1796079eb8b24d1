"""The tuning objective: a smooth surrogate of "the push did not endanger the walk", per run over a window
around its push, and the walk up to that window (its start states).

Objective (per run, averaged over the batch; every term is dimensionless and >= 0)::

    J = sum_k  w_k * (1/T_w) * integral over the window of  c_k(t)
    c_k = cap_k - sp(cap_k - sp((e_k(t) - safe_k) / scale_k)),   cap_k = (fail_k - safe_k) / scale_k
    sp(x) = s * softplus(x / s)          (a smooth hinge; s = ``smooth``, the width of its round corner)

    e_zmp  = |d|, the support foot's ZMP minus its sole centre, in single support after the load transfer (the
             compensator's own signal; 0 in double support, where the ZMP crosses the soles by design);
             safe = 7 cm of the 10 cm half sole
    e_tilt = sum over both soles of  min(F_z / weight, 1) * |sole angle|   (a loaded sole tipping over its toe
             or heel: the fall proxy; a fall in ``metrics.fall_test`` is a loaded sole beyond 0.35 rad)
    e_rise = |z_base - Hz|, the base-height excursion (what the compensator spends); safe = 2 cm

Each hinge is clamped smoothly at its "failed" value (``fail``: ZMP 9.5 cm, tilt 0.2 rad, rise 6 cm), beyond
which its gradient vanishes exponentially. A run that falls (``metrics.fall_test``) is frozen there, as in
``metrics.evaluate``, and pays its last cost to the end of the window under ``stop_gradient``: a fall counts
in J, but no gradient comes from a robot lying on the ground (why: docs/design-notes.md section 8).

Only a window around the push is differentiated. The walk up to ``lead`` seconds before each push is run once,
without gradients, with the compensator idle (``prefix_states``); the saved states are the start of every
window. This is exact, not an approximation, as long as the compensator does not act before the window: it
acts only once |d| exceeds d0 in single support, and the undisturbed walk keeps |d| below ~2.1 cm, so the
lower bound of d0 must stay above the largest |d| of the prefixes (checked at start by
``jaxbiped.study.tune.train.tune``: ``SpecError`` otherwise). The window's scan records the objective once per
``chunk`` steps.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

import jax
import jax.numpy as jnp

from jaxbiped import engine, metrics, pipeline
from jaxbiped.errors import SpecError
from jaxbiped.study import runner
from jaxbiped.study.tune.spec import Objective, TuneSpec, apply_values, batch_params, term_weights

def _sp(x, s):
    """The smooth hinge s * softplus(x / s) (elementwise; x and s dimensionless)."""
    return s * jax.nn.softplus(x / s)


def step_cost(ob: Objective, params, out):
    """(3,) per-step costs (zmp, tilt, rise), before weighting, from one ``StepOut``: the smooth hinge
    x = sp((e - safe) / scale), clamped smoothly at cap = (fail - safe) / scale by cap - sp(cap - x) (beyond
    the cap its gradient vanishes exponentially: a run deep in a fall adds its cost but no gradient)."""
    weight = metrics.weight(params.robot)
    e_zmp = jnp.abs(out.cmd.d) * out.cmd.ss
    load = jnp.minimum(out.fz / weight, 1.0)
    e_tilt = jnp.sum(load * jnp.abs(out.sole_angle))
    e_rise = jnp.abs(out.q[1] - params.gait.Hz)
    s = ob.smooth

    def term(e, safe, scale, fail):
        cap = (fail - safe) / scale
        return cap - _sp(cap - _sp((e - safe) / scale, s), s)

    return jnp.stack([term(e_zmp, ob.zmp_safe, ob.zmp_scale, ob.zmp_fail),
                      term(e_tilt, ob.tilt_safe, ob.tilt_scale, ob.tilt_fail),
                      term(e_rise, ob.rise_safe, ob.rise_scale, ob.rise_fail)])


def freeze_test(ob: Objective, params, out):
    """A run is frozen (its state kept, its last cost paid to the window's end) once it is ``freeze_factor``
    times beyond the fall thresholds (``metrics.fall_test`` with that scale), or diverged: by then its
    saturated cost no longer changes with the gains, so freezing it adds no discontinuity, and the physics of a
    robot lying on the ground (and its gradients) stay out of the objective."""
    fell, diverged = metrics.fall_test(params, out, scale=ob.freeze_factor)
    return fell | diverged


class _Window(NamedTuple):
    """The objective observer's carry, per run."""

    cost: jax.Array  # (3,) summed step costs
    stop: jax.Array  # () bool, frozen
    fell: jax.Array  # () bool, fell or diverged (``metrics.fall_test``)


def window_observer(ob: Objective) -> pipeline.Observer:
    """The tuning objective as a ``pipeline.Observer``: sums ``step_cost``; a frozen run's cost counts, its
    gradient does not (``stop_gradient``); frozen by ``freeze_test``."""
    def init(params, state):
        f = jnp.zeros((), bool)
        return _Window(jnp.zeros(3, state.q.dtype), f, f)

    def update(w, params, out, i):
        c = step_cost(ob, params, out)
        c = jnp.where(w.stop, jax.lax.stop_gradient(c), c)
        fell, div = metrics.fall_test(params, out)
        return _Window(w.cost + c, w.stop | freeze_test(ob, params, out), w.fell | fell | div)

    return pipeline.Observer(init, update, lambda w: w.stop)


def window_cost(cfg, ob: Objective, n_chunks, chunk, params, state):
    """Time-averaged (3,) cost terms over n_chunks * chunk steps from ``state``, and whether the run fell
    (``metrics.fall_test``). One run (vmap it). The step is scanned in chunks of ``chunk`` steps; a run far
    beyond a fall is frozen (``freeze_test``)."""
    cfg = dataclasses.replace(cfg, n_steps=n_chunks * chunk, record_every=chunk)
    _, w, _ = pipeline.simulate(cfg, params, state, window_observer(ob))
    return w.cost / (n_chunks * chunk), w.fell


def prefix_states(spec: TuneSpec, params):
    """States ``lead`` seconds before each run's push, from the walk's start, without gradients (jitted, vmapped
    over the batch: each run stops at its own step count). Also returns the largest |d| the compensator saw in
    single support before the window (it must stay below d0 for the prefix not to depend on the gains) and its
    mode at the end (must be idle): (State with a leading (n_runs,) axis, (n_runs,) max |d| [m], (n_runs,)
    mode)."""
    starts = np.asarray(params.push.start, float)
    n_pre = np.round((starts - spec.lead) / spec.dt).astype(int)
    if np.any(n_pre < 1):
        raise SpecError("a push starts before tune.lead: move it later")
    fn = _prefix_fn(float(spec.dt), int(n_pre.max()), tuple(sorted(runner.step_options(params).items())))
    s, dmax = fn(params, jnp.asarray(n_pre))
    return s, np.asarray(dmax), np.asarray(s.comp.mode)


_PREFIX_CACHE = {}


def _prefix_fn(dt, n_max, options=()):
    """The jitted, vmapped prefix walk (cached per time step, length and the step's code options, pairs of
    ``runner.step_options``): each run's state after its own n steps, and the largest |d| in the
    compensator's gate before it (``metrics.deviation_observer``)."""
    key = (dt, n_max, options)
    if key in _PREFIX_CACHE:
        return _PREFIX_CACHE[key]
    cfg = pipeline.Config(pipeline.StepConfig(dt=dt, **dict(options)), n_steps=n_max, record_every=1)

    def one(p, n):
        s0 = pipeline.canonical(pipeline.initial_state(cfg, p), p.comp.d0.dtype)
        s, dev, _ = pipeline.simulate(cfg, p, s0, metrics.deviation_observer(n))
        return s, dev.d_max

    _PREFIX_CACHE[key] = engine.jit(jax.vmap(one))
    return _PREFIX_CACHE[key]


def make_run_objective(spec: TuneSpec):
    """J_i(z, params_i, state_i) -> (J_i, (terms_i (3,), fell_i)) for ONE run (unbatched); not jitted. The
    step carries the code the training runs use (``runner.step_options``)."""
    step = pipeline.StepConfig(dt=spec.dt, **runner.step_options(batch_params(spec, "train")[0]))
    cfg = pipeline.Config(step, n_steps=spec.n_window, record_every=1)
    n_chunks = spec.n_window // spec.chunk
    ob = spec.objective
    w = term_weights(ob)

    def J(z, params, state):
        p = apply_values(params, spec.params, z)
        terms, fell = window_cost(cfg, ob, n_chunks, spec.chunk, p, state)
        return w[0] * terms[0] + w[1] * terms[1] + w[2] * terms[2], (terms, fell)

    return J
