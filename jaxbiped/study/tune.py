"""Gradient-based tuning of the ZMP compensator's gains through the closed-loop walk (optax).

``jaxbiped tune SPEC --out DIR`` (spec format: ``sweeps/tune.toml``) minimizes a smooth surrogate of "the push
did not endanger the walk" over a batch of pushes, by gradient descent on the paper compensator's gains
(``comp.d0``, ``comp.ds``, ``comp.amax``, ``comp.t_return``, ``comp.h_max``), differentiating through
``pipeline.step``: contact, controller, compensator state machine and integrator.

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

What the gradient can and cannot see (measured; see docs/performance.md and the README's tuning section): J is piecewise smooth in
the gains, with a jump (~0.17 for 24 runs) wherever a run starts or stops falling. Automatic
differentiation gives the exact derivative of the smooth pieces (checked against central differences in
float64); it does not see the jumps.

Gradient handling:

* Only a window around the push is differentiated. The walk up to ``lead`` seconds before each push is run once,
  without gradients, with the compensator idle; the saved states are the start of every window. This is exact,
  not an approximation, as long as the compensator does not act before the window: it acts only once |d|
  exceeds d0 in single support, and the undisturbed walk keeps |d| below ~2.1 cm, so the lower bound of d0 must
  stay above the largest |d| of the prefixes (checked at start: ``SpecError`` otherwise).
* Forward mode: one tangent per tuned gain, carried along the walk with it (vmapped over the gains); no
  state is stored, so memory does not grow with the window. For the few gains a spec tunes (at most 8) it
  is cheaper than reverse mode in every way: on the paper compensator's spec (24 runs, 4 gains by AD, 0.8 s
  windows) an iteration takes 1.5 s against 6.3 s and the update compiles in about a third of the time,
  with the same iterates to round-off (docs/performance.md section 5). The window's scan records the
  objective once per ``chunk`` steps.
* Per-run gradients (vmapped over the runs) are norm-clipped at
  ``clip_run`` before the batch mean, so no single run near a fall (norms up to ~20 against a median ~0.05)
  steers the update; optax then clips the mean's norm (``clip_by_global_norm``) and skips a non-finite update
  (``apply_if_finite``).
* The discrete parts of the compensator's state machine: the dead-zone start (|d| > d0) and the ZMP trigger
  (|d| <= d0) are events whose time does not move under automatic differentiation, but f(d) and f'(d) vanish
  at d0, so the command is continuous across them and d0's gradient (through f's shape) is the exact
  derivative of the time-discretized objective between events. The height trigger |u| >= h_max is a pure
  comparison: the automatic gradient with respect to ``h_max`` is exactly 0. A parameter given
  ``grad = "fd"`` in the spec gets its gradient from a central difference of each run's objective instead
  (z step ``fd_step``; the 2k perturbed points in one vmapped forward pass of the same jitted update); the
  default spec does so for ``h_max``, ``--grad fd`` for every gain.

Reparametrization (no clipping): every tuned value lives in an open interval, value = lo + (hi - lo) *
sigmoid(z), and optax updates the unconstrained z; ``comp.ds`` is tuned as its gap above d0, so ds > d0 always.
"""
from __future__ import annotations

import dataclasses
import json
import math
import shutil
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

import jax
import jax.numpy as jnp
import optax

from jaxbiped import engine, metrics, pipeline
from jaxbiped.errors import SpecError
from jaxbiped.plots import tuning
from jaxbiped.study import paths, runner, stats
from jaxbiped.study import spec as sweep_specs
from jaxbiped.study import validate
from jaxbiped.study.validate import number

