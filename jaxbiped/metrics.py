"""Per-run robustness metrics, accumulated inside the jitted rollout (only small arrays leave it).

``evaluate(cfg, params, state)`` runs ``cfg.n_steps`` steps of ``pipeline.step`` and folds every step's output
into a ``Metrics`` accumulator, without recording time series. ``evaluate_batch`` is ``vmap`` of it with the step
traced batch-last (what sweeps run).

Definitions (SI units):

* ``fell``: the base left a sane band (height more than ``FALL_DZ`` from the gait's nominal height, pitch
  beyond ``FALL_PITCH``) or a loaded sole tilted beyond ``FALL_TILT`` (the foot tips over its toe or heel).
  ``t_fall`` is the first such time (inf if none).
* ``diverged``: the state became non-finite or a speed exceeded ``DIVERGE_QD`` (a numerical blow-up, not a
  fall). Distinct from ``fell``: a diverged run is neither a survivor nor a fall.
  From the first fall or divergence on, the run's state is frozen (no NaN spreads, its metrics stop).
* The evaluation window is [push start, push end + ``WINDOW_AFTER``]. Within it, at samples in single support
  after the load transfer (the compensator's gate: during the gait's double support the ZMP moves from the
  rear sole's toe to the front sole's heel by design, so the margin there is ~0 for every run) where the robot
  stands on the ground (total vertical force above half its weight):
  ``min_margin_m``: smallest distance from the ZMP to the edge of the support polygon (the hull of the soles
  carrying more than ``LOADED`` of the weight, flat-sole bounds); negative = outside;
  ``zmp_max_forward_m``: largest ZMP deviation of the support foot toward its toe (d of the compensator);
  ``base_rise_max_m``: largest base height above the gait's nominal height;
  ``zdd_desired_max_jump``: largest change of the compensator's desired base acceleration between steps
  [m/s^2].
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

FALL_DZ = 0.12  # [m]
FALL_PITCH = 0.5  # [rad]
FALL_TILT = 0.35  # [rad]
DIVERGE_QD = 1e3  # [m/s or rad/s]
WINDOW_AFTER = 1.0  # [s]
LOADED = 0.05  # fraction of the weight


class Metrics(NamedTuple):
    """Per-run results, each () (a leading batch axis under vmap)."""

    fell: jax.Array  # bool
    diverged: jax.Array  # bool
    t_fall: jax.Array  # [s], inf if it did not fall
    min_margin_m: jax.Array
    zmp_max_forward_m: jax.Array
    base_rise_max_m: jax.Array
    zdd_desired_max_jump: jax.Array


class _Acc(NamedTuple):
    m: Metrics
    udd_prev: jax.Array


def init(dtype) -> _Acc:
    z = jnp.zeros((), dtype)
    inf = jnp.full((), jnp.inf, dtype)
    f = jnp.zeros((), bool)
    return _Acc(Metrics(f, f, inf, inf, -inf, -inf, z), z)


def support_margin(out, weight, half_sole):
    """Distance [m] from the total ZMP to the nearer edge of the hull of the loaded soles (negative outside)."""
    loaded = out.fz > LOADED * weight
    heel = jnp.min(jnp.where(loaded, out.sole_x - half_sole, jnp.inf))
    toe = jnp.max(jnp.where(loaded, out.sole_x + half_sole, -jnp.inf))
    return jnp.minimum(out.zmp - heel, toe - out.zmp)


def fall_test(params, out):
    """(fell, diverged) bools for one step's output."""
    q, qd = out.q, out.qd
    finite = jnp.all(jnp.isfinite(q)) & jnp.all(jnp.isfinite(qd))
    diverged = ~finite | (jnp.max(jnp.abs(jnp.where(finite, qd, 0.0))) > DIVERGE_QD)
    weight = params.robot.total_mass * params.robot.gravity
    loaded = out.fz > LOADED * weight
    tilt = jnp.max(jnp.where(loaded, jnp.abs(out.sole_angle), 0.0))
    fell = ((jnp.abs(q[1] - params.gait.Hz) > FALL_DZ) | (jnp.abs(q[2]) > FALL_PITCH) | (tilt > FALL_TILT))
    return fell & ~diverged, diverged


