"""The ``jaxbiped`` command line. Errors in input are reported in one line with exit status 2."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


class UsageError(Exception):
    """Bad user input: printed as one line, exit status 2."""


def _positive(name):
    def conv(s):
        try:
            v = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {s!r}")
        if not v > 0 or v != v or v == float("inf"):
            raise argparse.ArgumentTypeError(f"{name} must be a finite number > 0, got {s!r}")
        return v

    return conv


def _finite(name):
    def conv(s):
        try:
            v = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {s!r}")
        if v != v or abs(v) == float("inf"):
            raise argparse.ArgumentTypeError(f"{name} must be finite, got {s!r}")
        return v

    return conv


def cmd_simulate(args):
    import numpy as np

    from jaxbiped import simulate

    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"--out: cannot create {str(out)!r}: {e.strerror}")
    if args.steps != int(args.steps):
        raise UsageError(f"--steps must be a whole number, got {args.steps}")
    res = simulate.run_single(walk_steps=int(args.steps), push_force=args.push_force, push_start=args.push_start,
                              push_duration=args.push_duration, float64=args.float64)
    files = simulate.plot_single(res, out)
    summary = {k: (float(v) if np.ndim(v) == 0 else None) for k, v in res["summary"].items()}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    for f in files:
        print(f"wrote {f}")


def build_parser():
    p = argparse.ArgumentParser(prog="jaxbiped", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("simulate", help="simulate one run and write plots")
    s.add_argument("--out", default="out/simulate", help="output folder (default: out/simulate)")
    s.add_argument("--steps", type=_positive("--steps"), default=4, help="walking steps (default 4)")
    s.add_argument("--push-force", type=_finite("--push-force"), default=0.0, help="push from behind [N] (default 0)")
    s.add_argument("--push-start", type=_finite("--push-start"), default=1.8, help="push start [s]")
    s.add_argument("--push-duration", type=_positive("--push-duration"), default=0.2, help="push duration [s]")
    s.add_argument("--float64", action="store_true", help="simulate in float64 (default float32)")
    s.set_defaults(func=cmd_simulate)
    return p


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        args.func(args)
    except UsageError as e:
        print(f"jaxbiped {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