# the tunable gains, by the strategy that uses them (docs/compensator.md sections 5, 9 and 10)
PAPER_GAINS = ("comp.d0", "comp.ds", "comp.amax", "comp.t_return", "comp.h_max")
DCM_GAINS = ("comp.k_dcm",)
STEP_GAINS = ("comp.step_fwd", "comp.step_back", "comp.step_dead", "comp.t_lock", "comp.t_shift")
TUNABLE = PAPER_GAINS + DCM_GAINS + STEP_GAINS
OPTIMIZERS = ("adam", "adamw", "sgd", "rmsprop", "adabelief", "lion")  # optax names
TERMS = ("zmp", "tilt", "rise")
# --------------------------------------------------------------------------------------------- spec
@dataclasses.dataclass(frozen=True)
class TunedParam:
    """One tuned parameter: value = lo + (hi - lo) sigmoid(z) (for comp.ds: ds = d0 + that, the gap);
    init: the starting value (the default's, or the spec's); grad: "ad" (automatic differentiation, forward
    mode) or "fd" (central difference of the objective in z with step ``fd_step``)."""

    path: str
    lo: float
    hi: float
    init: float
    grad: str = "ad"
    gap: bool = False  # comp.ds: (lo, hi) bound ds - d0


@dataclasses.dataclass(frozen=True)
class Objective:
    """Weights w, safety thresholds ``safe`` [m, rad], normalizing scales [m, rad] and saturation points ``fail``
    [m, rad] of the three terms (see the module docstring); smooth: the softplus corner width in units of the
    scale; freeze_factor: a run is frozen once it is this many times beyond ``metrics.fall_test``'s thresholds."""

    zmp_weight: float = 1.0
    zmp_safe: float = 0.07
    zmp_scale: float = 0.01
    tilt_weight: float = 1.0
    tilt_safe: float = 0.05
    tilt_scale: float = 0.05
    rise_weight: float = 0.2
    rise_safe: float = 0.02
    rise_scale: float = 0.01
    smooth: float = 0.25
    zmp_fail: float = 0.095
    tilt_fail: float = 0.2
    rise_fail: float = 0.06
    freeze_factor: float = 1.0


@dataclasses.dataclass
class TuneSpec:
    name: str
    description: str
    dtype: str
    dt: float
    cycle_step: float
    lead: float  # [s] the window starts this long before the push
    window: float  # [s] differentiated window length
    chunk: int  # steps per scan chunk of the window
    optimizer: str
    learning_rate: float
    iterations: int
    clip_norm: float  # global norm clip of the batch mean gradient (optax)
    clip_run: float  # norm clip of each run's gradient before the mean
    fd_step: float
    defaults: dict  # {path: SI value} for every run (training, held-out)
    params: tuple  # of TunedParam
    objective: Objective
    train: dict  # {axis name (unit suffix allowed): list of values}, grid product
    heldout: dict  # same
    heldout_duration: float
    text: str

    @property
    def n_window(self):
        return int(round(self.window / self.dt))

    def objective_summary(self):
        """What the objective figure names: the spec, the optimizer and the terms' weights."""
        return dict(name=self.name, optimizer=self.optimizer, learning_rate=self.learning_rate,
                    weights=dict(zip(TERMS, term_weights(self.objective))))


def _table(d, key, where="spec"):
    v = d.get(key, {})
    if not isinstance(v, dict):
        raise SpecError(f"[{key}] must be a table, got {v!r}")
    return v


def _check_fields(table, allowed, where):
    for k in table:
        if k not in allowed:
            raise SpecError(f"unknown field {where}.{k} (allowed: {', '.join(sorted(allowed))})")


def _axes(table, where):
    allowed = ("push.force", "push.phase", "push.start", "push.angle", "push.duration", "push.point[0]",
               "push.point[1]")
    out = {}
    for k, v in table.items():
        p, scale = paths.split_unit(k)
        if p not in allowed:
            raise SpecError(f"{where}.{k}: pushes vary over {', '.join(allowed)} (unit suffixes allowed), not {p!r}")
        if isinstance(v, dict) and set(v) == {"linspace"}:
            a = v["linspace"]
            if not (isinstance(a, list) and len(a) == 3):
                raise SpecError(f"{where}.{k}.linspace must be [start, stop, num], got {a!r}")
            n = int(number(f"{where}.{k}", a[2], positive=True, integer=True))
            validate.check_size((n,), what=f"{where}.{k}.linspace")  # before allocating
            v = list(np.linspace(number(f"{where}.{k}", a[0]), number(f"{where}.{k}", a[1]), n))
        if not isinstance(v, list) or not v:
            raise SpecError(f"{where}.{k} must be a non-empty list of numbers or {{linspace = [a, b, n]}}, got {v!r}")
        out[k] = [number(f"{where}.{k}", x) for x in v]
    if "push.force" not in {paths.split_unit(k)[0] for k in out}:
        raise SpecError(f"[{where}] needs at least push.force")
    return out