def update(acc: _Acc, params, out, first) -> _Acc:
    """Fold one step's ``StepOut`` into the accumulator. first: () bool, the first step (no previous udd)."""
    m = acc.m
    done = m.fell | m.diverged
    fell, diverged = fall_test(params, out)
    fell = fell & ~done
    diverged = diverged & ~done
    push = params.push
    t = out.t
    in_win = (t >= push.start) & (t <= push.start + push.duration + WINDOW_AFTER) & ~done & ~diverged
    weight = params.robot.total_mass * params.robot.gravity
    standing = jnp.sum(out.fz) > 0.5 * weight
    margin = support_margin(out, weight, 0.5 * params.robot.sole_length)
    ok = in_win & standing & (out.cmd.ss > 0.5)
    udd = out.cmd.comp_udd
    jump = jnp.where(first, 0.0, jnp.abs(udd - acc.udd_prev))
    m = Metrics(
        fell=m.fell | fell,
        diverged=m.diverged | diverged,
        t_fall=jnp.where(fell | diverged, t, m.t_fall),
        min_margin_m=jnp.where(ok, jnp.minimum(m.min_margin_m, margin), m.min_margin_m),
        zmp_max_forward_m=jnp.where(ok, jnp.maximum(m.zmp_max_forward_m, out.cmd.d), m.zmp_max_forward_m),
        base_rise_max_m=jnp.where(in_win, jnp.maximum(m.base_rise_max_m, out.q[1] - params.gait.Hz),
                                  m.base_rise_max_m),
        zdd_desired_max_jump=jnp.where(in_win, jnp.maximum(m.zdd_desired_max_jump, jump), m.zdd_desired_max_jump),
    )
    return _Acc(m, jnp.where(done, acc.udd_prev, udd))


def evaluate(cfg, params, state):
    """Run ``cfg.n_steps`` steps from ``state`` and return ``Metrics`` (not jitted here: jit or vmap the caller).

    After a fall or divergence the state is frozen: the step still runs (shapes are static under vmap) but its
    result is discarded, so a blown-up run cannot produce NaN or slow neighbours through denormals."""
    from jaxbiped import pipeline

    def body(carry, i):
        s, acc = carry
        s_new, out = pipeline.step(cfg, params, s)
        acc = update(acc, params, out, i == 0)
        stop = acc.m.fell | acc.m.diverged
        s = jax.tree_util.tree_map(lambda a, b: jnp.where(stop, a, b), s, s_new)
        return (s, acc), None

    (_, acc), _ = jax.lax.scan(body, (state, init(state.q.dtype)), jnp.arange(cfg.n_steps))
    return acc.m


def evaluate_from_params(cfg, params):
    """``evaluate`` from the walk's initial standing pose (the usual sweep entry point)."""
    from jaxbiped import pipeline

    s0 = pipeline.initial_state(cfg, params, pipeline.walk_initial_pose(params))
    return evaluate(cfg, params, s0)


def evaluate_batch(cfg, params, state):
    """``vmap(evaluate)`` for a batch (a leading axis on every leaf of params and state), with the step traced
    on per-run vectors directly instead of through ``vmap``: every leaf is moved to batch-last layout ((9,)
    per run -> (9, batch), () -> (batch,)), where the step's entry-by-entry code (``jaxbiped.soa``) does the
    same elementwise operations on (batch,) vectors that ``vmap`` would produce, without vmap's batching pass
    and the transposes it inserts (measured: tracing the step 0.74 -> 0.36 s). The metrics update stays
    vmapped on the step's outputs moved back to batch-first. Same results as ``vmap(evaluate)`` to round-off
    (tests/test_pipeline.py). Not for gradients (use ``evaluate``)."""
    from jaxbiped import pipeline, soa

    n = jax.tree_util.tree_leaves(state)[0].shape[0]
    last = lambda t: jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, 0, -1), t)  # noqa: E731
    first = lambda t: jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, -1, 0), t)  # noqa: E731
    P = last(params)
    vupdate = jax.vmap(update, in_axes=(0, 0, 0, None))

    def body(carry, i):
        s, acc = carry
        with soa.batch_last():
            s_new, out = pipeline._step(cfg, P, s)
        acc = vupdate(acc, params, first(out), i == 0)
        stop = acc.m.fell | acc.m.diverged  # (batch,): broadcast along every leaf's last (batch) axis
        s = jax.tree_util.tree_map(lambda a, b: jnp.where(jnp.broadcast_to(stop, a.shape), a, b), s, s_new)
        return (s, acc), None

    acc0 = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), init(state.q.dtype))
    (_, acc), _ = jax.lax.scan(body, (last(state), acc0), jnp.arange(cfg.n_steps))
    return acc.m
