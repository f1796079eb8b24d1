"""What the commands' parsers share (argparse level only: importing this starts nothing heavy): the parser
class with one-line errors, the option types, and the output folder."""
from __future__ import annotations

import argparse
import math
from pathlib import Path

from jaxbiped.errors import UsageError


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors (no usage block): 'jaxbiped CMD: error: ...', exit status 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def number(name, positive=False):
    """argparse type: a finite float (> 0 if ``positive``), else a one-line error naming the option."""
    def conv(s):
        try:
            v = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {s!r}")
        if not math.isfinite(v) or (positive and not v > 0):
            raise argparse.ArgumentTypeError(f"{name} must be a finite number{' > 0' if positive else ''}, got {s!r}")
        return v

    return conv


def positive(name):
    """argparse type: a finite float > 0."""
    return number(name, positive=True)


def finite(name):
    """argparse type: a finite float."""
    return number(name)


def int_list(name):
    """argparse type: a comma-separated list of whole numbers >= 1 (e.g. batch sizes)."""
    def conv(s):
        try:
            v = [int(x) for x in s.split(",") if x.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a comma-separated list of whole numbers, got {s!r}")
        if not v or any(x < 1 for x in v):
            raise argparse.ArgumentTypeError(f"{name} must list whole numbers >= 1, got {s!r}")
        return v

    return conv


def float_list(name):
    """argparse type: a comma-separated list of finite numbers."""
    def conv(s):
        try:
            v = [float(x) for x in s.split(",") if x.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be comma-separated numbers, got {s!r}")
        if not v or not all(math.isfinite(x) for x in v):
            raise argparse.ArgumentTypeError(f"{name} must be comma-separated finite numbers, got {s!r}")
        return v

    return conv


def dtype_list(s):
    """argparse type of --dtypes: a comma-separated list of float32, float64."""
    v = [x.strip() for x in s.split(",") if x.strip()]
    bad = [x for x in v if x not in ("float32", "float64")]
    if not v or bad:
        raise argparse.ArgumentTypeError(f"--dtypes must be a comma-separated list of float32, float64, got {s!r}")
    return v


def out_dir(path):
    """The output folder, created; UsageError (one line) if it cannot be."""
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"--out: cannot create {str(out)!r}: {e.strerror}")
    return out


def add_study(sub, name, table, help, description):
    """A study command over a sweep file with a ``[table]`` section: SPEC, --out DIR, --params, --quiet."""
    s = sub.add_parser(name, help=help, description=description)
    s.add_argument("spec", help=f"{name} spec (a sweep file with a [{table}] table), e.g. sweeps/{name}.toml")
    s.add_argument("--out", required=True, help=f"output folder, e.g. out/{name}")
    s.add_argument("--params", default=None, help="parameter file applied under the spec's [defaults]")
    s.add_argument("--quiet", action="store_true", help="no progress lines")