def parse_tune_spec(d, text="") -> TuneSpec:
    """Validate a tuning spec (a dict from TOML); SpecError (one line) on any problem."""

    known = {"tune", "defaults", "params", "objective", "train", "heldout"}
    for k in d:
        if k not in known:
            raise SpecError(f"unknown section [{k}] (allowed: {', '.join(sorted(known))})")
    tu = _table(d, "tune")
    _check_fields(tu, {"name", "description", "dtype", "dt", "cycle_step", "lead", "window", "chunk", "optimizer",
                       "learning_rate", "iterations", "clip_norm", "clip_run", "fd_step", "heldout_duration"},
                  "tune")
    dtype = tu.get("dtype", "float32")
    if dtype not in ("float32", "float64"):
        raise SpecError(f"tune.dtype must be 'float32' or 'float64', got {dtype!r}")
    dt = number("tune.dt", tu.get("dt", 1e-3), positive=True)
    lead = number("tune.lead", tu.get("lead", 0.02), positive=True)
    window = number("tune.window", tu.get("window", 0.8), positive=True)
    chunk = int(number("tune.chunk", tu.get("chunk", 50), positive=True, integer=True))
    n_win = int(round(window / dt))
    if n_win % chunk:
        raise SpecError(f"tune.window {window:g} s = {n_win} steps must be a multiple of tune.chunk = {chunk} steps")
    opt = tu.get("optimizer", "adam")
    if opt not in OPTIMIZERS:
        raise SpecError(f"tune.optimizer must be one of {', '.join(OPTIMIZERS)}, got {opt!r}")
    base = pipeline.default_params()
    defaults = paths.parse_overrides(_table(d, "defaults"), base, "defaults")
    for p, v in defaults.items():
        if p == "comp.variant":
            raise SpecError("defaults.comp.variant: set comp.kind and comp.order instead")
        base = paths.set_path(base, p, v)
    params = _tuned_params(_table(d, "params"), base)
    for group, on, what in ((PAPER_GAINS, float(base.comp.kind) == 1.0, '"comp.kind" = "paper"'),
                            (DCM_GAINS, float(base.comp.dcm) == 1.0, '"comp.dcm" = 1'),
                            (STEP_GAINS, float(base.comp.footstep) == 1.0, '"comp.footstep" = 1')):
        tuned = [p.path for p in params if p.path in group]
        if tuned and not on:
            raise SpecError(f"defaults: {tuned[0]} is tuned but its strategy is off: set {what} in [defaults]")
    objective = _objective(_table(d, "objective"))
    train = _axes(_table(d, "train"), "train")
    heldout = _axes(_table(d, "heldout"), "heldout")
    spec = TuneSpec(
        name=tu.get("name", "tune"), description=tu.get("description", ""), dtype=dtype, dt=dt,
        cycle_step=float(number("tune.cycle_step", tu.get("cycle_step", 2), integer=True)), lead=lead, window=window,
        chunk=chunk, optimizer=opt, learning_rate=number("tune.learning_rate", tu.get("learning_rate", 0.1), positive=True),
        iterations=int(number("tune.iterations", tu.get("iterations", 40), positive=True, integer=True)),
        clip_norm=number("tune.clip_norm", tu.get("clip_norm", 1.0), positive=True),
        clip_run=number("tune.clip_run", tu.get("clip_run", 1.0), positive=True),
        fd_step=number("tune.fd_step", tu.get("fd_step", 0.25), positive=True),
        defaults=defaults, params=params, objective=objective, train=train, heldout=heldout,
        heldout_duration=number("tune.heldout_duration", tu.get("heldout_duration", 6.4), positive=True), text=text)
    if lead <= 0.5 * float(base.push.ramp):
        raise SpecError(f"tune.lead {lead:g} s must exceed half the push's ramp ({0.5 * float(base.push.ramp):g} s)")
    return spec


