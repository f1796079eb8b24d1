"""``jaxbiped summary``: one row per value of an axis of a finished sweep (``jaxbiped.study.summary``): a
Markdown table and summary.json (no JAX)."""
from __future__ import annotations

import json
from pathlib import Path

from jaxbiped.cli import COMMANDS
from jaxbiped.cli.args import out_dir, positive
from jaxbiped.errors import UsageError
from jaxbiped.study import summary
from jaxbiped.study.store import open_results


def add(sub):
    """``jaxbiped summary``'s parser: the table of one axis's values."""
    s = sub.add_parser("summary", help=COMMANDS["summary"],
                       description="Per value of --axis: success with its n and Wilson 95% interval, the paired "
                                   "difference against --ref on the same pushes (exact McNemar, Holm across the "
                                   "values), and over the successful runs the base rise, footstep change and peak "
                                   "joint torque (mean, 95% interval of the mean, largest); with --boundary the "
                                   "critical push over the gait cycle. A Markdown table on stdout, summary.json.")
    s.add_argument("path", metavar="STORE", help="sweep result store (the --out of `jaxbiped sweep`)")
    s.add_argument("--axis", default="comp.variant", help="the axis of the rows (default comp.variant)")
    s.add_argument("--ref", default=None, help="the value the others are compared with (default: the first)")
    s.add_argument("--boundary", default=None, help="a boundary.json of `jaxbiped boundary` on the same axis")
    s.add_argument("--alpha", type=positive("--alpha"), default=0.05, help="family-wise level (default 0.05)")
    s.add_argument("--out", default=None, help="folder for summary.json (default: next to STORE)")


def run(args):
    """Summarize the store along --axis against --ref (with --boundary's critical pushes), print the table and
    write summary.json into --out (default: next to the store)."""
    if not Path(args.path).exists():
        raise UsageError(f"STORE: no sweep results at {args.path!r}")
    if not 0.0 < args.alpha < 1.0:
        raise UsageError(f"--alpha must be in (0, 1), got {args.alpha}")
    boundary = summary.load_boundary(args.boundary) if args.boundary else None
    s = summary.summarize(open_results(args.path), args.axis, args.ref, boundary, args.alpha)
    print(summary.table(s))
    out = out_dir(args.out) if args.out else Path(args.path).parent
    (out / "summary.json").write_text(json.dumps(s, indent=1) + "\n")
    print(f"wrote {out / 'summary.json'}")
