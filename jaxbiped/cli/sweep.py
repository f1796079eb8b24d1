"""``jaxbiped sweep``: a sweep file into a result store (``jaxbiped.study.runner``), the maps' summary, and
the stability maps next to the store (``jaxbiped.plots.maps``, drawn by this process and a worker)."""
from __future__ import annotations

import sys
import time
from pathlib import Path

from jaxbiped.cli import inputs, mapworker, process
from jaxbiped.study import runner
from jaxbiped.study import spec as specs


def run(args):
    """Run (or resume) the sweep, split over processes with --coordinator; process 0 prints the summary and
    draws the maps (unless --no-plot)."""
    t0 = time.time()
    pi, pc = process.distributed(args.coordinator, args.num_processes, args.process_id)
    inputs.check_kind(args.spec, "sweep")
    spec = specs.load_spec(args.spec)
    if args.params:  # package defaults <- parameter file <- the sweep file's [defaults] <- axes
        spec.defaults = {**inputs.params_file(args.params), **spec.defaults}
    process.x64(spec.dtype)
    with mapworker.plot_pool(not args.no_plot and pi == 0) as pool:
        ds = runner.run_sweep(spec, args.out, resume=args.resume, progress=not args.quiet, process_index=pi,
                              process_count=pc, while_compiling=mapworker.import_maps)
        print(f"done in {time.time() - t0:.1f} s", file=sys.stderr)
        if ds is not None and pi == 0:
            maps = mapworker.import_maps()
            print(maps.summary(args.out))
            if not args.no_plot:
                try:
                    files = maps.plot_maps(args.out, out_dir=Path(args.out).parent, pool=pool)
                except ValueError as e:  # e.g. fewer than two numeric axes: results saved, no map to draw
                    print(f"no stability map: {e}", file=sys.stderr)
                    files = []
                for f in files:
                    print(f"wrote {f}")