def _tuned_params(raw, base):
    """The [params] table: a ``TunedParam`` per tuned gain (its range, start value inside it, gradient source);
    base: the defaults with the spec's [defaults] applied."""
    if not raw:
        raise SpecError(f"[params] is empty: name at least one of {', '.join(TUNABLE)}")
    params = []
    for k, v in raw.items():
        if k not in TUNABLE:
            raise SpecError(f"params.{k}: tunable parameters are {', '.join(TUNABLE)}")
        if not isinstance(v, dict):
            raise SpecError(f"params.{k} must be a table like {{range = [lo, hi]}}, got {v!r}")
        gap = k == "comp.ds"
        key = "gap" if gap else "range"
        _check_fields(v, {key, "init", "grad"}, f"params.{k}")
        r = v.get(key)
        if not (isinstance(r, list) and len(r) == 2):
            raise SpecError(f"params.{k}.{key} must be [lo, hi]" + (" (bounds of ds - d0)" if gap else "")
                            + f", got {r!r}")
        lo, hi = (number(f"params.{k}.{key}", x) for x in r)
        if not 0 <= lo < hi:
            raise SpecError(f"params.{k}.{key} must satisfy 0 <= lo < hi, got {r!r}")
        init = float(number(f"params.{k}.init", v["init"])) if "init" in v else float(paths.get_path(base, k))
        if gap:  # tuned as ds - d0, d0 at its start value
            d0_init = raw.get("comp.d0", {}).get("init", float(base.comp.d0))
            init -= float(d0_init)
        if not lo < init < hi:
            what = "ds - d0" if gap else k
            raise SpecError(f"params.{k}: the start value {what} = {init:g} is not inside ({lo:g}, {hi:g})")
        g = v.get("grad", "ad")
        if g not in ("ad", "fd"):
            raise SpecError(f"params.{k}.grad must be 'ad' or 'fd', got {g!r}")
        params.append(TunedParam(k, lo, hi, float(init), g, gap))
    return tuple(params)


def _objective(ob):
    """The [objective] table as an ``Objective``, checked (scales > 0, weights >= 0, fail beyond safe)."""
    fields = {f.name for f in dataclasses.fields(Objective)}
    _check_fields(ob, fields, "objective")
    for k, v in ob.items():
        number(f"objective.{k}", v)
        if (k.endswith("_scale") or k == "smooth") and not v > 0:
            raise SpecError(f"objective.{k} must be > 0, got {v!r}")
        if k.endswith("_weight") and v < 0:
            raise SpecError(f"objective.{k} must be >= 0, got {v!r}")
    objective = Objective(**{k: float(v) for k, v in ob.items()})
    for t in TERMS:
        safe, fail = getattr(objective, f"{t}_safe"), getattr(objective, f"{t}_fail")
        if not fail > safe:
            raise SpecError(f"objective.{t}_fail ({fail:g}) must be > objective.{t}_safe ({safe:g})")
    if not objective.freeze_factor > 0:
        raise SpecError(f"objective.freeze_factor must be > 0, got {objective.freeze_factor:g}")
    return objective


def with_grad(spec: TuneSpec, grad):
    """The spec with every tuned parameter's gradient source set to ``grad`` ("ad" | "fd"), except h_max, whose
    automatic gradient is identically 0 (it stays "fd")."""
    if grad not in ("ad", "fd"):
        raise SpecError(f"grad must be 'ad' or 'fd', got {grad!r}")
    ps = tuple(dataclasses.replace(p, grad="fd" if p.path == "comp.h_max" else grad) for p in spec.params)
    return dataclasses.replace(spec, params=ps)


def load_tune_spec(path) -> TuneSpec:

    d, text = paths.read_toml(path, "tuning spec")
    return parse_tune_spec(d, text)


