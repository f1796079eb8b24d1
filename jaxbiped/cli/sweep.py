"""``jaxbiped sweep``: a sweep file into a result store (``jaxbiped.study.runner``), the maps' summary, and
the stability maps next to the store (``jaxbiped.plots.maps``, drawn by this process and a worker)."""
from __future__ import annotations

import sys
import time
from pathlib import Path

from jaxbiped.cli import COMMANDS, inputs, mapworker, process
from jaxbiped.study import runner
from jaxbiped.study import spec as specs


def add(sub):
    """``jaxbiped sweep``'s parser: a sweep file into a result store, then its maps."""
    s = sub.add_parser("sweep", help=COMMANDS["sweep"],
                       description="Run a declarative sweep (see sweeps/default.toml) and write labeled results "
                                   "(xarray.open_zarr(PATH)) and stability maps next to PATH.")
    s.add_argument("spec", help="sweep file (TOML), e.g. sweeps/default.toml")
    s.add_argument("--out", required=True, help="result store, e.g. out/default.zarr")
    s.add_argument("--resume", action="store_true", help="continue an interrupted sweep in --out")
    s.add_argument("--no-plot", action="store_true", help="do not draw the maps at the end")
    s.add_argument("--quiet", action="store_true", help="no progress line")
    s.add_argument("--params", default=None,
                   help="parameter file (TOML [params] of dotted paths, e.g. from `jaxbiped tune`) applied under "
                        "the sweep file's [defaults]")
    s.add_argument("--coordinator", default=None,
                   help="HOST:PORT of process 0, to split the sweep over several processes (jax.distributed); "
                        "each process takes every n-th chunk and writes into the same store")
    s.add_argument("--num-processes", type=int, default=None, help="number of processes (with --coordinator)")
    s.add_argument("--process-id", type=int, default=None, help="this process's index (with --coordinator)")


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
