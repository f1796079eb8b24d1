"""The sweep file (TOML; see ``sweeps/default.toml`` and ``sweeps/README.md``): parsing and validation
(``load_spec``), the point table of every run (``point_table``) and the batched parameters of a slice of runs
(``build_params``).

Spec::

    [sweep]     name, description, dtype ("float32"|"float64"), seed, chunk_size, dt [s], duration [s],
                cycle_step (the step at which push.phase 0 starts), mode ("grid" | "random"), samples (random),
                warm_start [s] (0: every run from standing)
    [defaults]  "dotted.path" = value        parameter overrides for every run
    [[axis]]    name = "dotted.path", and one of: values = [...], linspace = [start, stop, num],
                range = [lo, hi] (random mode only)
    [ensemble]  n = repeats of every point; [ensemble.perturb] "dotted.path" = {normal = sigma} or
                {uniform = [lo, hi]} (added to the point's value, seeded)

Paths and units: ``jaxbiped.study.paths``; every check: ``jaxbiped.study.validate``.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxbiped import pipeline
from jaxbiped.errors import SpecError
from jaxbiped.params import VARIANTS
from jaxbiped.study import validate
from jaxbiped.study.paths import (DERIVED, apply_overrides, check_path, get_path, parse_overrides, read_toml,
                                  set_path, split_unit, value_to_si)
from jaxbiped.study.validate import number, validate_values

SECTIONS = ("sweep", "defaults", "axis", "ensemble")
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
    perturb: dict
    text: str  # the file's text (metadata)
    warm_start: float = 0.0  # [s] lead before each push of the warm start (0 = every run from standing)

    @property
    def shape(self):
        if self.mode == "random":
            return (self.samples, self.ensemble_n)
        return tuple(len(a.values) for a in self.axes) + (self.ensemble_n,)

    @property
    def n_runs(self):
        return int(np.prod(self.shape))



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
    n_ens, perturb = _ensemble(d.get("ensemble", {}), params)
    spec = Spec(sw["name"], sw["description"], sw["dtype"], sw["seed"], sw["chunk_size"], sw["dt"], sw["duration"],
                sw["cycle_step"], sw["mode"], sw["samples"], defaults, axes, n_ens, perturb, text, sw["warm_start"])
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


def _ensemble(ens, params):
    """(members per point, {path: (kind, arg)} of seeded perturbations) from the [ensemble] table."""
    if not isinstance(ens, dict):
        raise SpecError("ensemble must be a table ([ensemble])")
    n_ens = int(number("ensemble.n", ens.get("n", 1), positive=True, integer=True))
    perturb = {}
    for k, v in ens.get("perturb", {}).items():
        p, scale = split_unit(k)
        check_path(params, p)
        if p in DERIVED and p != "push.phase":
            raise SpecError(f"ensemble.perturb.{k}: {p} cannot be perturbed")
        if not isinstance(v, dict) or len(v) != 1 or next(iter(v)) not in ("normal", "uniform"):
            raise SpecError(f"ensemble.perturb.{k} must be {{normal = sigma}} or {{uniform = [lo, hi]}}, got {v!r}")
        kind, arg = next(iter(v.items()))
        if kind == "normal":
            arg = number(f"ensemble.perturb.{k}.normal", arg) * scale
            if arg < 0:
                raise SpecError(f"ensemble.perturb.{k}.normal must be >= 0, got {arg!r}")
        else:
            if not (isinstance(arg, list) and len(arg) == 2):
                raise SpecError(f"ensemble.perturb.{k}.uniform must be [lo, hi], got {arg!r}")
            arg = [number(f"ensemble.perturb.{k}.uniform", x) * scale for x in arg]
            if not arg[1] >= arg[0]:
                raise SpecError(f"ensemble.perturb.{k}.uniform is reversed: {arg!r}")
        perturb[p] = (kind, arg)
    return n_ens, perturb


def resolved_defaults(spec: Spec):
    """``pipeline.default_params()`` with the spec's [defaults] applied (unbatched)."""
    return apply_overrides(pipeline.default_params(), spec.defaults)


def point_table(spec: Spec):
    """{path: (n_runs,) SI values or names} for every axis and perturbed path, in C order of spec.shape."""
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
    n = spec.n_runs
    for p, (kind, arg) in spec.perturb.items():
        noise = rng.normal(0.0, arg, n) if kind == "normal" else rng.uniform(arg[0], arg[1], n)
        cols.setdefault("__perturb__", {})[p] = noise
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
            kind = np.array([VARIANTS[x][0] for x in v])
            order = np.array([VARIANTS[x][1] for x in v])
            batched = set_path(batched, "comp.kind", kind)
            batched = set_path(batched, "comp.order", order)
        elif p == "push.phase":
            ph = v.astype(float) + perturb.get("push.phase", np.zeros(spec.n_runs))[idx]
            t0 = float(gp.t_hold + gp.t_start) + spec.cycle_step * float(gp.T)
            batched = set_path(batched, "push.start", t0 + 2.0 * float(gp.T) * ph)
        else:
            batched = set_path(batched, p, v.astype(float) + perturb.get(p, np.zeros(spec.n_runs))[idx])
    for p, noise in perturb.items():
        if p == "push.phase" and p not in cols:  # phase jitter without a phase axis: shift the start
            batched = set_path(batched, "push.start",
                               np.asarray(get_path(batched, "push.start", 1)) + 2.0 * float(gp.T) * noise[idx])
        elif p not in cols:
            batched = set_path(batched, p, np.asarray(get_path(batched, p, 1)) + noise[idx])
    return pipeline.canonical(batched, dtype)


