"""``jaxbiped boundary``: the critical push per point of a spec's axes by batched bisection
(``jaxbiped.study.boundary``): DIR/boundary.json, and DIR/boundary.png (``jaxbiped.plots.boundary``)."""
from __future__ import annotations

import sys
import time

from jaxbiped.cli import COMMANDS, inputs, process
from jaxbiped.cli.args import add_study, out_dir
from jaxbiped.errors import UsageError
from jaxbiped.plots import boundary as plots
from jaxbiped.study import boundary
from jaxbiped.study import spec as specs


def add(sub):
    """``jaxbiped boundary``'s parser: the critical push by batched bisection."""
    add_study(sub, "boundary", "boundary",
               help=COMMANDS["boundary"],
               description="For each point of the spec's axes, the value of [boundary] name (push.force) at which "
                           "the ensemble's success crosses 50 %, by bisection of all points at once (one compiled "
                           "batch per iteration); writes DIR/boundary.json and boundary.png.")


def run(args):
    """Search, print the summary, write boundary.json (the search) and boundary.png (drawn from its records)."""
    t0 = time.time()
    inputs.check_kind(args.spec, "boundary")
    spec = specs.load_spec(args.spec)
    if spec.boundary is None:
        raise UsageError(f"{args.spec}: no [boundary] table (name, range, tolerance); see sweeps/boundary.toml")
    if args.params:
        spec.defaults = {**inputs.params_file(args.params), **spec.defaults}
    process.x64(spec.dtype)
    out = out_dir(args.out)
    recs, meta = boundary.run_boundary(spec, out, progress=not args.quiet)
    print(boundary.summary(recs, meta))
    print(f"wrote {out / 'boundary.json'}")
    try:
        print(f"wrote {plots.plot_boundary(recs, meta, out)}")
    except ValueError as e:
        print(f"no boundary figure: {e}", file=sys.stderr)
    print(f"done in {time.time() - t0:.1f} s", file=sys.stderr)
