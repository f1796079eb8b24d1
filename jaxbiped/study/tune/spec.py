"""The tuning spec (TOML, format: ``sweeps/tune.toml``): what is tuned, over which pushes, by which objective
and optimizer (``load_tune_spec``, ``parse_tune_spec``: a ``TuneSpec``), and the reparametrization of the tuned
gains.

Reparametrization (no clipping): every tuned value lives in an open interval, value = lo + (hi - lo) *
sigmoid(z), and optax updates the unconstrained z; ``comp.ds`` is tuned as its gap above d0, so ds > d0 always.
The push sets (``train``, ``heldout``) are grids of push parameters, run as sweeps (``sweep_spec``).
"""
from __future__ import annotations

import dataclasses
import json
import math

import numpy as np

import jax
import jax.numpy as jnp

from jaxbiped import pipeline
from jaxbiped.errors import SpecError
from jaxbiped.study import paths
from jaxbiped.study import spec as sweep_specs
from jaxbiped.study import validate
from jaxbiped.study.validate import number

# the tunable gains, by the strategy that uses them (docs/compensator.md sections 5, 9, 10 and 13)
PAPER_GAINS = ("comp.d0", "comp.ds", "comp.amax", "comp.t_return", "comp.h_max")
DCM_GAINS = ("comp.k_dcm",)
STEP_GAINS = ("comp.step_fwd", "comp.step_back", "comp.step_dead", "comp.t_lock", "comp.t_shift")
TIMING_GAINS = ("comp.t_min", "comp.knee_min", "comp.t_rate", "comp.rate_lock")  # docs/compensator.md section 13
TUNABLE = PAPER_GAINS + DCM_GAINS + STEP_GAINS + TIMING_GAINS
OPTIMIZERS = ("adam", "adamw", "sgd", "rmsprop", "adabelief", "lion")  # optax names
TERMS = ("zmp", "tilt", "rise")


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


@dataclasses.dataclass(frozen=True)
class PushSet:
    """The runs of a critical-push objective: push ``phases`` (of the gait cycle from ``cycle_step``), each
    with ``members`` runs whose phase is jittered within +-cell/2 by draws seeded with ``seed``, for each
    push direction in ``angles`` [rad] (0: from behind, pi: from the front; None: [defaults]' push.angle)."""

    phases: tuple
    members: int
    seed: int
    cell: float
    angles: tuple | None = None


@dataclasses.dataclass(frozen=True)
class CriticalObjective:
    """The critical-push objective (``[objective] kind = "f50"``, docs/metrics.md section 11): maximize the
    ensemble's F50 [N] over the training phases, bisected over ``range`` [N] to ``tolerance`` [N], aggregated
    by the mean or a soft minimum exp-weighted with ``softmin_scale`` [N]; the gradient method's Gaussian
    smoothing (``smoothing`` in z, ``directions`` antithetic pairs per estimate) and CMA-ES's start step
    ``cmaes_sigma`` (in z) and walk budget ``cmaes_walks`` (0: three times the gradient method's)."""

    train: PushSet
    heldout: PushSet
    lo: float = 30.0
    hi: float = 130.0
    tolerance: float = 0.1
    aggregate: str = "mean"
    softmin_scale: float = 5.0
    smoothing: float = 0.15
    directions: int = 4
    cmaes_sigma: float = 0.5
    cmaes_walks: int = 0


@dataclasses.dataclass
class TuneSpec:
    """A parsed, validated tuning spec (``load_tune_spec``); times in seconds, gradients and clips in the
    unconstrained coordinates z."""

    name: str
    description: str
    dtype: str  # "float32" | "float64"
    dt: float  # [s] time step
    cycle_step: float  # the step at which push.phase 0 starts
    lead: float  # [s] the window starts this long before the push
    window: float  # [s] differentiated window length
    chunk: int  # steps per scan chunk of the window
    optimizer: str
    learning_rate: float
    iterations: int
    clip_norm: float  # global norm clip of the batch mean gradient (optax)
    clip_run: float  # norm clip of each run's gradient before the mean
    fd_step: float  # z step of the central differences (parameters with grad "fd")
    defaults: dict  # {path: SI value} for every run (training, held-out)
    params: tuple  # of TunedParam
    objective: Objective
    train: dict  # {axis name (unit suffix allowed): list of values}, grid product
    heldout: dict  # same
    heldout_duration: float  # [s] length of each held-out walk
    text: str  # the file's text (metadata of the held-out sweeps)
    critical: CriticalObjective | None = None  # [objective] kind = "f50": the critical push (train, heldout unused)

    @property
    def n_window(self):
        """Steps in the differentiated window."""
        return int(round(self.window / self.dt))

    def objective_summary(self):
        """What the objective figure names: the spec, the optimizer and the terms' weights."""
        return dict(name=self.name, optimizer=self.optimizer, learning_rate=self.learning_rate,
                    weights=dict(zip(TERMS, term_weights(self.objective))))