def sweep_spec(spec: TuneSpec, which="train", defaults=None, duration=None, name=None):
    """The push set ``which`` ("train" | "heldout") as a sweep ``Spec`` grid (one ensemble member), so that
    ``sweep_specs.build_params`` / ``runner.run_sweep`` build and run it (push.phase -> push.start as in a sweep)."""

    axes = getattr(spec, which)
    d = {"sweep": {"name": name or f"{spec.name}-{which}", "dtype": spec.dtype, "dt": spec.dt,
                   "duration": duration or spec.heldout_duration, "cycle_step": int(spec.cycle_step),
                   "chunk_size": 1},
         "defaults": {}, "axis": [{"name": k, "values": list(v)} for k, v in axes.items()]}
    s = sweep_specs.parse_spec(d, "", pipeline.default_params())
    s.defaults = dict(spec.defaults if defaults is None else defaults)
    s.text = spec.text + f"\n# set: {which}\n" + json.dumps(
        {k: (v if isinstance(v, str) else float(v)) for k, v in s.defaults.items()})
    s.chunk_size = min(s.n_runs, 256)
    return s


# --------------------------------------------------------------------------------------------- reparametrization
def _sigmoid_inv(u):
    return math.log(u / (1.0 - u))


def initial_z(spec: TuneSpec):
    """Unconstrained start vector z (n_params,) for the spec's start values."""
    return np.array([_sigmoid_inv((p.init - p.lo) / (p.hi - p.lo)) for p in spec.params])


def values_from_z(tuned, z):
    """{path: value} (jnp scalars) from the unconstrained z; ds from d0 + gap (d0 from the tuned d0 if it is tuned,
    else None: the caller adds the fixed d0)."""

    out = {}
    for i, p in enumerate(tuned):
        out[p.path] = p.lo + (p.hi - p.lo) * jax.nn.sigmoid(z[i])
    return out


def apply_values(params, tuned, z):
    """Params (batched or not) with the tuned gains set from z (broadcast over any batch axis)."""

    vals = values_from_z(tuned, z)
    comp = params.comp
    shape = comp.d0.shape
    d0 = vals.get("comp.d0", comp.d0)
    rep = {}
    for p in tuned:
        f = p.path.split(".")[1]
        v = vals[p.path]
        if p.gap:
            v = d0 + v
        rep[f] = jnp.broadcast_to(v.astype(comp.d0.dtype), shape)
    if "d0" in rep:
        rep["d0"] = jnp.broadcast_to(d0.astype(comp.d0.dtype), shape)
    return dataclasses.replace(params, comp=dataclasses.replace(comp, **rep))


def gains(spec: TuneSpec, z):
    """{path: float} of the physical gains for z (ds as ds, not the gap)."""

    vals = {k: float(v) for k, v in values_from_z(spec.params, np.asarray(z)).items()}
    d0 = vals.get("comp.d0", float(spec.defaults.get("comp.d0", pipeline.default_params().comp.d0)))
    if "comp.ds" in vals:
        vals["comp.ds"] = d0 + vals["comp.ds"]
    return vals


# --------------------------------------------------------------------------------------------- objective
def _sp(x, s):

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


def term_weights(ob: Objective):
    return (ob.zmp_weight, ob.tilt_weight, ob.rise_weight)


