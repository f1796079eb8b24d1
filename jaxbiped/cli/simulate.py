"""``jaxbiped simulate``: one walk with a push (``jaxbiped.study.single``), its figures and animation
(``jaxbiped.plots.single``) and OUT/summary.json."""
from __future__ import annotations

import json

from jaxbiped.cli import inputs, process
from jaxbiped.cli.args import out_dir
from jaxbiped.errors import UsageError
from jaxbiped.plots import single as plots
from jaxbiped.study import single


def run(args):
    """Simulate, draw, write summary.json (scalars, null where undefined) and print it and the files written."""
    out = out_dir(args.out)
    if args.steps != int(args.steps):
        raise UsageError(f"--steps must be a whole number, got {args.steps}")
    process.x64("float64" if args.float64 else "float32")
    res = single.run_single(walk_steps=int(args.steps), push_force=args.push_force, push_start=args.push_start,
                            push_duration=args.push_duration, float64=args.float64,
                            overrides=inputs.params_file(args.params))
    files = plots.plot_single(res, out)
    if args.gif:
        files.append(plots.write_gif(res, out / "walk.gif"))
    summary = {k: (None if v is None else float(v)) for k, v in res["summary"].items()}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    for f in files:
        print(f"wrote {f}")