def _table(d, key, where="spec"):
    """The table ``d[key]`` ({} if absent); SpecError if it is not a table."""
    v = d.get(key, {})
    if not isinstance(v, dict):
        raise SpecError(f"[{key}] must be a table, got {v!r}")
    return v


def _check_fields(table, allowed, where):
    """SpecError naming the first field of ``table`` not in ``allowed`` (``where``: the table's name)."""
    for k in table:
        if k not in allowed:
            raise SpecError(f"unknown field {where}.{k} (allowed: {', '.join(sorted(allowed))})")


def _axes(table, where):
    """A push set ([train] or [heldout]): {axis name as written: list of numbers (in its unit)}, from lists or
    {linspace = [a, b, n]}; only push parameters vary, push.force among them."""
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
    """Validate a tuning spec (a dict from TOML; ``text``: the file's text, kept as metadata); SpecError (one
    line) on any problem."""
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
                            (STEP_GAINS, float(base.comp.footstep) == 1.0, '"comp.footstep" = 1'),
                            (TIMING_GAINS, float(base.comp.timing) == 1.0, '"comp.timing" = 1')):
        tuned = [p.path for p in params if p.path in group]
        if tuned and not on:
            raise SpecError(f"defaults: {tuned[0]} is tuned but its strategy is off: set {what} in [defaults]")
    ob = _table(d, "objective")
    critical = None
    if ob.get("kind", "surrogate") not in ("surrogate", "f50"):
        raise SpecError(f"objective.kind must be 'surrogate' or 'f50', got {ob['kind']!r}")
    if ob.get("kind") == "f50":
        critical = _critical(ob, _table(d, "train"), _table(d, "heldout"))
        objective, train, heldout = Objective(), {"push.force": [1.0]}, {"push.force": [1.0]}
    else:
        objective = _objective({k: v for k, v in ob.items() if k != "kind"})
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
        heldout_duration=number("tune.heldout_duration", tu.get("heldout_duration", 6.4), positive=True), text=text,
        critical=critical)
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


def _push_set(t, where):
    """A critical-push objective's [train] or [heldout] table as a ``PushSet``."""
    _check_fields(t, {"phases", "members", "seed", "cell", "angles"}, where)
    ang = t.get("angles")
    if ang is not None and (not isinstance(ang, list) or not ang):
        raise SpecError(f"{where}.angles must be a non-empty list of push angles [rad] (0: from behind, pi: from "
                        f"the front), got {ang!r}")
    ang = None if ang is None else tuple(float(number(f"{where}.angles", x)) for x in ang)
    ph, what = t.get("phases"), f"{where}.phases"
    a = ph.get("linspace") if isinstance(ph, dict) and set(ph) == {"linspace"} else None
    if isinstance(a, list) and len(a) == 3:
        ph = list(np.linspace(number(what, a[0]), number(what, a[1]),
                              int(number(what, a[2], positive=True, integer=True))))
    if not isinstance(ph, list) or not ph:
        raise SpecError(f"{what} must be a non-empty list of push phases or {{linspace = [a, b, n]}}, got {ph!r}")
    ph = tuple(float(number(f"{where}.phases", x)) for x in ph)
    if not all(0.0 <= x < 1.0 for x in ph):
        raise SpecError(f"{where}.phases must lie in [0, 1) (a fraction of the gait cycle), got {ph!r}")
    members = int(number(f"{where}.members", t.get("members", 4), positive=True, integer=True))
    validate.check_size((len(ang or (0,)), len(ph), members), what=f"[{where}] angles x phases x members")
    return PushSet(ph, members, int(number(f"{where}.seed", t.get("seed", 0), integer=True)),
                   float(number(f"{where}.cell", t.get("cell", 1.0 / 30.0), positive=True)), ang)


