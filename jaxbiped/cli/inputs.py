"""The input files the simulating commands share: the parameter file (--params) and the spec file's kind (a
spec given to the wrong command is named with the command that runs it)."""
from __future__ import annotations

from jaxbiped.errors import UsageError
from jaxbiped.study import paths
from jaxbiped.study import spec as specs

_OUT = {"sweep": "STORE", "boundary": "DIR", "mfpt": "DIR", "tune": "DIR"}  # the --out each command writes
# what a sweep file lacks to be run by another command
_NEEDS = {"boundary": "a boundary search needs a [boundary] table (name, range, tolerance; see sweeps/boundary.toml)",
          "mfpt": "an mfpt study needs an [mfpt] table (walks, horizon_steps, rate, force, duration; see "
                  "sweeps/mfpt.toml)",
          "tune": "a tuning spec has [tune], [params], [train] and [heldout] tables (see sweeps/tune.toml)"}


def params_file(path):
    """{dotted path: SI value} of the parameter file at ``path`` (``paths.load_params_file``); None without one."""
    return paths.load_params_file(path) if path else None


def run_line(kind, path):
    """The command line that runs the spec file ``path`` of ``kind``: `jaxbiped KIND PATH --out DIR` (STORE for
    a sweep)."""
    return f"`jaxbiped {kind} {path} --out {_OUT[kind]}`"


def check_kind(path, command):
    """UsageError (one line) when the spec file at ``path`` is of another kind (``specs.file_kind``) than
    ``command`` runs ("sweep", "boundary", "mfpt" or "tune"): it names the file's kind and the command line that
    runs it. A file that cannot be read, or whose kind is not recognized, passes (its loader reports why)."""
    kind = specs.file_kind(path)
    if kind is None or kind == command:
        return
    if kind == "sweep":
        raise UsageError(f"{path} is a sweep spec (no [{command}] table): run it with {run_line(kind, path)}; "
                         f"{_NEEDS[command]}")
    raise UsageError(f"{path} is {'an' if kind == 'mfpt' else 'a'} {kind} spec: run it with {run_line(kind, path)}")
