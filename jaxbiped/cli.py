"""The ``jaxbiped`` command line. Errors in input are reported in one line with exit status 2."""
from __future__ import annotations

import argparse
import atexit
import contextlib
import json
import math
import os
import sys
import threading
import time
from pathlib import Path

from jaxbiped.errors import SpecError, UsageError




def _number(name, positive=False):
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


def _positive(name):
    return _number(name, positive=True)


def _finite(name):
    return _number(name)


def _out_dir(path):
    """The output folder, created; UsageError (one line) if it cannot be."""
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"--out: cannot create {str(out)!r}: {e.strerror}")
    return out


def _x64(dtype):
    """Switch JAX to 64-bit floats for a float64 run (process-wide: only the CLI does it), before any of the
    run's arrays exist."""
    if dtype == "float64":
        import jax

        jax.config.update("jax_enable_x64", True)


def _params_file(path):
    from jaxbiped.study import paths

    return paths.load_params_file(path) if path else None


def cmd_simulate(args):
    out = _out_dir(args.out)
    if args.steps != int(args.steps):
        raise UsageError(f"--steps must be a whole number, got {args.steps}")
    _x64("float64" if args.float64 else "float32")
    from jaxbiped.plots import single as plots
    from jaxbiped.study import single

    res = single.run_single(walk_steps=int(args.steps), push_force=args.push_force, push_start=args.push_start,
                            push_duration=args.push_duration, float64=args.float64,
                            overrides=_params_file(args.params))
    files = plots.plot_single(res, out)
    if args.gif:
        files.append(plots.write_gif(res, out / "walk.gif"))
    summary = {k: (None if v is None else float(v)) for k, v in res["summary"].items()}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    for f in files:
        print(f"wrote {f}")


def _distributed(args):
    """(process index, process count), after joining ``jax.distributed`` when --coordinator is given (before
    anything touches a JAX backend)."""
    if not args.coordinator:
        return 0, 1
    if args.num_processes is None or args.process_id is None:
        raise UsageError("--coordinator needs --num-processes and --process-id")
    if not 0 <= args.process_id < args.num_processes:
        raise UsageError(f"--process-id must be in [0, {args.num_processes}), got {args.process_id}")
    import jax

    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # cross-process barriers on CPU
    jax.distributed.initialize(args.coordinator, num_processes=args.num_processes, process_id=args.process_id)
    return jax.process_index(), jax.process_count()


def cmd_sweep(args):
    t0 = time.time()
    pi, pc = _distributed(args)
    from jaxbiped.study import spec as specs

    spec = specs.load_spec(args.spec)
    if args.params:  # package defaults <- parameter file <- the sweep file's [defaults] <- axes
        spec.defaults = {**_params_file(args.params), **spec.defaults}
    _x64(spec.dtype)
    from jaxbiped.study import runner

    with _plot_pool(not args.no_plot and pi == 0) as pool:
        ds = runner.run_sweep(spec, args.out, resume=args.resume, progress=not args.quiet, process_index=pi,
                              process_count=pc, while_compiling=_import_maps)
        print(f"done in {time.time() - t0:.1f} s", file=sys.stderr)
        if ds is not None and pi == 0:
            from jaxbiped.plots import maps

            print(maps.summary(args.out))
            if not args.no_plot:
                try:
                    files = maps.plot_maps(args.out, out_dir=Path(args.out).parent, pool=pool)
                except ValueError as e:  # e.g. fewer than two numeric axes: results saved, no map to draw
                    print(f"no stability map: {e}", file=sys.stderr)
                    files = []
                for f in files:
                    print(f"wrote {f}")