def _critical(ob, train, heldout):
    """The [objective] table of ``kind = "f50"`` and its [train] / [heldout] push sets, checked."""
    fields = {f.name for f in dataclasses.fields(CriticalObjective)} - {"train", "heldout", "lo", "hi"}
    _check_fields(ob, fields | {"kind", "range"}, "objective")
    r = ob.get("range", [30.0, 130.0])
    if not (isinstance(r, list) and len(r) == 2):
        raise SpecError(f"objective.range must be [lo, hi] push forces [N], got {r!r}")
    lo, hi = (float(number("objective.range", x)) for x in r)
    if not 0.0 <= lo < hi:
        raise SpecError(f"objective.range must satisfy 0 <= lo < hi, got {r!r}")
    kw = {}
    for k in ("tolerance", "softmin_scale", "smoothing", "cmaes_sigma"):
        if k in ob:
            kw[k] = float(number(f"objective.{k}", ob[k], positive=True))
    for k in ("directions", "cmaes_walks"):
        if k in ob:
            kw[k] = int(number(f"objective.{k}", ob[k], positive=k == "directions", integer=True))
    agg = ob.get("aggregate", "mean")
    if agg not in ("mean", "softmin"):
        raise SpecError(f"objective.aggregate must be 'mean' or 'softmin', got {agg!r}")
    tr, ho = _push_set(train, "train"), _push_set({"seed": 1, **heldout}, "heldout")
    if tr.seed == ho.seed:
        raise SpecError("heldout.seed must differ from train.seed (the held-out members are new draws)")
    return CriticalObjective(tr, ho, lo, hi, aggregate=agg, **kw)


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
    """Read and validate the tuning spec at ``path``; SpecError (one line) on any problem."""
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


def batch_params(spec: TuneSpec, which="train", defaults=None):
    """(batched Params of the push set ``which``, its point table {path: (n_runs,) values}, its sweep ``Spec``);
    the Params' leaves have a leading (n_runs,) axis, in the spec's dtype."""
    s = sweep_spec(spec, which, defaults)
    cols = sweep_specs.point_table(s)
    return sweep_specs.build_params(s, cols, slice(None)), cols, s


# --------------------------------------------------------------------------------------------- reparametrization
def _sigmoid_inv(u):
    return math.log(u / (1.0 - u))


def initial_z(spec: TuneSpec):
    """Unconstrained start vector z (n_params,) for the spec's start values."""
    return np.array([_sigmoid_inv((p.init - p.lo) / (p.hi - p.lo)) for p in spec.params])


def values_from_z(tuned, z):
    """{path: value} (() jnp arrays) of the tuned parameters ``tuned`` from the unconstrained z (n_params,):
    lo + (hi - lo) sigmoid(z_i); for comp.ds that is the gap ds - d0 (the caller adds d0)."""
    out = {}
    for i, p in enumerate(tuned):
        out[p.path] = p.lo + (p.hi - p.lo) * jax.nn.sigmoid(z[i])
    return out


def apply_values(params, tuned, z):
    """Params (batched or not) with the tuned gains set from z (n_params,), broadcast over any batch axis, in
    the dtype of comp.d0; comp.ds is set to d0 + its gap."""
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
    """{path: float} of the physical gains [SI] for z (n_params,): comp.ds as ds, not the gap (d0 the tuned one,
    else the spec's default)."""
    vals = {k: float(v) for k, v in values_from_z(spec.params, np.asarray(z)).items()}
    d0 = vals.get("comp.d0", float(spec.defaults.get("comp.d0", pipeline.default_params().comp.d0)))
    if "comp.ds" in vals:
        vals["comp.ds"] = d0 + vals["comp.ds"]
    return vals


def term_weights(ob: Objective):
    """The weights (w_zmp, w_tilt, w_rise) of the objective's three terms, in ``TERMS`` order."""
    return (ob.zmp_weight, ob.tilt_weight, ob.rise_weight)
