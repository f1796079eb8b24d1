"""The sweep file (TOML; see ``sweeps/default.toml`` and ``sweeps/README.md``): parsing and validation
(``load_spec``), the point table of every run (``point_table``) and the batched parameters of a slice of runs
(``build_params``).

Spec::

    [sweep]     name, description, dtype ("float32"|"float64"), seed, chunk_size, dt [s], duration [s],
                cycle_step (the step at which push.phase 0 starts), mode ("grid" | "random"), samples (random),
                warm_start [s] (0: every run from standing; else each run starts from the undisturbed walk's
                state at the last 0.2 s grid point (``runner.SEGMENT_STEPS`` steps) at least this long before
                its push, and lasts ``duration`` from there)
    [defaults]  "dotted.path" = value        parameter overrides for every run
    [[axis]]    name = "dotted.path", and one of: values = [...], linspace = [start, stop, num],
                range = [lo, hi] (random mode only)
    [ensemble]  n = members of every point (each with its own seeded draws); paired = the axes across which
                the members' draws are the same (default: every comp.* axis, so compensator variants meet the
                same pushes); [ensemble.perturb] "dotted.path" = {normal = sigma}, {uniform = [lo, hi]}
                (added to the point's value) or {cell = w} (uniform over w times the axis's step, centred on
                the point: jitter within the grid cell; the path must be an evenly spaced axis)
    [boundary]  (``jaxbiped boundary`` only) name = "push.force" (the searched parameter, not an axis),
                range = [lo, hi] (the bracket), tolerance (default 0.25, in the name's unit)

Paths and units: ``jaxbiped.study.paths``; every check: ``jaxbiped.study.validate``.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxbiped import pipeline
from jaxbiped.errors import SpecError
from jaxbiped.study import validate
from jaxbiped.study.paths import (DERIVED, apply_overrides, check_path, get_path, parse_overrides, phase_start,
                                  read_toml, set_path, split_unit, value_to_si)
from jaxbiped.study.validate import number, validate_values
from jaxbiped.study.variants import VARIANTS

SECTIONS = ("sweep", "defaults", "axis", "ensemble", "boundary")
SWEEP_FIELDS = ("name", "description", "dtype", "seed", "chunk_size", "dt", "duration", "cycle_step", "mode",
                "samples", "warm_start")


@dataclasses.dataclass
class Axis:
    """One axis of a grid (or a range of a random sweep)."""

    name: str  # as written (with unit suffix)
    path: str  # without suffix
    values: list  # as written (numbers or strings), for coordinates
    si: np.ndarray | None  # numeric SI values (None for string axes)


@dataclasses.dataclass
class Boundary:
    """The [boundary] table: the parameter searched for its 50 % success crossing, and its bracket (SI)."""

    name: str  # as written (with unit suffix)
    path: str
    lo: float
    hi: float
    tolerance: float


@dataclasses.dataclass
class Spec:
    """A parsed, validated sweep file (``load_spec``); dt, duration, warm_start in seconds."""

    name: str
    description: str
    dtype: str
    seed: int
    chunk_size: int
    dt: float
    duration: float
    cycle_step: float
    mode: str
    samples: int
    defaults: dict
    axes: list
    ensemble_n: int
    perturb: dict  # {path: (kind, arg)}: ("normal", sigma) or ("uniform", [lo, hi]), SI (a cell is a uniform)
    text: str  # the file's text (metadata)
    warm_start: float = 0.0  # [s] lead before each push of the warm start (0 = every run from standing)
    paired: tuple = ()  # axis paths across which the ensemble's draws are shared (paired comparisons)
    boundary: Boundary | None = None  # the [boundary] table (jaxbiped boundary), else None

    @property
    def shape(self):
        if self.mode == "random":
            return (self.samples, self.ensemble_n)
        return tuple(len(a.values) for a in self.axes) + (self.ensemble_n,)

    @property
    def n_runs(self):
        return int(np.prod(self.shape))



# The kinds of spec file, by the top-level table that marks them (the first found wins; sweeps/*.toml): a tuning
# spec has [tune], an mfpt study [mfpt], a boundary search [boundary]; a plain sweep has none of them but
# [sweep], [[axis]] or [ensemble]. Each kind is run by the ``jaxbiped`` command of its name.
SPEC_KINDS = ("tune", "mfpt", "boundary", "sweep")


def spec_kind(d):
    """The kind of a spec file from its parsed TOML ``d`` (``SPEC_KINDS``): "tune", "mfpt", "boundary" or
    "sweep"; None if none of the marking tables is there (the loader reports what is wrong)."""
    for kind in ("tune", "mfpt", "boundary"):
        if kind in d:
            return kind
    return "sweep" if any(k in d for k in ("sweep", "axis", "ensemble")) else None


def file_kind(path):
    """``spec_kind`` of the spec file at ``path``; None if it cannot be read as TOML (its loader then reports
    why, in its own words)."""
    try:
        d, _ = read_toml(path)
    except SpecError:
        return None
    return spec_kind(d)


def load_spec(path) -> Spec:
    """Parse and validate a sweep file. Raises SpecError (one line) on any problem."""
    d, text = read_toml(path, "sweep file")
    return parse_spec(d, text, pipeline.default_params())


def parse_spec(d, text, params) -> Spec:
    """A ``Spec`` from the parsed TOML ``d`` (``text``: the file's text, kept as metadata); ``params``: the
    defaults the paths are checked against."""
    if not d:
        raise SpecError("the sweep file is empty (only comments?): it needs at least one [[axis]] table "
                        "(see sweeps/default.toml)")
    for k in d:
        if k not in SECTIONS:
            raise SpecError(f"unknown section [{k}] (allowed: {', '.join(sorted(SECTIONS))})")
    sw = _sweep_table(d.get("sweep", {}))
    raw_axes = d.get("axis", [])
    if not isinstance(raw_axes, list):
        raise SpecError("axis must be an array of tables ([[axis]])")
    if not raw_axes and "ensemble" not in d:
        raise SpecError("the sweep file has no [[axis]] and no [ensemble]: there is nothing to sweep "
                        "(see sweeps/default.toml)")
    defaults = parse_overrides(d.get("defaults", {}), params, "defaults")
    axes = _axes(raw_axes, params, sw["mode"])
    n_ens, perturb, paired = _ensemble(d.get("ensemble", {}), params, axes, sw["mode"])
    spec = Spec(sw["name"], sw["description"], sw["dtype"], sw["seed"], sw["chunk_size"], sw["dt"], sw["duration"],
                sw["cycle_step"], sw["mode"], sw["samples"], defaults, axes, n_ens, perturb, text, sw["warm_start"],
                paired, _boundary(d.get("boundary"), params, axes, perturb))
    validate.check_size(spec.shape, n_columns=len(axes) + len(perturb))
    if spec.warm_start > 0:
        varying = [a.path for a in axes] + list(perturb)
        bad = [p for p in varying if not (p.startswith("push.") or p.startswith("comp."))]
        if bad:
            raise SpecError(f"sweep.warm_start needs every axis and perturbation to be a push.* or comp.* parameter "
                            f"(the walk before the push must be the same for every run); {bad[0]!r} is not")
    spec.chunk_size = min(spec.chunk_size, spec.n_runs)  # a small sweep is one chunk, not one padded to chunk_size
    if int(round(spec.duration / spec.dt)) < 1:
        raise SpecError(f"sweep.duration {spec.duration!r} is shorter than one time step {spec.dt!r}")
    return spec


def _sweep_table(sw):
    """The [sweep] table's fields, checked, with their defaults."""
    if not isinstance(sw, dict):
        raise SpecError("sweep must be a table ([sweep])")
    for k in sw:
        if k not in SWEEP_FIELDS:
            raise SpecError(f"unknown field sweep.{k} (allowed: {', '.join(sorted(SWEEP_FIELDS))})")
    dtype = sw.get("dtype", "float32")
    if dtype not in ("float32", "float64"):
        raise SpecError(f"sweep.dtype must be 'float32' or 'float64', got {dtype!r}")
    mode = sw.get("mode", "grid")
    if mode not in ("grid", "random"):
        raise SpecError(f"sweep.mode must be 'grid' or 'random', got {mode!r}")
    warm_start = float(number("sweep.warm_start", sw.get("warm_start", 0.0)))
    if warm_start < 0:
        raise SpecError(f"sweep.warm_start must be >= 0 (0 = off), got {warm_start!r}")
    return dict(
        name=str(sw.get("name", "sweep")), description=str(sw.get("description", "")), dtype=dtype, mode=mode,
        seed=int(number("sweep.seed", sw.get("seed", 0), integer=True)),
        chunk_size=int(number("sweep.chunk_size", sw.get("chunk_size", 256), positive=True, integer=True)),
        dt=number("sweep.dt", sw.get("dt", 1e-3), positive=True),
        duration=number("sweep.duration", sw.get("duration", 6.4), positive=True),
        cycle_step=float(number("sweep.cycle_step", sw.get("cycle_step", 2), integer=True)),
        samples=int(number("sweep.samples", sw.get("samples", 1), positive=True, integer=True)),
        warm_start=warm_start)


def _boundary(b, params, axes, perturb):
    """The [boundary] table as a ``Boundary`` (None if absent), checked."""
    if b is None:
        return None
    if not isinstance(b, dict):
        raise SpecError("boundary must be a table ([boundary])")
    for k in b:
        if k not in ("name", "range", "tolerance"):
            raise SpecError(f"unknown field boundary.{k} (allowed: name, range, tolerance)")
    name = b.get("name", "push.force")
    if not isinstance(name, str):
        raise SpecError(f"boundary.name must be a dotted parameter path, got {name!r}")
    p, scale = split_unit(name)
    check_path(params, p)
    if p in DERIVED:
        raise SpecError(f"boundary.name: {p} cannot be searched (use a numeric parameter such as push.force)")
    if p in {a.path for a in axes} or p in perturb:
        raise SpecError(f"boundary.name {p!r} is also an axis or perturbed; the search sets it")
    r = b.get("range")
    if not (isinstance(r, list) and len(r) == 2):
        raise SpecError(f"boundary.range must be [lo, hi], got {r!r}")
    lo, hi = (value_to_si(p, number(f"boundary.range[{i}]", x), scale, "boundary.range") for i, x in enumerate(r))
    if not hi > lo:
        raise SpecError(f"boundary.range is empty or reversed: hi {r[1]!r} must be > lo {r[0]!r}")
    validate_values({p: [lo, hi]}, "boundary.range")
    tol = number("boundary.tolerance", b.get("tolerance", 0.25), positive=True) * scale
    return Boundary(name, p, float(lo), float(hi), float(tol))


def _axes(raw_axes, params, mode):
    """The [[axis]] tables as ``Axis`` objects, checked."""
    axes, seen = [], set()
    for i, a in enumerate(raw_axes):
        field = f"axis[{i}]"
        if not isinstance(a, dict) or "name" not in a:
            raise SpecError(f"{field}.name is missing")
        p, scale = split_unit(a["name"])
        check_path(params, p)
        if p in seen:
            raise SpecError(f"{field}.name {a['name']!r} appears twice")
        seen.add(p)
        vals = _axis_values(a, field, mode)
        si = [value_to_si(p, v, scale, f"{field}.values") for v in vals]
        numeric = p != "comp.variant"
        if numeric and p not in DERIVED:
            validate_values({p: si}, f"{field} ({a['name']})")
        if p == "push.phase" and any(not 0.0 <= v < 1.0 for v in si):
            raise SpecError(f"{field}: push.phase values must lie in [0, 1), got {vals}")
        axes.append(Axis(a["name"], p, vals, np.asarray(si, float) if numeric else None))
    if mode == "random" and any("range" not in a for a in raw_axes):
        raise SpecError("sweep.mode = 'random' needs a range = [lo, hi] on every axis")
    return axes


def _axis_values(a, field, mode):
    """The values of one axis table, from its one form (values, linspace or range)."""
    forms = [k for k in ("values", "linspace", "range") if k in a]
    if len(forms) != 1:
        raise SpecError(f"{field} ({a['name']}) needs exactly one of values, linspace, range; got {forms}")
    if "values" in a:
        vals = a["values"]
        if not isinstance(vals, list) or not vals:
            raise SpecError(f"{field}.values must be a non-empty list, got {vals!r}")
        validate.check_size((len(vals),), what=f"{field}.values")
        return vals
    if "linspace" in a:
        ls = a["linspace"]
        if not (isinstance(ls, list) and len(ls) == 3):
            raise SpecError(f"{field}.linspace must be [start, stop, num], got {ls!r}")
        lo, hi = number(f"{field}.linspace[0]", ls[0]), number(f"{field}.linspace[1]", ls[1])
        n = int(number(f"{field}.linspace[2]", ls[2], positive=True, integer=True))
        validate.check_size((n,), what=f"{field}.linspace")  # before allocating
        if n > 1 and not hi > lo:
            raise SpecError(f"{field}.linspace is empty or reversed: stop {hi!r} must be > start {lo!r}")
        return np.linspace(lo, hi, n).tolist()
    if mode != "random":
        raise SpecError(f"{field}.range needs sweep.mode = 'random'")
    r = a["range"]
    if not (isinstance(r, list) and len(r) == 2):
        raise SpecError(f"{field}.range must be [lo, hi], got {r!r}")
    lo, hi = number(f"{field}.range[0]", r[0]), number(f"{field}.range[1]", r[1])
    if not hi > lo:
        raise SpecError(f"{field}.range is empty or reversed: hi {hi!r} must be > lo {lo!r}")
    return [lo, hi]


def _ensemble(ens, params, axes, mode):
    """(members per point, {path: (kind, arg)} of seeded perturbations, paired axis paths) from the [ensemble]
    table; a {cell = w} perturbation becomes uniform over w times its axis's step."""
    if not isinstance(ens, dict):
        raise SpecError("ensemble must be a table ([ensemble])")
    for k in ens:
        if k not in ("n", "perturb", "paired"):
            raise SpecError(f"unknown field ensemble.{k} (allowed: n, paired, perturb)")
    n_ens = int(number("ensemble.n", ens.get("n", 1), positive=True, integer=True))
    by_path = {a.path: a for a in axes}
    perturb = {}
    raw = ens.get("perturb", {})
    if not isinstance(raw, dict):
        raise SpecError("ensemble.perturb must be a table ([ensemble.perturb])")
    for k, v in raw.items():
        p, scale = split_unit(k)
        check_path(params, p)
        if p in DERIVED and p != "push.phase":
            raise SpecError(f"ensemble.perturb.{k}: {p} cannot be perturbed")
        if not isinstance(v, dict) or len(v) != 1 or next(iter(v)) not in ("normal", "uniform", "cell"):
            raise SpecError(f"ensemble.perturb.{k} must be {{normal = sigma}}, {{uniform = [lo, hi]}} or "
                            f"{{cell = width}}, got {v!r}")
        kind, arg = next(iter(v.items()))
        if kind == "normal":
            arg = number(f"ensemble.perturb.{k}.normal", arg) * scale
            if arg < 0:
                raise SpecError(f"ensemble.perturb.{k}.normal must be >= 0, got {arg!r}")
        elif kind == "cell":
            kind, arg = "uniform", _cell_range(k, p, arg, by_path.get(p), mode)
        else:
            if not (isinstance(arg, list) and len(arg) == 2):
                raise SpecError(f"ensemble.perturb.{k}.uniform must be [lo, hi], got {arg!r}")
            arg = [number(f"ensemble.perturb.{k}.uniform", x) * scale for x in arg]
            if not arg[1] >= arg[0]:
                raise SpecError(f"ensemble.perturb.{k}.uniform is reversed: {arg!r}")
        perturb[p] = (kind, arg)
    if "paired" in ens:
        paired = ens["paired"]
        if not isinstance(paired, list) or not all(isinstance(x, str) for x in paired):
            raise SpecError(f"ensemble.paired must be a list of axis names, got {paired!r}")
        paired = [split_unit(x)[0] for x in paired]
        for x in paired:
            if x not in by_path:
                raise SpecError(f"ensemble.paired: {x!r} is not an axis (axes: {', '.join(by_path) or 'none'})")
            if x in perturb:
                raise SpecError(f"ensemble.paired: {x!r} is also perturbed; its draws cannot be shared across it")
    else:
        paired = [a.path for a in axes if a.path.startswith("comp.") and a.path not in perturb and mode == "grid"]
    if mode == "random" and paired:
        raise SpecError("ensemble.paired needs sweep.mode = 'grid' (a random sweep's samples share no draws)")
    return n_ens, perturb, tuple(paired)


def _cell_range(k, p, w, axis, mode):
    """[lo, hi] (SI) of a {cell = w} jitter: +-w/2 times the step of the evenly spaced axis ``p``."""
    w = number(f"ensemble.perturb.{k}.cell", w)
    if not 0.0 <= w <= 1.0:
        raise SpecError(f"ensemble.perturb.{k}.cell must be in [0, 1] (a fraction of the axis's step), got {w!r}")
    if mode != "grid" or axis is None or axis.si is None or len(axis.si) < 2:
        raise SpecError(f"ensemble.perturb.{k}: cell jitter needs {p!r} to be a numeric grid axis with >= 2 values")
    step = np.diff(axis.si)
    if not np.allclose(step, step[0], rtol=1e-6, atol=0.0):
        raise SpecError(f"ensemble.perturb.{k}: cell jitter needs the axis {p!r} to be evenly spaced")
    return [-0.5 * w * float(step[0]), 0.5 * w * float(step[0])]


def resolved_defaults(spec: Spec):
    """``pipeline.default_params()`` with the spec's [defaults] applied (unbatched)."""
    return apply_overrides(pipeline.default_params(), spec.defaults)


def point_table(spec: Spec):
    """{path: (n_runs,) SI values or names} for every axis, in C order of spec.shape, and under
    "__perturb__" {path: (n_runs,) draws}. The draws are seeded (spec.seed, one stream per perturbed path in
    the file's order) and drawn once per point of the non-paired axes and member, then shared across the
    paired axes: every compensator variant meets the same pushes."""
    rng = np.random.default_rng(spec.seed)
    cols = {}
    if spec.mode == "random":
        for a in spec.axes:
            lo, hi = a.si
            cols[a.path] = np.repeat(rng.uniform(lo, hi, spec.samples), spec.ensemble_n)
    else:
        grids = np.meshgrid(*[np.arange(len(a.values)) for a in spec.axes], np.arange(spec.ensemble_n),
                            indexing="ij")
        for a, g in zip(spec.axes, grids):
            flat = g.ravel()
            cols[a.path] = (np.asarray(a.values, object)[flat] if a.si is None else a.si[flat])
    draw_shape = (tuple(1 if a.path in spec.paired else len(a.values) for a in spec.axes) + (spec.ensemble_n,)
                  if spec.mode == "grid" else spec.shape)
    for p, (kind, arg) in spec.perturb.items():
        noise = rng.normal(0.0, arg, draw_shape) if kind == "normal" else rng.uniform(arg[0], arg[1], draw_shape)
        cols.setdefault("__perturb__", {})[p] = np.broadcast_to(noise, spec.shape).ravel()
    return cols


def build_params(spec: Spec, cols, sl):
    """Batched ``Params`` for runs ``sl`` (a slice) of the table, in the spec's dtype."""
    dtype = jnp.float64 if spec.dtype == "float64" else jnp.float32
    base = resolved_defaults(spec)
    idx = np.arange(spec.n_runs)[sl]
    n = len(idx)
    batched = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(jnp.asarray(x, dtype), (n,) + jnp.shape(x)),
                                     base)
    perturb = cols.get("__perturb__", {})
    gp = base.gait
    for p, col in cols.items():
        if p == "__perturb__":
            continue
        v = col[idx]
        if p == "comp.variant":
            for field in VARIANTS["none"]:
                batched = set_path(batched, f"comp.{field}", np.array([VARIANTS[x][field] for x in v]))
        elif p == "push.phase":
            ph = v.astype(float) + perturb.get("push.phase", np.zeros(spec.n_runs))[idx]
            batched = set_path(batched, "push.start", phase_start(gp, spec.cycle_step, ph))
        else:
            batched = set_path(batched, p, v.astype(float) + perturb.get(p, np.zeros(spec.n_runs))[idx])
    for p, noise in perturb.items():
        if p == "push.phase" and p not in cols:  # phase jitter without a phase axis: shift the start
            batched = set_path(batched, "push.start",
                               np.asarray(get_path(batched, "push.start", 1)) + 2.0 * float(gp.T) * noise[idx])
        elif p not in cols:
            batched = set_path(batched, p, np.asarray(get_path(batched, p, 1)) + noise[idx])
    return pipeline.canonical(batched, dtype)


