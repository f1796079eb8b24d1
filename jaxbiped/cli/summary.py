"""``jaxbiped summary``: one row per value of an axis of a finished sweep (``jaxbiped.study.summary``): a
Markdown table and summary.json (no JAX)."""
from __future__ import annotations

import json
from pathlib import Path

from jaxbiped.cli.args import out_dir
from jaxbiped.errors import UsageError
from jaxbiped.study import summary
from jaxbiped.study.store import open_results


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
