"""Dotted parameter paths (``push.force``, ``imp.K0[1]``, ``comp.d0_cm``, ...), their units, and parameter
files: the only place where a parameter is named by a string. Paths name any traced leaf of
``jaxbiped.params.Params``; an optional unit suffix (``_ms``, ``_mm``, ``_cm``, ``_deg``) converts to SI.
Derived axis-only names: ``push.phase`` (sets ``push.start``) and ``comp.variant`` (sets the fields of a
named variant, ``jaxbiped.study.variants``)."""
from __future__ import annotations

import dataclasses
import json
import math
import re
import tomllib
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from jaxbiped.errors import SpecError
from jaxbiped import pipeline
from jaxbiped.params import CHANNELS, KINDS, ORDERS, SIGN_RULES, TRIGGERS
from jaxbiped.study.validate import number, validate_values
from jaxbiped.study.variants import VARIANTS

UNITS = {"ms": 1e-3, "mm": 1e-3, "cm": 1e-2, "deg": math.pi / 180.0}
DERIVED = ("push.phase", "comp.variant")

_PATH = re.compile(r"^([a-z_][a-z0-9_]*(?:\.[a-zA-Z_][a-zA-Z0-9_]*)*)(?:\[(\d+)\])?$")


def phase_start(gp, cycle_step, phase):
    """``push.phase``'s meaning: the push start [s] at ``phase`` (0..1, array or float) of the gait cycle that
    begins with step ``cycle_step``: t_hold + t_start + (cycle_step + 2 phase) T."""
    return float(gp.t_hold + gp.t_start) + cycle_step * float(gp.T) + 2.0 * float(gp.T) * phase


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



def parse_overrides(table, params, where="params"):
    """{dotted path (unit suffix allowed): value} -> {path: SI value}, validated against ``params``."""
    out = {}
    for k, v in table.items():
        p, scale = split_unit(k)
        if p in DERIVED:
            raise SpecError(f"{where}.{k}: {p} is an axis-only name; set it as an [[axis]]")
        check_path(params, p)
        out[p] = value_to_si(p, v, scale, f"{where}.{k}")
    validate_values(out, where)
    return out


def load_params_file(path):
    """A parameter file (TOML): a [params] table of dotted paths, e.g. written by ``jaxbiped tune``::

        [params]
        "comp.d0" = 0.035
        "comp.amax" = 1.4

    Returns {path: SI value}; SpecError (one line) if the file is missing, malformed or names unknown paths."""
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


# the compensator fields a spec may give by name: path -> (what the name is, name -> the field's value)
_NAMED = {"comp.channel": ("compensator channel", CHANNELS), "comp.kind": ("compensator kind", KINDS),
          "comp.sign_rule": ("sign rule", SIGN_RULES), "comp.trigger": ("trigger", TRIGGERS)}


def value_to_si(path, v, scale, field):
    """A spec's value v for ``path`` in SI: a compensator field's name as its number, a number times ``scale``
    (the unit suffix's factor); a one-line SpecError naming ``field`` otherwise."""
    if path == "comp.variant":
        if v not in VARIANTS:
            raise SpecError(f"{field}: unknown compensator variant {v!r} (allowed: {', '.join(VARIANTS)})")
        return v
    if path in _NAMED and isinstance(v, str):
        what, names = _NAMED[path]
        if v not in names:
            raise SpecError(f"{field}: unknown {what} {v!r} (allowed: {', '.join(names)})")
        return names[v]
    if path == "comp.order":
        v = ORDERS.get(v, v) if isinstance(v, str) else v
        if v not in (3, 5, 3.0, 5.0):
            raise SpecError(f"{field}: polynomial order must be 3, 5, 'cubic' or 'quintic', got {v!r}")
        return float(v)
    return number(field, v) * scale


def read_toml(path, what="sweep file"):
    """(parsed dict, text) of a TOML file; SpecError (one line) if it is missing, a folder, not UTF-8 text, or
    not valid TOML."""
    path = Path(path)
    if path.is_dir():
        raise SpecError(f"{what} {str(path)!r} is a folder, not a file")
    if not path.is_file():
        raise SpecError(f"{what} {str(path)!r} does not exist")
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as e:
        raise SpecError(f"{what} {str(path)!r} cannot be read: {e.strerror}")
    except UnicodeDecodeError:
        raise SpecError(f"{what} {str(path)!r} is not UTF-8 text (is it binary, or saved as UTF-16?)")
    if "\x00" in text:
        raise SpecError(f"{what} {str(path)!r} is not a text file (it contains NUL bytes)")
    try:
        return tomllib.loads(text), text
    except tomllib.TOMLDecodeError as e:
        raise SpecError(f"{what} {str(path)!r} is not valid TOML: {e}")
