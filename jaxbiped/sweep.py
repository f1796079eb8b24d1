"""Declarative robustness sweeps: TOML spec -> batched parameters -> chunked, vmapped closed-loop walks ->
labeled, resumable results (Zarr, opened as an xarray Dataset in one line).

Spec (see ``sweeps/default.toml``)::

    [sweep]     name, description, dtype ("float32"|"float64"), seed, chunk_size, dt [s], duration [s],
                cycle_step (the step at which push.phase 0 starts), mode ("grid" | "random"), samples (random)
    [defaults]  "dotted.path" = value        parameter overrides for every run
    [[axis]]    name = "dotted.path", and one of: values = [...], linspace = [start, stop, num],
                range = [lo, hi] (random mode only)
    [ensemble]  n = repeats of every point; [ensemble.perturb] "dotted.path" = {normal = sigma} or
                {uniform = [lo, hi]} (added to the point's value, seeded)

A path names any traced leaf of ``pipeline.Params`` (``push.force``, ``comp.d0``, ``imp.K0[1]``,
``robot.m_base``, ``ground.mu``, ...), with an optional unit suffix (``push.duration_ms``, ``comp.d0_cm``,
``push.angle_deg``). Derived paths: ``push.phase`` (gait phase in [0, 1) of the cycle starting at step
``cycle_step``, sets ``push.start``), ``comp.variant`` ("none", "cubic", "quintic", "ref9": kind and order
at once), and ``comp.kind`` / ``comp.order`` accept names ("paper", "quintic", ...).

Results: a Zarr store. While running, per-run metrics are written to flat arrays (group ``runs``), one Zarr
chunk per sweep chunk, each followed by its ``done`` flag, so a killed process loses at most the chunk in
flight and ``--resume`` continues. At the end the labeled N-D dataset (dims = axes + ``member``, coordinates
= axis values, attrs = metadata) is written at the store's root: ``xarray.open_zarr(path)``.
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import math
import os
import re
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

METRICS = ("fell", "diverged", "t_fall", "min_margin_m", "zmp_max_forward_m", "base_rise_max_m",
           "zdd_desired_max_jump")
UNITS = {"ms": 1e-3, "mm": 1e-3, "cm": 1e-2, "deg": math.pi / 180.0}
VARIANTS = {"none": (0.0, 5.0), "cubic": (1.0, 3.0), "quintic": (1.0, 5.0), "ref9": (2.0, 3.0)}
ORDER_NAMES = {"cubic": 3.0, "quintic": 5.0}
DERIVED = ("push.phase", "comp.variant")


class SpecError(ValueError):
    """A bad sweep file: the message names the field, the value and what is allowed (one line)."""


# --------------------------------------------------------------------------------------------- paths
_PATH = re.compile(r"^([a-z_][a-z0-9_]*(?:\.[a-zA-Z_][a-zA-Z0-9_]*)*)(?:\[(\d+)\])?$")


def split_unit(name):
    """'push.duration_ms' -> ('push.duration', 1e-3); names without a unit suffix -> (name, 1.0)."""
    base, _, suf = name.rpartition("_")
    if base and suf in UNITS:
        return base, UNITS[suf]
    return name, 1.0


def _resolve(params, path, batch_dims=0):
    """(attribute chain, index or None, leaf shape) for a dotted path; SpecError if unknown. batch_dims:
    leading batch axes of the leaves (ignored for the shape checks)."""
    m = _PATH.match(path)
    if not m:
        raise SpecError(f"parameter path {path!r} is malformed (expected e.g. 'push.force' or 'imp.K0[1]')")
    parts, idx = m.group(1).split("."), m.group(2)
    obj = params
    for i, p in enumerate(parts):
        if not dataclasses.is_dataclass(obj) or p not in {f.name for f in dataclasses.fields(obj)}:
            where = ".".join(parts[:i]) or "Params"
            allowed = ", ".join(f.name for f in dataclasses.fields(obj)) if dataclasses.is_dataclass(obj) else "-"
            raise SpecError(f"unknown parameter path {path!r}: {where} has no field {p!r} (fields: {allowed})")
        obj = getattr(obj, p)
    if dataclasses.is_dataclass(obj):
        raise SpecError(f"parameter path {path!r} names a group, not a value")
    leaf = np.empty(np.shape(obj)[batch_dims:])
    if idx is not None:
        if leaf.ndim != 1 or int(idx) >= leaf.shape[0]:
            raise SpecError(f"parameter path {path!r}: index {idx} out of range for shape {leaf.shape}")
        return parts, int(idx), leaf.shape
    if leaf.ndim != 0:
        raise SpecError(f"parameter path {path!r} has shape {leaf.shape}: index it, e.g. '{path}[0]'")
    return parts, None, leaf.shape


def check_path(params, path):
    if path in DERIVED:
        return
    _resolve(params, path)


def set_path(params, path, value):
    """Return params with the leaf at ``path`` replaced by ``value`` (array; a batch axis is allowed in
    front). For indexed paths the other entries keep their (broadcast) values."""
    import jax.numpy as jnp

    parts, idx, _ = _resolve(params, path, batch_dims=np.ndim(value))

    def rec(obj, i):
        if i == len(parts):
            if idx is None:
                return jnp.asarray(value, obj.dtype)
            v = jnp.asarray(value, obj.dtype)
            base = jnp.broadcast_to(obj, v.shape + obj.shape[-1:]) if v.ndim else obj
            return base.at[..., idx].set(v)
        return dataclasses.replace(obj, **{parts[i]: rec(getattr(obj, parts[i]), i + 1)})

    return rec(params, 0)


def get_path(params, path, batch_dims=0):
    parts, idx, _ = _resolve(params, path, batch_dims)
    obj = params
    for p in parts:
        obj = getattr(obj, p)
    return obj if idx is None else obj[..., idx]


# --------------------------------------------------------------------------------------------- parameter files
def parse_overrides(table, params, where="params"):
    """{dotted path (unit suffix allowed): value} -> {path: SI value}, validated against ``params``."""
    out = {}
    for k, v in table.items():
        p, scale = split_unit(k)
        if p in DERIVED:
            raise SpecError(f"{where}.{k}: {p} is an axis-only name; set it as an [[axis]]")
        check_path(params, p)
        out[p] = _value_to_si(p, v, scale, f"{where}.{k}")
    validate_values(out, where)
    return out


def load_params_file(path):
    """A parameter file (TOML): a [params] table of dotted paths, e.g. written by ``jaxbiped tune``::

        [params]
        "comp.d0" = 0.035
        "comp.amax" = 1.4

    Returns {path: SI value}; SpecError (one line) if the file is missing, malformed or names unknown paths."""
    from jaxbiped import pipeline

    d, _ = read_toml(path, "parameter file")
    extra = [k for k in d if k not in ("params", "meta")]
    if extra or "params" not in d:
        raise SpecError(f"parameter file {str(path)!r} needs one [params] table (and optionally [meta]), got "
                        f"{', '.join(d) or 'nothing'}")
    return parse_overrides(d["params"], pipeline.default_params(), "params")


def write_params_file(path, values, meta=None):
    """Write {path: value} as a parameter file that ``load_params_file`` (and --params) accepts."""
    lines = []
    if meta:
        lines.append("[meta]")
        # TOML values: numbers and strings as themselves, anything else (dicts, lists) as a JSON string
        lines += [f"{k} = {json.dumps(v if isinstance(v, (int, float, str)) and not isinstance(v, bool) else json.dumps(v))}"
                  for k, v in meta.items()]
        lines.append("")
    lines.append("[params]")
    lines += [f'"{k}" = {float(v)!r}' for k, v in values.items()]
    Path(path).write_text("\n".join(lines) + "\n")


def apply_overrides(params, overrides):
    """Params with every {path: value} of ``overrides`` set."""
    for p, v in overrides.items():
        params = set_path(params, p, v)
    return params


# physical ranges checked before anything is compiled: (low, high, low inclusive) per path prefix/field
_POSITIVE = ("robot.m_base", "robot.I_base", "robot.m_seg", "robot.I_seg", "robot.l_thigh", "robot.l_shank",
             "robot.ankle_height", "robot.sole_length", "robot.gravity", "robot.torque_limit", "ground.k_n",
             "ground.k_t", "ground.p", "gait.S", "gait.T", "gait.Ts", "gait.Hz", "gait.M", "gait.g",
             "push.duration", "push.ramp", "comp.ds", "comp.t_return", "comp.h_max", "comp.d_boundary",
             "comp.a_cancel_max", "imp.M0", "imp.Mu")
_NONNEG = ("ground.c_n", "ground.c_t", "ground.mu", "push.force", "comp.d0", "comp.amax", "comp.f_min",
           "comp.t_enable", "gait.m", "gait.hf", "imp.B0", "imp.K0", "imp.Bu", "imp.Ku", "walk_steps",
           "robot.joint_damping")


def validate_values(values, where="params"):
    """One-line SpecError for a value outside its physical range (masses, lengths, stiffness, durations > 0,
    damping, friction >= 0, compensator codes in their sets)."""
    for p, v in values.items():
        if isinstance(v, str):
            continue
        base = p.split("[")[0]
        arr = np.atleast_1d(np.asarray(v, float))
        if not np.all(np.isfinite(arr)):
            raise SpecError(f"{where}: {p} must be finite, got {v!r}")
        if base in _POSITIVE and not np.all(arr > 0):
            raise SpecError(f"{where}: {p} must be > 0, got {v!r}")
        if base in _NONNEG and not np.all(arr >= 0):
            raise SpecError(f"{where}: {p} must be >= 0, got {v!r}")
        if base == "comp.kind" and not np.all(np.isin(arr, (0.0, 1.0, 2.0))):
            raise SpecError(f"{where}: comp.kind must be 0 (none), 1 (paper) or 2 (ref9), got {v!r}")
        if base == "comp.trigger" and not np.all(np.isin(arr, (0.0, 1.0, 2.0))):
            raise SpecError(f"{where}: comp.trigger must be 0 (zmp), 1 (height) or 2 (either), got {v!r}")
        if base == "walk_steps" and not np.all(arr == np.round(arr)):
            raise SpecError(f"{where}: walk_steps must be a whole number, got {v!r}")


# --------------------------------------------------------------------------------------------- spec
@dataclasses.dataclass
class Axis:
    name: str  # as written (with unit suffix)
    path: str  # without suffix
    values: list  # as written (numbers or strings), for coordinates
    si: np.ndarray | None  # numeric SI values (None for string axes)


@dataclasses.dataclass
class Spec:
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


def _num(field, v, positive=False, integer=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise SpecError(f"{field} must be a number, got {v!r}")
    if not math.isfinite(v):
        raise SpecError(f"{field} must be finite, got {v!r}")
    if positive and not v > 0:
        raise SpecError(f"{field} must be > 0, got {v!r}")
    if integer and int(v) != v:
        raise SpecError(f"{field} must be a whole number, got {v!r}")
    return v


def _value_to_si(path, v, scale, field):
    if path == "comp.variant":
        if v not in VARIANTS:
            raise SpecError(f"{field}: unknown compensator variant {v!r} (allowed: {', '.join(VARIANTS)})")
        return v
    if path == "comp.kind" and isinstance(v, str):
        from jaxbiped.compensator import KINDS

        if v not in KINDS:
            raise SpecError(f"{field}: unknown compensator kind {v!r} (allowed: {', '.join(KINDS)})")
        return KINDS[v]
    if path == "comp.order":
        v = ORDER_NAMES.get(v, v) if isinstance(v, str) else v
        if v not in (3, 5, 3.0, 5.0):
            raise SpecError(f"{field}: polynomial order must be 3, 5, 'cubic' or 'quintic', got {v!r}")
        return float(v)
    if path == "comp.trigger" and isinstance(v, str):
        from jaxbiped.compensator import TRIGGERS

        if v not in TRIGGERS:
            raise SpecError(f"{field}: unknown trigger {v!r} (allowed: {', '.join(TRIGGERS)})")
        return TRIGGERS[v]
    return _num(field, v) * scale


def read_toml(path, what="sweep file"):
    """(parsed dict, text) of a TOML file; SpecError (one line) if it is missing or malformed."""
    path = Path(path)
    if not path.is_file():
        raise SpecError(f"{what} {str(path)!r} does not exist")
    text = path.read_text()
    try:
        return tomllib.loads(text), text
    except tomllib.TOMLDecodeError as e:
        raise SpecError(f"{what} {str(path)!r} is not valid TOML: {e}")


def load_spec(path) -> Spec:
    """Parse and validate a sweep file. Raises SpecError (one line) on any problem."""
    from jaxbiped import pipeline

    d, text = read_toml(path, "sweep file")
    return parse_spec(d, text, pipeline.default_params())


def parse_spec(d, text, params) -> Spec:
    known = {"sweep", "defaults", "axis", "ensemble"}
    for k in d:
        if k not in known:
            raise SpecError(f"unknown section [{k}] (allowed: {', '.join(sorted(known))})")
    sw = d.get("sweep", {})
    allowed = {"name", "description", "dtype", "seed", "chunk_size", "dt", "duration", "cycle_step", "mode",
               "samples", "warm_start"}
    for k in sw:
        if k not in allowed:
            raise SpecError(f"unknown field sweep.{k} (allowed: {', '.join(sorted(allowed))})")
    dtype = sw.get("dtype", "float32")
    if dtype not in ("float32", "float64"):
        raise SpecError(f"sweep.dtype must be 'float32' or 'float64', got {dtype!r}")
    seed = int(_num("sweep.seed", sw.get("seed", 0), integer=True))
    chunk = int(_num("sweep.chunk_size", sw.get("chunk_size", 256), positive=True, integer=True))
    dt = _num("sweep.dt", sw.get("dt", 1e-3), positive=True)
    duration = _num("sweep.duration", sw.get("duration", 6.4), positive=True)
    cycle_step = _num("sweep.cycle_step", sw.get("cycle_step", 2), integer=True)
    mode = sw.get("mode", "grid")
    if mode not in ("grid", "random"):
        raise SpecError(f"sweep.mode must be 'grid' or 'random', got {mode!r}")
    samples = int(_num("sweep.samples", sw.get("samples", 1), positive=True, integer=True))
    warm_start = float(_num("sweep.warm_start", sw.get("warm_start", 0.0)))
    if warm_start < 0:
        raise SpecError(f"sweep.warm_start must be >= 0 (0 = off), got {warm_start!r}")

    defaults = parse_overrides(d.get("defaults", {}), params, "defaults")
    axes = []
    raw_axes = d.get("axis", [])
    if not isinstance(raw_axes, list):
        raise SpecError("axis must be an array of tables ([[axis]])")
    seen = set()
    for i, a in enumerate(raw_axes):
        field = f"axis[{i}]"
        if "name" not in a:
            raise SpecError(f"{field}.name is missing")
        p, scale = split_unit(a["name"])
        check_path(params, p)
        if p in seen:
            raise SpecError(f"{field}.name {a['name']!r} appears twice")
        seen.add(p)
        forms = [k for k in ("values", "linspace", "range") if k in a]
        if len(forms) != 1:
            raise SpecError(f"{field} ({a['name']}) needs exactly one of values, linspace, range; got {forms}")
        if "values" in a:
            vals = a["values"]
            if not isinstance(vals, list) or not vals:
                raise SpecError(f"{field}.values must be a non-empty list, got {vals!r}")
        elif "linspace" in a:
            ls = a["linspace"]
            if not (isinstance(ls, list) and len(ls) == 3):
                raise SpecError(f"{field}.linspace must be [start, stop, num], got {ls!r}")
            lo, hi = _num(f"{field}.linspace[0]", ls[0]), _num(f"{field}.linspace[1]", ls[1])
            n = int(_num(f"{field}.linspace[2]", ls[2], positive=True, integer=True))
            if n > 1 and not hi > lo:
                raise SpecError(f"{field}.linspace is empty or reversed: stop {hi!r} must be > start {lo!r}")
            vals = np.linspace(lo, hi, n).tolist()
        else:
            if mode != "random":
                raise SpecError(f"{field}.range needs sweep.mode = 'random'")
            r = a["range"]
            if not (isinstance(r, list) and len(r) == 2):
                raise SpecError(f"{field}.range must be [lo, hi], got {r!r}")
            lo, hi = _num(f"{field}.range[0]", r[0]), _num(f"{field}.range[1]", r[1])
            if not hi > lo:
                raise SpecError(f"{field}.range is empty or reversed: hi {hi!r} must be > lo {lo!r}")
            vals = [lo, hi]
        si = [_value_to_si(p, v, scale, f"{field}.values") for v in vals]
        numeric = p != "comp.variant"
        if numeric and p not in DERIVED:
            validate_values({p: si}, f"{field} ({a['name']})")
        if p == "push.phase" and any(not 0.0 <= v < 1.0 for v in si):
            raise SpecError(f"{field}: push.phase values must lie in [0, 1), got {vals}")
        axes.append(Axis(a["name"], p, vals, np.asarray(si, float) if numeric else None))
    if mode == "random" and any("range" not in a for a in raw_axes):
        raise SpecError("sweep.mode = 'random' needs a range = [lo, hi] on every axis")
    ens = d.get("ensemble", {})
    n_ens = int(_num("ensemble.n", ens.get("n", 1), positive=True, integer=True))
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
            arg = _num(f"ensemble.perturb.{k}.normal", arg) * scale
            if arg < 0:
                raise SpecError(f"ensemble.perturb.{k}.normal must be >= 0, got {arg!r}")
        else:
            if not (isinstance(arg, list) and len(arg) == 2):
                raise SpecError(f"ensemble.perturb.{k}.uniform must be [lo, hi], got {arg!r}")
            arg = [_num(f"ensemble.perturb.{k}.uniform", x) * scale for x in arg]
            if not arg[1] >= arg[0]:
                raise SpecError(f"ensemble.perturb.{k}.uniform is reversed: {arg!r}")
        perturb[p] = (kind, arg)
    spec = Spec(sw.get("name", "sweep"), sw.get("description", ""), dtype, seed, chunk, dt, duration,
                float(cycle_step), mode, samples, defaults, axes, n_ens, perturb, text, warm_start)
    if warm_start > 0:
        varying = [a.path for a in axes] + list(perturb)
        bad = [p for p in varying if not (p.startswith("push.") or p.startswith("comp."))]
        if bad:
            raise SpecError(f"sweep.warm_start needs every axis and perturbation to be a push.* or comp.* parameter "
                            f"(the walk before the push must be the same for every run); {bad[0]!r} is not")
    spec.chunk_size = min(chunk, spec.n_runs)  # a small sweep is one chunk, not one padded to chunk_size
    n_steps = int(round(duration / dt))
    if n_steps < 1:
        raise SpecError(f"sweep.duration {duration!r} is shorter than one time step {dt!r}")
    return spec


# --------------------------------------------------------------------------------------------- points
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
    import jax
    import jax.numpy as jnp

    from jaxbiped import pipeline

    dtype = jnp.float64 if spec.dtype == "float64" else jnp.float32
    base = pipeline.default_params()
    for p, v in spec.defaults.items():
        base = set_path(base, p, v)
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


def validate_physics(spec: Spec, cols):
    """Checks that need the resolved parameters (before anything is compiled)."""
    from jaxbiped import pipeline

    p = pipeline.default_params()
    for k, v in spec.defaults.items():
        p = set_path(p, k, v)
    gp = p.gait
    t_walk_end = float(gp.t_hold + gp.t_start + p.walk_steps * gp.T)
    if "push.phase" in cols:
        t0 = float(gp.t_hold + gp.t_start) + spec.cycle_step * float(gp.T)
        latest = t0 + 2.0 * float(gp.T) * float(np.max(cols["push.phase"]))
    elif "push.start" in cols:
        latest = float(np.max(cols["push.start"]))
    else:
        latest = float(p.push.start)
    if latest >= t_walk_end:
        raise SpecError(f"push.start: a push starts at {latest:.3f} s, after the walk ends at {t_walk_end:.3f} s "
                        f"(walk_steps = {float(p.walk_steps):g}); raise walk_steps or move the push")
    if latest >= spec.duration and not spec.warm_start:
        raise SpecError(f"sweep.duration {spec.duration:g} s ends before the latest push starts ({latest:.3f} s)")


# --------------------------------------------------------------------------------------------- runner
# Runs per block of the evaluator's batch (per device): a device's share of a chunk is run as a sequence of
# blocks of at most this many runs, each block's whole rollout at once, so that the step's ~250 intermediate
# arrays stay in cache. Measured, batch 4096 float32 on 2 devices: unblocked (2048 per device) 1.59 M
# env-steps/s, blocks of 1024 1.68 M, of 512 1.74 M; batch 1024 unblocked (512 per device) 1.74 M.
BLOCK = 512
# Rows per block are rounded up to a multiple of this where that pads by at most 1/8: XLA's CPU loops then
# have no remainder, and each of the step's ~270 kernels compiles to a vector loop alone, without the
# vectorized epilogue and scalar remainder loops LLVM emits for an odd trip count. Measured on the default
# map's program (2 devices, 510 -> 512 rows each): XLA compile 5.84 -> ~5.0 s, run the same.
ALIGN = 32


def block_shape(n, block=BLOCK, align=ALIGN):
    """(number of blocks, rows per block) in which ``block_map`` runs a batch of n runs: the fewest blocks
    of at most ``block`` rows, of equal size, rounded up to a multiple of ``align`` rows where that pads by
    at most n / 8 and stays within ``block``."""
    nb = -(-n // block)
    bs = -(-n // nb)
    aligned = -(-bs // align) * align
    if aligned <= block and 8 * (nb * aligned - n) <= n:
        bs = aligned
    return nb, bs


def block_map(fn, block=BLOCK, align=ALIGN, batched=False):
    """A function of batched arguments (leading axis n, any n) that runs ``fn`` (per run) vmapped over blocks
    of at most ``block`` runs, one block after the other (``lax.map``); n is padded to a whole number of
    equal blocks (of rows a multiple of ``align`` where cheap: ``block_shape``) by repeating the last run,
    and the padding is dropped from the result. batched: ``fn`` already takes and returns a leading batch
    axis (it is not vmapped here)."""
    import jax
    import jax.numpy as jnp

    vfn = fn if batched else jax.vmap(fn)

    def run(*args):
        n = jax.tree_util.tree_leaves(args)[0].shape[0]
        nb, bs = block_shape(n, block, align)
        if nb * bs == n and nb == 1:
            return vfn(*args)

        def pad(x):
            return jnp.concatenate([x, jnp.repeat(x[-1:], nb * bs - n, axis=0)], 0) if nb * bs > n else x

        if nb == 1:
            return jax.tree_util.tree_map(lambda y: y[:n], vfn(*jax.tree_util.tree_map(pad, args)))
        out = jax.lax.map(lambda a: vfn(*a),
                          jax.tree_util.tree_map(lambda x: pad(x).reshape((nb, bs) + x.shape[1:]), args))
        return jax.tree_util.tree_map(lambda y: y.reshape((nb * bs,) + y.shape[2:])[:n], out)

    return run


def _block_rows(n_dev):
    # Blocks only with one device per core: a single device spreads every kernel over all cores, and blocks of
    # 512 make those kernels too small (measured, batch 4096 float32 on one device: 1.10 M unblocked, 0.94 M
    # in blocks).
    return BLOCK if n_dev > 1 else 1 << 62


def padded_batch(n, n_dev):
    """The batch a chunk of n runs is padded to before the evaluator of ``n_dev`` devices runs it: a whole
    number of equal per-device shares, each a whole number of aligned blocks (``block_shape``), so that the
    program itself pads nothing (padding inside it cost ~0.2 s of compile)."""
    nb, bs = block_shape(-(-n // n_dev), _block_rows(n_dev))
    return n_dev * nb * bs


def _evaluator(cfg, n_dev, warm=False):
    import jax

    from jaxbiped import metrics, pipeline

    block = _block_rows(n_dev)
    # The step runs batch-last (metrics.evaluate_batch: traced on per-run vectors, not through vmap).
    if warm:  # (params, start states) -> metrics
        fn = block_map(lambda p, s: metrics.evaluate_batch(cfg, p, s), block, batched=True)
    else:
        fn = block_map(lambda p: metrics.evaluate_batch(cfg, p, jax.vmap(
            lambda q: pipeline.initial_state(cfg, q, pipeline.walk_initial_pose(q)))(p)), block, batched=True)
    if n_dev <= 1:
        return pipeline.jit(fn)
    from jax.sharding import Mesh, PartitionSpec as P

    # one shard of the batch per device (this process's devices only); each device runs its shard in blocks
    mesh = Mesh(np.array(jax.local_devices()[:n_dev]), ("batch",))
    return Pieces(pipeline.jit(jax.shard_map(fn, mesh=mesh, in_specs=P("batch"), out_specs=P("batch"),
                                             check_vma=False)), n_dev, block)


class Pieces:
    """A jitted batch function run as consecutive calls of one compiled program for a single block per
    device, where a batch would need several (n_dev x nb x bs rows, ``block_shape``): the program is then the
    same for every batch size, and it compiles without ``block_map``'s loop over blocks, whose per-block
    copies of the ~160 parameter and state leaves (the inner scan's operands) were ~80 more kernels and
    +0.5 s of compile (measured at batch 4096: 5.1 -> 4.6 s; the run 3 % slower at 300 steps per call, from
    the host-side slicing and the extra calls). Batches that do not split evenly fall back to the loop inside
    one program. ``lower(*args).compile()`` and calling work as on a ``jax.jit`` function (a call compiles
    once per input shapes); the compiled object also answers ``as_text`` and ``cost_analysis`` (of one piece)."""

    def __init__(self, jitted, n_dev, block):
        self.jitted, self.n_dev, self.block = jitted, n_dev, block
        self._compiled = {}

    def _piece(self, args):
        import jax

        n = jax.tree_util.tree_leaves(args)[0].shape[0]
        if n % self.n_dev:
            return None, 1
        nb, bs = block_shape(n // self.n_dev, self.block)
        piece = self.n_dev * bs
        return (piece, nb) if nb > 1 and nb * piece == n else (None, 1)

    def lower(self, *args):
        import jax

        piece, nb = self._piece(args)
        if piece is None:
            return self.jitted.lower(*args)
        one = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct((piece,) + x.shape[1:], x.dtype), args)
        return _PiecesLowered(self.jitted.lower(*one), piece, nb)

    def __call__(self, *args):
        import jax

        piece, _ = self._piece(args)
        if piece is None:
            return self.jitted(*args)  # jax.jit's own cache
        key = jax.tree_util.tree_structure(args), tuple((x.shape, x.dtype) for x in jax.tree_util.tree_leaves(args))
        if key not in self._compiled:
            self._compiled[key] = self.lower(*args).compile()
        return self._compiled[key](*args)


class _PiecesLowered:
    def __init__(self, lowered, piece, nb):
        self.lowered, self.piece, self.nb = lowered, piece, nb

    def compile(self):
        return _PiecesCompiled(self.lowered.compile(), self.piece, self.nb)


class _PiecesCompiled:
    def __init__(self, compiled, piece, nb):
        self.compiled, self.piece, self.nb = compiled, piece, nb

    def __call__(self, *args):
        import jax
        import jax.numpy as jnp

        p = self.piece
        args = jax.tree_util.tree_map(np.asarray, args)  # host views: slicing them is free (CPU arrays share memory)
        outs = [self.compiled(*jax.tree_util.tree_map(lambda x: x[k * p:(k + 1) * p], args)) for k in range(self.nb)]
        return jax.tree_util.tree_map(lambda *ys: jnp.concatenate(ys), *outs)

    def __getattr__(self, name):  # as_text, cost_analysis, ...: those of the one piece's program
        return getattr(self.compiled, name)


_EVAL_CACHE = {}


def evaluator(cfg, n_dev=1, warm=False):
    """The jitted, vmapped (and, with n_dev > 1, batch-sharded) per-run metrics function; cached per
    (Config, device count, warm start), so a sweep of any size compiles once per static configuration."""
    key = (cfg, n_dev, warm)
    if key not in _EVAL_CACHE:
        _EVAL_CACHE[key] = _evaluator(cfg, n_dev, warm)
    return _EVAL_CACHE[key]


def _compile_evaluator(fn, spec, cols, pad_to, cfg, warm):
    """(compiled evaluator for one padded chunk, seconds it took). Only shapes are needed: the start states'
    shapes come from ``initial_state``, so this can run before the warm-start walk exists."""
    import jax

    from jaxbiped import pipeline

    t0 = time.time()
    params = _pad(build_params(spec, cols, slice(0, min(spec.chunk_size, spec.n_runs))), pad_to)
    args = (params,)
    if warm:
        states = jax.eval_shape(jax.vmap(lambda p: pipeline.initial_state(cfg, p, pipeline.walk_initial_pose(p))),
                                params)
        args = (params, states)
    return fn.lower(*args).compile(), time.time() - t0


def nominal_prefix(spec: Spec, n_steps):
    """The walk without push and compensator, from standing: (states, d_max) with states a State whose leaves
    have a leading axis of n_steps (the state at t = i dt, before step i) and d_max the largest |d| of the
    support foot's ZMP in the compensator's single-support gate (the compensator of any run stays idle before
    its push iff its dead zone is wider than this)."""
    import jax
    import jax.numpy as jnp

    from jaxbiped import pipeline

    dtype = jnp.float64 if spec.dtype == "float64" else jnp.float32
    base = apply_overrides(pipeline.default_params(), spec.defaults)
    base = set_path(set_path(base, "push.force", 0.0), "comp.kind", 0.0)
    base = pipeline.canonical(base, dtype)
    cfg = pipeline.Config(dt=spec.dt, n_steps=max(int(n_steps), 1), record_every=1)

    @pipeline.jit
    def run(p):
        s0 = pipeline.initial_state(cfg, p, pipeline.walk_initial_pose(p))

        def body(s, _):
            s_new, out = pipeline.step(cfg, p, s)
            return s_new, (s, jnp.where(out.cmd.ss > 0.5, jnp.abs(out.cmd.d), 0.0))

        _, (states, d) = jax.lax.scan(body, s0, None, length=cfg.n_steps)
        return states, jnp.max(d)

    states, d_max = run(base)
    return jax.tree_util.tree_map(np.asarray, states), float(d_max)


def _warm_states(spec, params, states):
    """Start states (batched) of the runs in ``params``: the nominal walk's state warm_start before each push."""
    import jax
    import jax.numpy as jnp

    idx = np.rint((np.asarray(params.push.start, float) - spec.warm_start) / spec.dt).astype(int)
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a[idx]), states)


