"""Per-run robustness metrics, accumulated inside the jitted rollout (only small arrays leave it).

The one definition of a fall, a divergence and the support margin, used by every sweep, tuning run, single
run, the paper's study, the plots and the tests. ``observer()`` folds every step's output into a ``Metrics``
accumulator inside ``pipeline.simulate`` (only small arrays leave the program); ``evaluate(cfg, params,
state)`` runs it, ``evaluate_batch`` runs it batch-last (what sweeps run). docs/metrics.md has the
definitions with their reasons.

Definitions (SI units):

* ``fell``: the base left a sane band (height more than ``FALL_DZ`` from the gait's nominal height, pitch
  beyond ``FALL_PITCH``) or a loaded sole tilted beyond ``FALL_TILT`` (the foot tips over its toe or heel).
  ``t_fall`` is the first such time, or of the divergence (inf if neither).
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
  [m/s^2];
  ``footstep_max_m``: largest |footstep change| of a step (how far its landing foot moves beyond the plan:
  the change of that step's length by the step-adjusting strategies, docs/gait.md section 6);
  ``tau_max_Nm``: largest |joint torque| (after the limits).
  These last three, like the base rise, are taken over the whole window (every sample, not only single
  support).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxbiped import pipeline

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
    footstep_max_m: jax.Array
    tau_max_Nm: jax.Array


FIELDS = Metrics._fields  # the per-run result names, in order (the sweep store's variables)
BOOLEAN = ("fell", "diverged")  # the results that are flags; the others are floats


def success(fell, diverged):
    """A run's success: it neither fell nor diverged (bool arrays of any shape, jnp or numpy)."""
    return ~fell & ~diverged


class _Acc(NamedTuple):
    m: Metrics
    udd_prev: jax.Array
    # the largest |d| inside the compensator's single-support gate over the whole run (not only the window): a
    # warm-started sweep checks with it that no compensator would act in the undisturbed walk before a push
    d_gate_max: jax.Array


def init(dtype) -> _Acc:
    z = jnp.zeros((), dtype)
    inf = jnp.full((), jnp.inf, dtype)
    f = jnp.zeros((), bool)
    return _Acc(Metrics(f, f, inf, inf, -inf, -inf, z, z, z), z, z)


def weight(robot):
    """The robot's weight [N]."""
    return robot.total_mass * robot.gravity


def loaded(fz, robot):
    """Which feet carry load: vertical force above ``LOADED`` of the weight. fz: (..., 2) [N]."""
    return fz > LOADED * weight(robot)


def standing(fz, robot):
    """The robot stands on the ground: its feet carry more than half its weight. fz: (..., 2) [N]."""
    return jnp.sum(fz, axis=-1) > 0.5 * weight(robot)


def support_hull(out, robot):
    """(heel, toe) x [m] of the support polygon: the hull of the loaded soles (``loaded``), each sole flat
    (its centre +- half its length); (inf, -inf) when no foot is loaded. out: a ``StepOut`` (or anything with
    fz (2,) and sole_x (2,))."""
    half_sole = 0.5 * robot.sole_length
    on = loaded(out.fz, robot)
    heel = jnp.min(jnp.where(on, out.sole_x - half_sole, jnp.inf))
    toe = jnp.max(jnp.where(on, out.sole_x + half_sole, -jnp.inf))
    return heel, toe


def support_margin(out, robot):
    """Distance [m] from the total ZMP to the nearer edge of the support polygon (``support_hull``), negative
    outside; -inf when no foot is loaded."""
    heel, toe = support_hull(out, robot)
    return jnp.minimum(out.zmp - heel, toe - out.zmp)


def fall_test(params, out, scale=1.0):
    """(fell, diverged) bools for one step's output: fell = the base height off the gait's nominal by more
    than ``FALL_DZ``, the pitch beyond ``FALL_PITCH`` or a loaded sole tilted beyond ``FALL_TILT`` (each
    threshold times ``scale``; tuning freezes a run at a multiple of them), and not diverged; diverged = a
    non-finite state or a speed above ``DIVERGE_QD``."""
    q, qd = out.q, out.qd
    finite = jnp.all(jnp.isfinite(q)) & jnp.all(jnp.isfinite(qd))
    diverged = ~finite | (jnp.max(jnp.abs(jnp.where(finite, qd, 0.0))) > DIVERGE_QD)
    # |sole angle| > scale FALL_TILT, as the angle's cosine below the threshold's (cos falls on [0, pi]; a
    # threshold of pi or more is never reached): the same test without an arc tangent per foot and step
    tilted = jnp.any(loaded(out.fz, params.robot) & (out.sole_cos < jnp.cos(jnp.minimum(scale * FALL_TILT, jnp.pi))))
    fell = ((jnp.abs(q[1] - params.gait.Hz) > scale * FALL_DZ) | (jnp.abs(q[2]) > scale * FALL_PITCH) | tilted)
    return fell & ~diverged, diverged


def fall_margin(params, out):
    """() how far one step's output is from ``fall_test``'s fall, dimensionless: the least of
    1 - |z - Hz| / FALL_DZ, 1 - |pitch| / FALL_PITCH and 1 - |sole angle| / FALL_TILT over the loaded soles
    (``loaded``). Negative exactly where ``fall_test`` says fell (for a finite state, angles within pi);
    continuous in the state except where a sole tilted beyond FALL_TILT becomes loaded. The critical push's
    gradient is taken on it (docs/metrics.md section 11)."""
    q = out.q
    m_z = 1.0 - jnp.abs(q[1] - params.gait.Hz) / FALL_DZ
    m_pitch = 1.0 - jnp.abs(q[2]) / FALL_PITCH
    m_sole = jnp.where(loaded(out.fz, params.robot), 1.0 - jnp.abs(out.sole_angle) / FALL_TILT, 1.0)
    # the two soles' minimum written out: jnp.min's forward-mode rule, vmapped, gave NaN tangents when XLA
    # compiled without optimizations (as the test suite does), though not with them
    return jnp.minimum(jnp.minimum(m_z, m_pitch), jnp.minimum(m_sole[..., 0], m_sole[..., 1]))