class _Window(NamedTuple):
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
    mode at the end (must be idle)."""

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
    cfg = pipeline.Config(dt=dt, n_steps=n_max, record_every=1, **dict(options))

    def one(p, n):
        s0 = pipeline.canonical(pipeline.initial_state(cfg, p), p.comp.d0.dtype)
        s, dev, _ = pipeline.simulate(cfg, p, s0, metrics.deviation_observer(n))
        return s, dev.d_max

    _PREFIX_CACHE[key] = engine.jit(jax.vmap(one))
    return _PREFIX_CACHE[key]


def batch_params(spec: TuneSpec, which="train", defaults=None):
    """Batched Params of a push set (in the spec's dtype) and its point table."""
    s = sweep_spec(spec, which, defaults)
    cols = sweep_specs.point_table(s)
    return sweep_specs.build_params(s, cols, slice(None)), cols, s


def make_run_objective(spec: TuneSpec):
    """J_i(z, params_i, state_i) -> (J_i, (terms_i (3,), fell_i)) for ONE run (unbatched); not jitted. The
    step carries the code the training runs use (``runner.step_options``)."""

    cfg = pipeline.Config(dt=spec.dt, n_steps=spec.n_window, record_every=1,
                          **runner.step_options(batch_params(spec, "train")[0]))
    n_chunks = spec.n_window // spec.chunk
    ob = spec.objective
    w = term_weights(ob)

    def J(z, params, state):
        p = apply_values(params, spec.params, z)
        terms, fell = window_cost(cfg, ob, n_chunks, spec.chunk, p, state)
        return w[0] * terms[0] + w[1] * terms[1] + w[2] * terms[2], (terms, fell)

    return J


def make_optimizer(spec: TuneSpec, learning_rate=None, optimizer=None):
    """optax: clip the (batch mean) gradient's global norm at ``clip_norm``, then the optimizer; an update with
    a non-finite gradient is skipped (``apply_if_finite``)."""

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


# --------------------------------------------------------------------------------------------- the run
@dataclasses.dataclass
class TuneResult:
    z: np.ndarray
    gains: dict
    default_gains: dict
    history: list  # per iteration: dict(it, J, terms, fell, grad_norm, gains)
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
    d0_lo = [p.lo for p in spec.params if p.path == "comp.d0"]
    d0_min = d0_lo[0] if d0_lo else float(params.comp.d0[0])
    paper_on = bool(np.any(np.asarray(params.comp.kind) == 1.0))
    if paper_on and (np.any(mode != 0) or float(dmax.max()) >= d0_min):
        raise SpecError(f"the compensator acts before the tuning window (largest single-support |d| before the "
                        f"pushes = {100 * float(dmax.max()):.2f} cm, d0 may go down to {100 * d0_min:.2f} cm): raise "
                        f"the lower bound of comp.d0 above it")
    moved = np.abs(np.asarray(states.comp.stride.shift)) + np.abs(np.asarray(states.comp.stride.delta))
    if any(p.path in STEP_GAINS for p in spec.params) and float(moved.max()) > 0.0:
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
        info = jax.tree_util.tree_map(np.asarray, info)
        val = float(info.J)
        rg = info.run_grad_norm
        rec = dict(iteration=it, J=val, terms=dict(zip(TERMS, map(float, info.terms))), fell=int(np.sum(info.fell)),
                   grad=[float(x) for x in info.grad], grad_norm=float(np.linalg.norm(info.grad)),
                   grad_raw=[float(x) for x in info.grad_raw],
                   run_grad_norm=dict(median=float(np.median(rg)), max=float(np.max(rg)),
                                      clipped=int(np.sum(rg > spec.clip_run))),
                   gains=gains(spec, z), wall_s=time.time() - ti)
        hist.append(rec)
        if math.isfinite(val) and val < best[0]:
            best = (val, np.asarray(z), it)
        gs = " ".join(f"{k.split('.')[1]}={v:.4g}" for k, v in rec["gains"].items())
        log(f"it {it:3d}  J={val:.5f}  (zmp {rec['terms']['zmp']:.4f} tilt {rec['terms']['tilt']:.4f} "
            f"rise {rec['terms']['rise']:.4f})  fell {rec['fell']}/{n}  |g|={rec['grad_norm']:.3g} "
            f"(runs: median {rec['run_grad_norm']['median']:.3g}, max {rec['run_grad_norm']['max']:.3g}, "
            f"{rec['run_grad_norm']['clipped']} clipped)  {gs}  [{rec['wall_s']:.1f} s]")
        z, opt_state = z_new, opt_state_new
    zb = best[1] if best[1] is not None else np.asarray(initial_z(spec))
    return TuneResult(zb, gains(spec, zb), gains(spec, initial_z(spec)), hist, best[2], time.time() - t0, step_fn,
                      opt, params, states, float(dmax.max()))


# --------------------------------------------------------------------------------------------- evaluation
def heldout_sweeps(spec: TuneSpec, tuned_values: dict, out_dir: Path, log=print):
    """Run the held-out pushes with the default and the tuned gains as two sweeps (``runner.run_sweep``) into
    out_dir/heldout_{default,tuned}.zarr (replaced if present). Returns (ds_default, ds_tuned)."""
    res = []
    for label, extra in (("default", {}), ("tuned", tuned_values)):
        path = out_dir / f"heldout_{label}.zarr"
        if path.exists():
            shutil.rmtree(path)
        s = sweep_spec(spec, "heldout", {**spec.defaults, **extra}, name=f"{spec.name}-heldout-{label}")
        t = time.time()
        ds = runner.run_sweep(s, path, progress=False)
        log(f"held-out {label}: {s.n_runs} walks of {s.duration:g} s in {time.time() - t:.1f} s -> {path}")
        res.append(ds)
    return res


def summarize(ds):
    """Success (its n and Wilson 95 % interval; a diverged run is neither a success nor a failure, so it leaves
    n), min ZMP margin and base rise of a held-out sweep (SI units)."""
    succ = np.asarray(ds["success"].values, bool)
    div = np.asarray(ds["diverged"].values, bool)
    ok = succ.ravel()
    marg = np.asarray(ds["min_margin_m"].values, float).ravel()
    rise = np.asarray(ds["base_rise_max_m"].values, float).ravel()
    fin = ok & np.isfinite(marg)
    forces = np.asarray(ds["push.force"].values, float)
    k, n = stats.cell_counts(ok, div.ravel())
    _, lo, hi = stats.wilson(k, n)
    f_ax = ds["success"].dims.index("push.force")
    k_f, n_f = stats.cell_counts(np.moveaxis(succ, f_ax, 0).reshape(len(forces), -1),
                                 np.moveaxis(div, f_ax, 0).reshape(len(forces), -1))

    def stat(f, a, m):
        return float(f(a[m])) if np.any(m) else None

    return dict(
        n_runs=int(n), success_fraction=float(k / n) if n else None, success_ci95=[float(lo), float(hi)],
        n_diverged=int(div.sum()),
        min_margin_m=dict(mean_over_survivors=stat(np.mean, marg, fin), worst_over_survivors=stat(np.min, marg, fin)),
        base_rise_max_m=dict(mean_over_survivors=stat(np.mean, rise, ok), max_over_survivors=stat(np.max, rise, ok)),
        success_by_force={f"{f:g}": (float(a / b) if b else None) for f, a, b in zip(forces, k_f, n_f)})


def paired_heldout(ds_default, ds_tuned):
    """The tuned gains against the default ones on the same held-out pushes (run by run, docs/metrics.md
    section 10): the exact McNemar test on the discordant pairs (pairs where either run diverged are left out)."""
    a = np.asarray(ds_default["success"].values, bool).ravel()
    b = np.asarray(ds_tuned["success"].values, bool).ravel()
    keep = ~(np.asarray(ds_default["diverged"].values, bool).ravel() | np.asarray(ds_tuned["diverged"].values,
                                                                                  bool).ravel())
    only_default, only_tuned, p = stats.mcnemar(a[keep], b[keep])
    return dict(n_pairs=int(keep.sum()), only_default=int(only_default), only_tuned=int(only_tuned),
                difference=float(b[keep].mean() - a[keep].mean()) if keep.any() else None, mcnemar_p=float(p))


def write_tuned_params(path, spec: TuneSpec, tuned: dict, meta: dict):
    """Write the tuned gains (with the spec's numeric comp.* defaults, e.g. kind and order, so that the file alone
    selects the tuned compensator) as a parameter file for ``--params`` (``paths.write_params_file``). meta
    values must be numbers or strings (TOML scalars); anything else is written as its str()."""
    values = {**{k: v for k, v in spec.defaults.items() if k.startswith("comp.") and not isinstance(v, str)},
              **tuned}
    meta = {k: (v if isinstance(v, (int, float, str)) and not isinstance(v, bool) else str(v))
            for k, v in meta.items()}
    paths.write_params_file(path, values, meta)
    return Path(path)


def run(spec: TuneSpec, out_dir, iterations=None, learning_rate=None, optimizer=None, heldout=True, grad=None,
        log=print):
    """The whole ``jaxbiped tune``: optimize, write tuned_params.toml, objective.png, history.json, and (heldout)
    the held-out evaluation.json and stability_map.png. grad: override every parameter's gradient source
    ("ad" | "fd", see ``with_grad``). Returns {name: path}."""
    if grad is not None:
        spec = with_grad(spec, grad)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    res = tune(spec, iterations, learning_rate, optimizer, log)
    files = {}
    meta = dict(tool="jaxbiped tune", spec=spec.name, optimizer=optimizer or spec.optimizer,
                learning_rate=learning_rate or spec.learning_rate, iterations=len(res.history) - 1,
                best_iteration=res.best_iteration, objective_start=res.history[0]["J"],
                objective_best=res.history[res.best_iteration]["J"],
                gradients=", ".join(f"{p.path} {p.grad}" for p in spec.params),
                note="tuned gains with the spec's comp.* defaults (the strategy they belong to); apply on top of the "
                     "spec's [defaults]")
    files["params"] = write_tuned_params(out_dir / "tuned_params.toml", spec, res.gains, meta)
    files["objective"] = tuning.plot_objective(res.history, spec.objective_summary(), out_dir / "objective.png")
    files["history"] = out_dir / "history.json"
    files["history"].write_text(json.dumps(dict(history=res.history, default_gains=res.default_gains,
                                                tuned_gains=res.gains, best_iteration=res.best_iteration,
                                                tune_wall_s=res.wall_s), indent=1) + "\n")
    log(f"tuning: {res.wall_s:.1f} s; best iteration {res.best_iteration}: J {res.history[0]['J']:.5f} -> "
        f"{res.history[res.best_iteration]['J']:.5f}; wrote {files['params']}")
    if heldout:
        ds_d, ds_t = heldout_sweeps(spec, res.gains, out_dir, log)
        ev = dict(default=dict(gains=res.default_gains, **summarize(ds_d)),
                  tuned=dict(gains=res.gains, **summarize(ds_t)),
                  paired=paired_heldout(ds_d, ds_t),
                  heldout_pushes={k: list(map(float, v)) for k, v in spec.heldout.items()},
                  train_pushes={k: list(map(float, v)) for k, v in spec.train.items()},
                  definitions="success = not fell and not diverged (metrics.evaluate over the whole walk); "
                              "min_margin_m: per run, smallest ZMP distance to the support polygon's edge in "
                              "single support within [push start, push end + 1 s]; base_rise_max_m: per run, "
                              "largest base height above the nominal in that window; both over surviving runs",
                  wall_s=dict(tuning=res.wall_s, total=time.time() - t0))
        files["evaluation"] = out_dir / "evaluation.json"
        files["evaluation"].write_text(json.dumps(ev, indent=1) + "\n")
        tr = _train_points(spec)
        files["map"] = tuning.plot_compare(ds_d, ds_t, out_dir / "stability_map.png", train=tr)
        for lab in ("default", "tuned"):
            e = ev[lab]
            mm = e["min_margin_m"]["mean_over_survivors"]
            br = e["base_rise_max_m"]["mean_over_survivors"]
            log(f"held-out {lab:8s}: success {e['success_fraction']:.3f} (n = {e['n_runs']}, 95 % "
                f"[{e['success_ci95'][0]:.3f}, {e['success_ci95'][1]:.3f}]), min margin (mean over survivors) "
                f"{'-' if mm is None else f'{100 * mm:.2f} cm'}, base rise (mean) {'-' if br is None else f'{100 * br:.2f} cm'}")
        pr = ev["paired"]
        log(f"held-out tuned vs default on the same {pr['n_pairs']} pushes: {pr['only_tuned']} survived only with the "
            f"tuned gains, {pr['only_default']} only with the default; exact McNemar p = {pr['mcnemar_p']:.3g}")
    log(f"done in {time.time() - t0:.1f} s")
    return files


def _train_points(spec):
    s = sweep_spec(spec, "train")
    cols = sweep_specs.point_table(s)
    if "push.phase" not in cols:
        return None
    return np.asarray(cols["push.force"], float), np.asarray(cols["push.phase"], float)