@contextlib.contextmanager
def _plot_pool(wanted):
    """A process that draws half of a sweep's maps beside this one (``maps.plot_maps(pool=)``), started now so
    that its imports happen while the sweep compiles; None where no map is wanted or only one core exists."""
    if not wanted or (os.cpu_count() or 1) < 2:
        yield None
        return
    import concurrent.futures
    import multiprocessing

    pool = concurrent.futures.ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"),
                                                  initializer=_ignore_interrupt)
    pool.submit(_import_maps)
    try:
        yield pool
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _import_maps():
    """matplotlib and the maps (1.3 s): in the map worker, and in this process while XLA compiles (not before
    the compile starts)."""
    from jaxbiped.plots import maps  # noqa: F401


def _ignore_interrupt():
    """The map worker leaves Ctrl-C to this process (which then shuts it down): no traceback of its own."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def cmd_plot(args):
    from jaxbiped.plots import maps

    if not Path(args.path).exists():
        raise UsageError(f"PATH: no sweep results at {args.path!r}")
    try:
        files = maps.plot_maps(args.path, out_dir=args.out, x=args.x, y=args.y, facet=args.facet)
    except ValueError as e:
        raise UsageError(str(e))
    except (KeyError, FileNotFoundError) as e:
        raise UsageError(f"PATH: {args.path!r} is not a finished jaxbiped sweep ({e})")
    print(maps.summary(args.path))
    for f in files:
        print(f"wrote {f}")


def cmd_compare(args):
    from jaxbiped.plots import compare as plots
    from jaxbiped.plots import maps
    from jaxbiped.study import compare
    from jaxbiped.study.store import open_results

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
    out = _out_dir(args.out) if args.out else Path(args.path).parent
    (out / "compare.json").write_text(json.dumps(compare.to_json(c), indent=1) + "\n")
    print(f"wrote {out / 'compare.json'}")
    try:
        print(f"wrote {plots.plot_difference(c, out, ts_ratio=maps.TS_RATIO)}")
    except ValueError as e:
        print(f"no difference map: {e}", file=sys.stderr)


def cmd_boundary(args):
    t0 = time.time()
    from jaxbiped.study import spec as specs

    spec = specs.load_spec(args.spec)
    if spec.boundary is None:
        raise UsageError(f"{args.spec}: no [boundary] table (name, range, tolerance); see sweeps/boundary.toml")
    if args.params:
        spec.defaults = {**_params_file(args.params), **spec.defaults}
    _x64(spec.dtype)
    out = _out_dir(args.out)
    from jaxbiped.plots import boundary as plots
    from jaxbiped.study import boundary

    recs, meta = boundary.run_boundary(spec, out, progress=not args.quiet)
    print(boundary.summary(recs, meta))
    print(f"wrote {out / 'boundary.json'}")
    try:
        print(f"wrote {plots.plot_boundary(recs, meta, out)}")
    except ValueError as e:
        print(f"no boundary figure: {e}", file=sys.stderr)
    print(f"done in {time.time() - t0:.1f} s", file=sys.stderr)


def cmd_mfpt(args):
    from jaxbiped.study import mfpt

    ms = mfpt.load_mfpt(args.spec)
    if args.params:
        ms.spec.defaults = {**_params_file(args.params), **ms.spec.defaults}
    _x64(ms.spec.dtype)
    out = _out_dir(args.out)
    from jaxbiped.plots import mfpt as plots

    res = mfpt.run_mfpt(ms, out, progress=not args.quiet)
    print(mfpt.summary(res))
    print(f"wrote {out / 'mfpt.json'}")
    print(f"wrote {plots.plot_survival(res, out)}")


def cmd_transfer(args):
    import jax

    jax.config.update("jax_enable_x64", True)  # MuJoCo's precision, both engines
    from jaxbiped.study import transfer
    from jaxbiped.plots import transfer as plots

    out = _out_dir(args.out)
    engines = ("jaxbiped", args.engine) if args.engine == "mujoco" else ("jaxbiped",)
    cases = None if args.cases is None else [c for c in args.cases.split(",") if c]
    doc, series = transfer.run_transfer(out, engines=engines, cases=cases, forces=args.forces, phases=args.phases,
                                        solref=(args.solref_timeconst, args.dampratio), friction=args.friction,
                                        t_end=args.t_end, progress=not args.quiet)
    print(transfer.table(doc))
    n, diff = transfer.agreement(doc)
    if n:
        print(f"outcomes agree on {n - len(diff)} of {n} walks" + "".join(
            f"\n  {c}: " + ", ".join(f"{e} {'fell at %.2f s' % t if t is not None else 'walked'}" for e, t in d.items())
            for c, d in diff))
    print(f"wrote {out / 'transfer.json'}")
    if doc["meta"]["mode"] == "cases":
        robot = transfer.pipeline.default_params().robot
        print(f"wrote {plots.plot_transfer(series, robot, out)}")


def cmd_reproduce(args):
    out = _out_dir(args.out)
    _x64("float64" if args.float64 else "float32")
    from jaxbiped.study import paper

    if not 1.2 < args.t_end <= paper.T_END:
        raise UsageError(f"--t-end must be in (1.2, {paper.T_END}] s (the study's walk ends at {paper.T_END} s), "
                         f"got {args.t_end}")
    overrides = _params_file(args.params)
    t0 = time.time()
    text, files, _ = paper.reproduce(out, float64=args.float64, t_end=args.t_end, overrides=overrides)
    print(text)
    for f in files:
        print(f"wrote {f}")
    print(f"done in {time.time() - t0:.1f} s", file=sys.stderr)


def _int_list(name):
    def conv(s):
        try:
            v = [int(x) for x in s.split(",") if x.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a comma-separated list of whole numbers, got {s!r}")
        if not v or any(x < 1 for x in v):
            raise argparse.ArgumentTypeError(f"{name} must list whole numbers >= 1, got {s!r}")
        return v

    return conv


def _dtype_list(s):
    v = [x.strip() for x in s.split(",") if x.strip()]
    bad = [x for x in v if x not in ("float32", "float64")]
    if not v or bad:
        raise argparse.ArgumentTypeError(f"--dtypes must be a comma-separated list of float32, float64, got {s!r}")
    return v


def cmd_bench(args):
    from jaxbiped.study import bench

    path = None
    if args.json is not None:
        path = Path(args.json)
        if path.is_dir():
            raise UsageError(f"--json: {str(path)!r} is a folder, expected a file name")
        if not path.parent.is_dir():
            raise UsageError(f"--json: folder {str(path.parent)!r} does not exist")
        existed = path.exists()
        try:  # fail now, not after minutes of benchmarking
            path.open("a").close()
        except OSError as e:
            raise UsageError(f"--json: cannot write {str(path)!r}: {e.strerror}")
        if not existed:
            path.unlink()
    studies = None
    if args.studies is not None:
        studies = [Path(x) for x in args.studies.split(",") if x.strip() and x.strip() != "none"]
        from jaxbiped.study import spec as specs
        for p in studies:
            if not p.is_file():
                raise UsageError(f"--studies: no such file {str(p)!r}")
            specs.load_spec(p)  # a bad file fails now, not after the benchmark
    if args.mjx and not bench.mjx_available():
        raise UsageError("--mjx: MJX is not installed (pip install mujoco-mjx)")
    records, errors = bench.run(batches=args.batches, dtypes=args.dtypes or bench.DTYPES, quick=args.quick,
                                flags=False if args.no_flags else None, log=lambda m: print(m, file=sys.stderr),
                                studies=studies, mjx=args.mjx)
    print(bench.format_table(records))
    if path is not None:
        clean = [{k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in r.items()}
                 for r in records]
        path.write_text(json.dumps(clean, indent=1) + "\n")
        print(f"wrote {path}", file=sys.stderr)
    if errors or not records:
        print("jaxbiped bench: failed: " + "; ".join(errors or ["no records"]), file=sys.stderr)
        raise SystemExit(1)


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (no usage block): 'jaxbiped CMD: error: ...', exit status 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def cmd_tune(args):
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out: {str(out)!r} exists and is not a folder")
    if args.iterations is not None and (args.iterations < 1 or args.iterations != int(args.iterations)):
        raise UsageError(f"--iterations must be a whole number >= 1, got {args.iterations}")
    from jaxbiped.study import tune

    spec = tune.load_tune_spec(args.spec)
    _x64(spec.dtype)
    out = _out_dir(args.out)
    files = tune.run(spec, out, iterations=None if args.iterations is None else int(args.iterations),
                     learning_rate=args.lr, optimizer=args.optimizer, heldout=not args.no_heldout, grad=args.grad,
                     log=lambda m: print(m, file=sys.stderr, flush=True))
    for f in files.values():
        print(f"wrote {f}")


def _add_simulate(sub):
    s = sub.add_parser("simulate", help="simulate one run and write plots")
    s.add_argument("--out", default="out/simulate", help="output folder (default: out/simulate)")
    s.add_argument("--params", default=None, help="parameter file (TOML [params] of dotted paths, e.g. from "
                                                  "`jaxbiped tune`; set \"comp.kind\" = 1 to switch the compensator on)")
    s.add_argument("--steps", type=_positive("--steps"), default=4, help="walking steps (default 4)")
    s.add_argument("--push-force", type=_finite("--push-force"), default=0.0, help="push from behind [N] (default 0)")
    s.add_argument("--push-start", type=_finite("--push-start"), default=1.8, help="push start [s]")
    s.add_argument("--push-duration", type=_positive("--push-duration"), default=0.2, help="push duration [s]")
    s.add_argument("--float64", action="store_true", help="simulate in float64 (default float32)")
    s.add_argument("--gif", action="store_true", help="also write a stick-figure animation, OUT/walk.gif")
    s.set_defaults(func=cmd_simulate)


def _add_sweep(sub):
    s = sub.add_parser("sweep", help="run a sweep file (TOML) of closed-loop walks into a Zarr store, then plot maps",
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
    s.set_defaults(func=cmd_sweep)


def _add_plot(sub):
    s = sub.add_parser("plot", help="draw stability maps from saved sweep results",
                       description="Stability maps (PNG and PDF) from a finished sweep store.")
    s.add_argument("path", help="sweep result store (the --out of `jaxbiped sweep`)")
    s.add_argument("--out", default=None, help="folder for the figures (default: next to PATH)")
    s.add_argument("--x", default=None, help="axis on the horizontal (default push.phase)")
    s.add_argument("--y", default=None, help="axis on the vertical (default push.force)")
    s.add_argument("--facet", default=None, help="axis of the small multiples (default: the remaining axis)")
    s.set_defaults(func=cmd_plot)


def cmd_summary(args):
    from jaxbiped.study import summary
    from jaxbiped.study.store import open_results

    if not Path(args.path).exists():
        raise UsageError(f"STORE: no sweep results at {args.path!r}")
    if not 0.0 < args.alpha < 1.0:
        raise UsageError(f"--alpha must be in (0, 1), got {args.alpha}")
    boundary = summary.load_boundary(args.boundary) if args.boundary else None
    s = summary.summarize(open_results(args.path), args.axis, args.ref, boundary, args.alpha)
    print(summary.table(s))
    out = _out_dir(args.out) if args.out else Path(args.path).parent
    (out / "summary.json").write_text(json.dumps(s, indent=1) + "\n")
    print(f"wrote {out / 'summary.json'}")
    return 0


def _add_summary(sub):
    s = sub.add_parser("summary", help="one row per value of an axis of a finished sweep: success, paired test, costs",
                       description="Per value of --axis: success with its n and Wilson 95% interval, the paired "
                                   "difference against --ref on the same pushes (exact McNemar, Holm across the "
                                   "values), and over the successful runs the base rise, footstep change and peak "
                                   "joint torque (mean, 95% interval of the mean, largest); with --boundary the "
                                   "critical push over the gait cycle. A Markdown table on stdout, summary.json.")
    s.add_argument("path", metavar="STORE", help="sweep result store (the --out of `jaxbiped sweep`)")
    s.add_argument("--axis", default="comp.variant", help="the axis of the rows (default comp.variant)")
    s.add_argument("--ref", default=None, help="the value the others are compared with (default: the first)")
    s.add_argument("--boundary", default=None, help="a boundary.json of `jaxbiped boundary` on the same axis")
    s.add_argument("--alpha", type=_positive("--alpha"), default=0.05, help="family-wise level (default 0.05)")
    s.add_argument("--out", default=None, help="folder for summary.json (default: next to STORE)")
    s.set_defaults(func=cmd_summary)


def _add_compare(sub):
    s = sub.add_parser("compare", help="paired comparison of two values of one axis of a finished sweep",
                       description="Per cell and overall: the paired difference of success (b - a) on the same "
                                   "pushes, the discordant pairs, the exact McNemar p-value, Holm's correction "
                                   "across cells; a table on stdout, compare.json and a difference map.")
    s.add_argument("path", metavar="STORE", help="sweep result store (the --out of `jaxbiped sweep`)")
    s.add_argument("--axis", default="comp.variant", help="the axis compared along (default comp.variant)")
    s.add_argument("--a", required=True, help="the reference value, e.g. none")
    s.add_argument("--b", required=True, help="the value compared with it, e.g. quintic")
    s.add_argument("--x", default=None, help="cell axis on the map's horizontal (default: every other axis)")
    s.add_argument("--y", default=None, help="cell axis on the map's vertical; axes not kept are pooled")
    s.add_argument("--alpha", type=_positive("--alpha"), default=0.05, help="family-wise level (default 0.05)")
    s.add_argument("--all-cells", action="store_true", help="list every cell, also those without a discordant pair")
    s.add_argument("--out", default=None, help="folder for compare.json and the map (default: next to STORE)")
    s.set_defaults(func=cmd_compare)


def _add_study(sub, name, table, func, help, description):
    """A study command over a sweep file with a ``[table]`` section: SPEC, --out DIR, --params, --quiet."""
    s = sub.add_parser(name, help=help, description=description)
    s.add_argument("spec", help=f"{name} spec (a sweep file with a [{table}] table), e.g. sweeps/{name}.toml")
    s.add_argument("--out", required=True, help=f"output folder, e.g. out/{name}")
    s.add_argument("--params", default=None, help="parameter file applied under the spec's [defaults]")
    s.add_argument("--quiet", action="store_true", help="no progress lines")
    s.set_defaults(func=func)


def _add_boundary(sub):
    _add_study(sub, "boundary", "boundary", cmd_boundary,
               help="critical push (50 %% success) per phase and variant, by batched bisection",
               description="For each point of the spec's axes, the value of [boundary] name (push.force) at which "
                           "the ensemble's success crosses 50 %, by bisection of all points at once (one compiled "
                           "batch per iteration); writes DIR/boundary.json and boundary.png.")


def _add_mfpt(sub):
    _add_study(sub, "mfpt", "mfpt", cmd_mfpt,
               help="mean first-passage time: steps walked before a fall under random pushes",
               description="Long walks under random pushes (at most one per gait step, seeded, the same sequences "
                           "for every compensator setting); the mean number of steps before a fall with its "
                           "interval (survivors censored at the horizon), the paired comparison of the settings, "
                           "DIR/mfpt.json and DIR/survival.png.")


def _float_list(name):
    def conv(s):
        try:
            v = [float(x) for x in s.split(",") if x.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be comma-separated numbers, got {s!r}")
        if not v or not all(math.isfinite(x) for x in v):
            raise argparse.ArgumentTypeError(f"{name} must be comma-separated finite numbers, got {s!r}")
        return v

    return conv


def _add_transfer(sub):
    s = sub.add_parser("transfer", help="the same walking controller on the package's physics and on MuJoCo's",
                       description="Walk the paper's study cases (or a small push map with --forces and --phases) "
                                   "with the package's controller on its own physics and, with --engine mujoco, "
                                   "closing the loop on MuJoCo's physics of the exported robot; writes "
                                   "DIR/transfer.json (fall, steps, sole tilt, slide, ZMP on the sole edge, peak "
                                   "normal force per walk and engine) and DIR/transfer.png.")
    s.add_argument("--engine", choices=("jaxbiped", "mujoco"), default="mujoco",
                   help="mujoco (default): both engines; jaxbiped: the package's only")
    s.add_argument("--out", required=True, help="output folder, e.g. out/transfer")
    s.add_argument("--cases", default=None, help="comma-separated study cases (default: all of the paper's)")
    s.add_argument("--forces", type=_float_list("--forces"), default=None, help="grid mode: push forces [N]")
    s.add_argument("--phases", type=_float_list("--phases"), default=None,
                   help="grid mode: push phases in the gait cycle, 0..1")
    s.add_argument("--solref-timeconst", type=_positive("--solref-timeconst"), default=0.02,
                   help="MuJoCo contact solref time constant [s] (default 0.02)")
    s.add_argument("--dampratio", type=_positive("--dampratio"), default=1.0,
                   help="MuJoCo contact solref damping ratio (default 1)")
    s.add_argument("--friction", type=_positive("--friction"), default=None,
                   help="MuJoCo friction coefficient (default: the package's ground, 0.8)")
    s.add_argument("--t-end", type=_positive("--t-end"), default=None,
                   help="walk length [s] (default: 5.2 for the cases, 1 s after the last push for a grid)")
    s.add_argument("--quiet", action="store_true", help="no progress lines")
    s.set_defaults(func=cmd_transfer)


def _add_reproduce(sub):
    s = sub.add_parser("reproduce", help="the paper's simulation study (Figs. 4-8): metrics.json, report.md, figures",
                       description="Simulate the paper's Sec. 5 cases (nominal walk; a 15 N push with no "
                                   "compensator, cubic and quintic return, ref. [9]) as one batch, and write "
                                   "metrics.json, report.md (claims vs our numbers) and fig4-fig8 PNGs.")
    s.add_argument("--out", default="out/reproduce", help="output folder (default: out/reproduce)")
    s.add_argument("--float64", action="store_true", help="simulate in float64 (default float32)")
    s.add_argument("--t-end", type=_positive("--t-end"), default=5.2,
                   help="end of the simulation [s] (default and maximum 5.2, the end of the 4-step walk; shorter "
                        "only for quick tests: the report then says it is not the study)")
    s.add_argument("--params", default=None, help="parameter file (e.g. tuned gains): its comp.* entries apply "
                                                  "to every compensated case (not kind/order)")
    s.set_defaults(func=cmd_reproduce)


def _add_bench(sub):
    s = sub.add_parser("bench", help="throughput of the closed-loop step (vmapped metrics.evaluate) vs MuJoCo",
                       description="Env-steps/s of the full closed-loop sweep step at batch 1..16384 in float32 and "
                                   "float64 (each dtype in a fresh process), MuJoCo's multithreaded rollout of the "
                                   "exported robot alongside, and variants (XLA options, device count, constant parameters, PD controller) at batch 4096.")
    s.add_argument("--json", default=None, metavar="PATH", help="also write the records as a JSON list to PATH")
    s.add_argument("--quick", action="store_true", help="batch 64, 20 steps per call (a smoke test of the harness)")
    s.add_argument("--batches", type=_int_list("--batches"), default=None,
                   help="comma-separated batch sizes (default 1,64,256,1024,4096,16384)")
    s.add_argument("--dtypes", type=_dtype_list, default=None, help="float32,float64 (default both)")
    s.add_argument("--no-flags", action="store_true", help="skip the variants at batch 4096")
    s.add_argument("--studies", default=None, metavar="FILES",
                   help="comma-separated sweep or boundary files whose walks/s to time (default, unless --quick: "
                        "sweeps/default.toml and sweeps/boundary.toml; 'none' for none)")
    s.add_argument("--mjx", action="store_true",
                   help="also time MJX (mujoco-mjx) on the MuJoCo task, on JAX's default backend (a GPU where there "
                        "is one; slow on a CPU)")
    s.set_defaults(func=cmd_bench)


def _add_tune(sub):
    s = sub.add_parser("tune", help="tune the compensator's gains by gradient descent through the closed-loop walk",
                       description="Minimize a smooth push-robustness objective over a batch of pushes by optax "
                                   "(gradients through the closed-loop rollout), write DIR/tuned_params.toml (for "
                                   "--params), DIR/objective.png, DIR/history.json, and evaluate default vs tuned "
                                   "gains on held-out pushes: DIR/evaluation.json, DIR/stability_map.png.")
    s.add_argument("spec", help="tuning spec (TOML), e.g. sweeps/tune.toml")
    s.add_argument("--out", required=True, help="output folder, e.g. out/tune (its tune outputs are replaced)")
    s.add_argument("--iterations", type=_positive("--iterations"), default=None,
                   help="optimizer iterations (default: the spec's tune.iterations)")
    s.add_argument("--lr", type=_positive("--lr"), default=None, help="learning rate (default: the spec's)")
    s.add_argument("--optimizer", choices=("adam", "adamw", "sgd", "rmsprop", "adabelief", "lion"), default=None,
                   help="optax optimizer (default: the spec's tune.optimizer, adam)")
    s.add_argument("--no-heldout", action="store_true", help="skip the held-out evaluation and the stability map")
    s.add_argument("--grad", choices=("ad", "fd"), default=None,
                   help="gradient of every tuned gain: ad = forward-mode automatic differentiation through the "
                        "rollout, fd = central differences of the objective (h_max is always fd: its automatic "
                        "gradient is 0); default: the spec's")
    s.set_defaults(func=cmd_tune)


def build_parser():
    """The ``jaxbiped`` argument parser: one sub-command per job."""
    p = _Parser(prog="jaxbiped", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    _add_simulate(sub)
    _add_sweep(sub)
    _add_plot(sub)
    _add_compare(sub)
    _add_summary(sub)
    _add_boundary(sub)
    _add_mfpt(sub)
    _add_transfer(sub)
    _add_reproduce(sub)
    _add_bench(sub)
    _add_tune(sub)
    return p


def main(argv=None):
    """The ``jaxbiped`` command. Sets the process-wide options (one XLA CPU device per core, the compilation
    cache; x64 per command) before JAX starts; bad input ends in a one-line error and exit status 2."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        from jaxbiped import engine  # imports JAX, but creates no backend: XLA_FLAGS still applies

        os.environ["XLA_FLAGS"] = engine.cpu_devices_flag()
        engine.compiler_options()  # JAXBIPED_EMITTERS checked before any work
        if args.command != "bench":  # the benchmark reports cold compile times
            engine.enable_compilation_cache(engine.compilation_cache_dir())
        args.func(args)
    except (UsageError, SpecError) as e:
        print(f"jaxbiped {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # on a line of its own: a progress line (ended by "\r", not "\n") may be open
        print("\ninterrupted", file=sys.stderr)
        return 130
    return 0


def entry():
    """The ``jaxbiped`` console command and ``python -m jaxbiped``: ``main()``, then the exit handlers, then a
    quick exit. Python's own exit would then free every module and the XLA client one object at a time, ~1 s
    after a sweep (measured: 1.08 -> 0.05 s) with nothing left to write. Where a non-daemon thread is still
    running it exits the usual way instead."""
    rc = main()
    sys.stdout.flush()
    sys.stderr.flush()
    if any(t.is_alive() and not t.daemon for t in threading.enumerate() if t is not threading.main_thread()):
        sys.exit(rc)
    atexit._run_exitfuncs()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


if __name__ == "__main__":
    entry()