def gate_deviation(out):
    """|d| [m], the support foot's ZMP deviation the compensator reads, inside its single-support gate (0
    outside): a compensator acts only where this exceeds its dead zone."""
    return jnp.where(out.cmd.ss > 0.5, jnp.abs(out.cmd.d), 0.0)


def update(acc: _Acc, params, out, i) -> _Acc:
    """Fold step i's ``StepOut`` into the accumulator (i: 0-based step index; step 0 has no previous udd)."""
    m = acc.m
    done = m.fell | m.diverged
    fell, diverged = fall_test(params, out)
    fell = fell & ~done
    diverged = diverged & ~done
    push = params.push
    t = out.t
    in_win = (t >= push.start) & (t <= push.start + push.duration + WINDOW_AFTER) & ~done & ~diverged
    margin = support_margin(out, params.robot)
    ok = in_win & standing(out.fz, params.robot) & (out.cmd.ss > 0.5)
    udd = out.cmd.comp_udd
    jump = jnp.where(i == 0, 0.0, jnp.abs(udd - acc.udd_prev))
    m = Metrics(
        fell=m.fell | fell,
        diverged=m.diverged | diverged,
        t_fall=jnp.where(fell | diverged, t, m.t_fall),
        min_margin_m=jnp.where(ok, jnp.minimum(m.min_margin_m, margin), m.min_margin_m),
        zmp_max_forward_m=jnp.where(ok, jnp.maximum(m.zmp_max_forward_m, out.cmd.d), m.zmp_max_forward_m),
        base_rise_max_m=jnp.where(in_win, jnp.maximum(m.base_rise_max_m, out.q[1] - params.gait.Hz),
                                  m.base_rise_max_m),
        zdd_desired_max_jump=jnp.where(in_win, jnp.maximum(m.zdd_desired_max_jump, jump), m.zdd_desired_max_jump),
        footstep_max_m=jnp.where(in_win, jnp.maximum(m.footstep_max_m, jnp.abs(out.cmd.footstep)), m.footstep_max_m),
        tau_max_Nm=jnp.where(in_win, jnp.maximum(m.tau_max_Nm, jnp.max(jnp.abs(out.tau))), m.tau_max_Nm),
    )
    return _Acc(m, jnp.where(done, acc.udd_prev, udd),
                jnp.where(done, acc.d_gate_max, jnp.maximum(acc.d_gate_max, gate_deviation(out))))


def ended(acc: _Acc):
    """() bool: the run fell or diverged (``pipeline.simulate`` freezes it from then on)."""
    return acc.m.fell | acc.m.diverged


def observer(freeze=True) -> pipeline.Observer:
    """The metrics as a ``pipeline.Observer``. freeze: stop the run's state at its first fall or divergence
    (so a blown-up run cannot produce NaN or slow its neighbours through denormals); without it the state goes
    on (a recording shows the fall) and the metrics are the same (nothing is folded in after the end)."""
    return pipeline.Observer(lambda params, state: init(state.q.dtype), update, ended if freeze else None)


def evaluate(cfg, params, state):
    """``Metrics`` of ``cfg.n_steps`` steps from ``state``, the run frozen at its end (not jitted here: jit or
    vmap the caller)."""
    return pipeline.simulate(cfg, params, state, observer())[1].m


def evaluate_from_params(cfg, params):
    """``evaluate`` from the walk's initial standing pose (the usual sweep entry point)."""
    return evaluate(cfg, params, pipeline.initial_state(cfg, params))


def evaluate_batch(cfg, params, state):
    """``vmap(evaluate)`` for a batch (a leading axis on every leaf of params and state), with the step traced
    batch-last (``pipeline.simulate(batch_last=True)``): same results to round-off (tests), traced in half the
    time. Not for gradients (use ``evaluate``)."""
    return pipeline.simulate(cfg, params, state, observer(), batch_last=True)[1].m


class _Deviation(NamedTuple):
    d_max: jax.Array
    i: jax.Array


def deviation_observer(n_steps=None) -> pipeline.Observer:
    """The largest |d| (the support foot's ZMP deviation the compensator reads) inside the compensator's
    single-support gate, over the first ``n_steps`` steps (all if None; may be a traced per-run count), the run
    frozen after them. A compensator whose dead zone is wider than this stays idle on that walk: the
    undisturbed prefix of a warm-started sweep or a tuning window then does not depend on its gains."""
    def init(params, state):
        return _Deviation(jnp.zeros((), state.q.dtype), jnp.zeros((), jnp.int32))

    def update(acc, params, out, i):
        d = gate_deviation(out)
        d_max = jnp.maximum(acc.d_max, d) if n_steps is None else jnp.where(i < n_steps, jnp.maximum(acc.d_max, d),
                                                                             acc.d_max)
        return _Deviation(d_max, jnp.asarray(i, jnp.int32))

    return pipeline.Observer(init, update, None if n_steps is None else (lambda acc: acc.i >= n_steps))
