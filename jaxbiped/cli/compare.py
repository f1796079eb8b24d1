"""``jaxbiped compare``: the paired comparison of two values of one axis of a finished sweep
(``jaxbiped.study.compare``): a table, compare.json and a difference map (``jaxbiped.plots.compare``; no JAX)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

from jaxbiped.cli import COMMANDS
from jaxbiped.cli.args import out_dir, positive
from jaxbiped.errors import UsageError
from jaxbiped.plots import compare as plots
from jaxbiped.plots import maps
from jaxbiped.study import compare
from jaxbiped.study.store import open_results


def add(sub):
    """``jaxbiped compare``'s parser: the paired comparison of two values of one axis."""
    s = sub.add_parser("compare", help=COMMANDS["compare"],
                       description="Per cell and overall: the paired difference of success (b - a) on the same "
                                   "pushes, the discordant pairs, the exact McNemar p-value, Holm's correction "
                                   "across cells; a table on stdout, compare.json and a difference map.")
    s.add_argument("path", metavar="STORE", help="sweep result store (the --out of `jaxbiped sweep`)")
    s.add_argument("--axis", default="comp.variant", help="the axis compared along (default comp.variant)")
    s.add_argument("--a", required=True, help="the reference value, e.g. none")
    s.add_argument("--b", required=True, help="the value compared with it, e.g. quintic")
    s.add_argument("--x", default=None, help="cell axis on the map's horizontal (default: every other axis)")
    s.add_argument("--y", default=None, help="cell axis on the map's vertical; axes not kept are pooled")
    s.add_argument("--alpha", type=positive("--alpha"), default=0.05, help="family-wise level (default 0.05)")
    s.add_argument("--all-cells", action="store_true", help="list every cell, also those without a discordant pair")
    s.add_argument("--out", default=None, help="folder for compare.json and the map (default: next to STORE)")


def run(args):
    """Compare --b against --a along --axis per cell (the axes --x/--y kept, the others pooled); print the
    table, write compare.json and the difference map into --out (default: next to the store)."""
    if not Path(args.path).exists():
        raise UsageError(f"STORE: no sweep results at {args.path!r}")
    if not 0.0 < args.alpha < 1.0:
        raise UsageError(f"--alpha must be in (0, 1), got {args.alpha}")
    ds = open_results(args.path)
    keep = None
    if args.x or args.y:
        dims = [d for d in ds["success"].dims if d not in ("member", args.axis)]
        keep = [d for d in (args.y, args.x) if d]
        bad = [d for d in keep if d not in dims]
        if bad:
            raise UsageError(f"--x/--y {bad[0]!r} is not an axis of the sweep other than --axis "
                             f"(axes: {', '.join(dims)})")
    c = compare.compare(ds, args.axis, args.a, args.b, keep=keep, alpha=args.alpha)
    print(compare.table(c, all_cells=args.all_cells))
    out = out_dir(args.out) if args.out else Path(args.path).parent
    (out / "compare.json").write_text(json.dumps(compare.to_json(c), indent=1) + "\n")
    print(f"wrote {out / 'compare.json'}")
    try:
        print(f"wrote {plots.plot_difference(c, out, ts_ratio=maps.TS_RATIO)}")
    except ValueError as e:
        print(f"no difference map: {e}", file=sys.stderr)
