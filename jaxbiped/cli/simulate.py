"""``jaxbiped simulate``: one walk with a push (``jaxbiped.study.single``), its figures and animation
(``jaxbiped.plots.single``) and OUT/summary.json."""
from __future__ import annotations

import json

from jaxbiped.cli import COMMANDS, inputs, process
from jaxbiped.cli.args import finite, out_dir, positive
from jaxbiped.errors import UsageError
from jaxbiped.plots import single as plots
from jaxbiped.study import single


def add(sub):
    """``jaxbiped simulate``'s parser: one run with a push, its figures and summary.json."""
    s = sub.add_parser("simulate", help=COMMANDS["simulate"])
    s.add_argument("--out", default="out/simulate", help="output folder (default: out/simulate)")
    s.add_argument("--params", default=None, help="parameter file (TOML [params] of dotted paths, e.g. from "
                                                  "`jaxbiped tune`; set \"comp.kind\" = 1 to switch the compensator on)")
    s.add_argument("--variant", default=None, help="compensator variant, e.g. quintic, step or step_timing (default: "
                                                   "as the parameters say, none)")
    s.add_argument("--steps", type=positive("--steps"), default=4, help="walking steps (default 4)")
    s.add_argument("--push-force", type=finite("--push-force"), default=0.0, help="push from behind [N] (default 0)")
    s.add_argument("--push-start", type=finite("--push-start"), default=1.8, help="push start [s]")
    s.add_argument("--push-duration", type=positive("--push-duration"), default=0.2, help="push duration [s]")
    s.add_argument("--float64", action="store_true", help="simulate in float64 (default float32)")
    s.add_argument("--gif", action="store_true", help="also write a stick-figure animation, OUT/walk.gif")


def run(args):
    """Simulate, draw, write summary.json (scalars, null where undefined) and print it and the files written."""
    out = out_dir(args.out)
    if args.steps != int(args.steps):
        raise UsageError(f"--steps must be a whole number, got {args.steps}")
    process.x64("float64" if args.float64 else "float32")
    res = single.run_single(walk_steps=int(args.steps), push_force=args.push_force, push_start=args.push_start,
                            push_duration=args.push_duration, float64=args.float64,
                            overrides=inputs.params_file(args.params), variant=args.variant)
    files = plots.plot_single(res, out)
    if args.gif:
        files.append(plots.write_gif(res, out / "walk.gif"))
    summary = {k: (None if v is None else float(v)) for k, v in res["summary"].items()}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    for f in files:
        print(f"wrote {f}")