def _pad(tree, n):
    """Pad the batch axis to n by repeating the last run (one compile for a ragged last chunk)."""
    import jax
    import jax.numpy as jnp

    def f(x):
        k = x.shape[0]
        return x if k == n else jnp.concatenate([x, jnp.repeat(x[-1:], n - k, axis=0)], 0)

    return jax.tree_util.tree_map(f, tree)


class Store:
    """The Zarr result store (see module docstring). Opened exclusively with a lock file."""

    def __init__(self, path, spec: Spec, resume: bool):
        import zarr

        self.path = Path(path)
        self.spec = spec
        self.lock = self.path.with_name(self.path.name + ".lock")
        meta = self._meta()
        if self.path.exists():
            if not resume:
                raise SpecError(f"output {str(self.path)!r} exists; pass --resume to continue it or choose another path")
            try:
                g = zarr.open_group(str(self.path), mode="r+")
            except Exception as e:  # noqa: BLE001 - any failure to open means it is not ours
                raise SpecError(f"output {str(self.path)!r} is not a jaxbiped sweep store ({type(e).__name__})")
            old = json.loads(g.attrs.get("jaxbiped_meta", "{}"))
            if any(old.get(k) != meta[k] for k in ("spec_text", "dtype", "defaults")):
                raise SpecError(f"--resume: {str(self.path)!r} was written by a different sweep file, parameter "
                                f"file or dtype")
            self.g = g
        else:
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                g = zarr.open_group(str(self.path), mode="w")
            except OSError as e:
                raise SpecError(f"output {str(self.path)!r} cannot be written: {e.strerror}")
            g.attrs["jaxbiped_meta"] = json.dumps(meta)
            runs = g.require_group("runs")
            n, c = spec.n_runs, spec.chunk_size
            for m in METRICS:
                dt = bool if m in ("fell", "diverged") else "f8"
                runs.create_array(m, shape=(n,), chunks=(c,), dtype=dt, fill_value=False if dt is bool else np.nan)
            runs.create_array("done", shape=(self.n_chunks,), chunks=(1,), dtype=bool, fill_value=False)
            self.g = g

    @property
    def n_chunks(self):
        return -(-self.spec.n_runs // self.spec.chunk_size)

    def _meta(self):
        import jax

        from jaxbiped import __version__

        return dict(spec_text=self.spec.text, name=self.spec.name, dtype=self.spec.dtype, seed=self.spec.seed,
                    shape=list(self.spec.shape), jaxbiped_version=__version__, jax_version=jax.__version__,
                    defaults={k: (v if isinstance(v, str) else float(v)) for k, v in self.spec.defaults.items()})

    def done(self):
        return np.asarray(self.g["runs/done"][:])

    def write_chunk(self, i, res):
        sl = slice(i * self.spec.chunk_size, min((i + 1) * self.spec.chunk_size, self.spec.n_runs))
        for m in METRICS:
            self.g[f"runs/{m}"][sl] = res[m]
        self.g["runs/done"][i] = True  # after the data: a chunk killed mid-write is redone on resume

    def finalize(self, cols):
        """Write the labeled N-D dataset at the store root (xarray)."""
        import xarray as xr

        spec = self.spec
        shape = spec.shape
        data = {m: (self._dims(), np.asarray(self.g[f"runs/{m}"][:]).reshape(shape)) for m in METRICS}
        fell, div = data["fell"][1], data["diverged"][1]
        data["success"] = (self._dims(), (~fell & ~div).astype("f8"))
        coords = {}
        if spec.mode == "random":
            for a in spec.axes:
                coords[a.path] = (("sample",), cols[a.path][:: spec.ensemble_n])
        else:
            for a in spec.axes:
                coords[a.path] = (a.path,), (np.asarray(a.values, str) if a.si is None else a.si)
        coords["member"] = np.arange(spec.ensemble_n)
        ds = xr.Dataset({k: v for k, v in data.items()}, coords=coords)
        ds.attrs["jaxbiped_meta"] = self.g.attrs["jaxbiped_meta"]
        ds.attrs["description"] = spec.description
        ds.attrs["units"] = "SI: m, s, N, rad, m/s^2; success = not fell and not diverged"
        import warnings

        with warnings.catch_warnings():  # fixed-length unicode coordinates have no Zarr v3 spec yet
            warnings.simplefilter("ignore")
            ds.to_zarr(str(self.path), mode="a", consolidated=False)

    def _dims(self):
        if self.spec.mode == "random":
            return ("sample", "member")
        return tuple(a.path for a in self.spec.axes) + ("member",)


def run_sweep(spec: Spec, out, resume=False, progress=True, n_devices=None, process_index=0, process_count=1,
              max_chunks=None):
    """Run (or resume) a sweep into the Zarr store ``out``. Returns the xarray Dataset when complete.

    n_devices: local devices to shard each chunk over (default all; the chunk size must be a multiple).
    process_index / process_count: this process's share of the chunks (round robin) when several processes
    write the same store; only process 0 finalizes. max_chunks: stop after this many chunks (testing)."""
    import jax

    if spec.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    from jaxbiped import pipeline

    cols = point_table(spec)
    validate_physics(spec, cols)
    from jaxbiped import validate

    validate.check(jax.tree_util.tree_map(np.asarray, build_params(spec, cols, slice(None))), spec.dt,
                   duration=None if spec.warm_start else spec.duration)
    n_dev = len(jax.local_devices()) if n_devices is None else n_devices
    pad_to = padded_batch(spec.chunk_size, n_dev)  # a multiple of the device count, in aligned blocks
    warm = spec.warm_start > 0
    cfg = pipeline.Config(dt=spec.dt, n_steps=int(round(spec.duration / spec.dt)), record_every=1)
    fn = evaluator(cfg, n_dev, warm)
    if process_index == 0 and not resume and Path(out).exists():  # before the compile starts: fail at once
        raise SpecError(f"output {str(out)!r} exists; pass --resume to continue it or choose another path")
    # Compile the evaluator (from the chunks' shapes alone) in a thread while the warm-start walk below
    # compiles and runs: XLA compiles outside the GIL, and the two compilations are most of a small sweep's time.
    finished = False  # a resumed store with every chunk done needs no compile
    if resume and Path(out).exists():
        try:
            finished = bool(Store(out, spec, True).done().all())
        except SpecError:
            pass  # reported when the store is opened below
    compiling = None
    if not finished:
        pool = concurrent.futures.ThreadPoolExecutor(1)
        compiling = pool.submit(_compile_evaluator, fn, spec, cols, pad_to, cfg, warm)
        pool.shutdown(wait=False)
    if warm:
        # Warm start: every run walks the same way until its push (only push.* and comp.* vary, and the
        # compensator is idle in the undisturbed walk), so the walk is simulated once and each run starts from
        # its state warm_start before its push, for `duration` seconds from there.
        all_p = jax.tree_util.tree_map(np.asarray, build_params(spec, cols, slice(None)))
        starts = np.asarray(all_p.push.start, float) - spec.warm_start
        if starts.min() < 0:
            raise SpecError(f"sweep.warm_start {spec.warm_start:g} s is longer than the earliest push start "
                            f"({starts.min() + spec.warm_start:g} s)")
        t_p = time.time()
        prefix, d_max = nominal_prefix(spec, int(np.rint(starts.max() / spec.dt)) + 1)
        if progress:
            print(f"warm start: the undisturbed walk to {starts.max():.2f} s simulated in {time.time() - t_p:.1f} s "
                  f"(compile included)", file=sys.stderr)
        c = all_p.comp
        dead = np.where(np.asarray(c.kind) > 1.5, np.asarray(c.d_boundary), np.asarray(c.d0))
        active = np.asarray(c.kind) > 0.5
        if active.any() and dead[active].min() <= d_max:
            raise SpecError(f"sweep.warm_start: the undisturbed walk reaches |d| = {d_max:.4f} m, inside which a "
                            f"compensator dead zone of {dead[active].min():g} m would already act before the "
                            f"push; use warm_start = 0")
    lock = None
    out = Path(out)
    if process_count > 1:
        from jax.experimental import multihost_utils

        # process 0 creates the store; the others open it once it exists
        if process_index == 0:
            store = Store(out, spec, resume)
        multihost_utils.sync_global_devices("jaxbiped-sweep-store-created")
        if process_index > 0:
            store = Store(out, spec, True)
    else:
        store = Store(out, spec, resume)
    if process_count == 1:
        lock = store.lock
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            os.write(fd, str(os.getpid()).encode())
            os.close(fd)
        except FileExistsError:
            pid = lock.read_text().strip() if lock.exists() else "?"
            alive = pid.isdigit() and _pid_alive(int(pid))
            if alive:
                raise SpecError(f"output {str(out)!r} is being written by another sweep (pid {pid}); wait for it")
            lock.write_text(str(os.getpid()))  # stale lock of a killed run
    try:
        def inputs(sl):
            params = build_params(spec, cols, sl)
            if not warm:
                return (_pad(params, pad_to),)
            return _pad(params, pad_to), _pad(_warm_states(spec, params, prefix), pad_to)
        done = store.done()
        todo = [i for i in range(store.n_chunks) if not done[i] and i % process_count == process_index]
        if progress:
            print(f"sweep {spec.name!r}: {spec.n_runs} walks of {spec.duration:g} s in {store.n_chunks} chunks of "
                  f"{spec.chunk_size} ({spec.dtype}, {n_dev} device(s)) -> {out}; {int(done.sum())} chunks done "
                  f"before, {len(todo)} to run here", file=sys.stderr)
        if max_chunks is not None:
            todo = todo[:max_chunks]
        # compiled ahead of the first chunk, so that compile time and simulation speed are reported apart
        compiled, compile_s = compiling.result() if compiling is not None else (None, 0.0)
        if todo and progress:
            print(f"compiled in {compile_s:.1f} s (alongside the warm start)" if warm else
                  f"compiled in {compile_s:.1f} s", file=sys.stderr)
        t_start = time.time()
        n_done_runs = 0
        for k, i in enumerate(todo):
            sl = slice(i * spec.chunk_size, min((i + 1) * spec.chunk_size, spec.n_runs))
            args = inputs(sl)
            t0 = time.time()
            m = jax.block_until_ready(compiled(*args))
            n = sl.stop - sl.start
            res = {name: np.asarray(getattr(m, name))[:n] for name in METRICS}
            store.write_chunk(i, res)
            n_done_runs += n
            if progress:
                el = time.time() - t_start
                rate = n_done_runs / el
                eta = (len(todo) - k - 1) * spec.chunk_size / rate if rate > 0 else float("nan")
                print(f"\rchunk {k + 1}/{len(todo)} ({i + 1} of {store.n_chunks}): {rate:7.1f} runs/s, "
                      f"last {time.time() - t0:.1f} s, ETA {eta:5.0f} s", end="", flush=True,
                      file=sys.stderr)
        if progress and todo:
            el = time.time() - t_start
            print(f"\nsimulated {n_done_runs} walks in {el:.1f} s ({n_done_runs / max(el, 1e-9):.1f} walks/s, "
                  f"{n_done_runs * int(round(spec.duration / spec.dt)) / max(el, 1e-9) / 1e6:.3f} M env-steps/s); "
                  f"compile {compile_s:.1f} s", file=sys.stderr)
        if process_count > 1:
            # every process has written its chunks before process 0 assembles the labeled dataset
            from jax.experimental import multihost_utils

            multihost_utils.sync_global_devices("jaxbiped-sweep-chunks-done")
        if process_index == 0 and store.done().all():
            store.finalize(cols)
        if process_count > 1:
            from jax.experimental import multihost_utils

            multihost_utils.sync_global_devices("jaxbiped-sweep-finalized")
        return open_results(out) if store.done().all() else None
    finally:
        if lock is not None and lock.exists():
            lock.unlink()


def _pid_alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def open_results(path):
    """The labeled dataset of a finished sweep: ``xarray.open_zarr(path)``."""
    import xarray as xr

    return xr.open_zarr(str(path), consolidated=False)
