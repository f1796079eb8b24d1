"""``jaxbiped reproduce``: the paper's simulation study (``jaxbiped.study.paper``: metrics.json, report.md)
and its Figs. 4-8 (``jaxbiped.plots.paper``, drawn here from the study's results)."""
from __future__ import annotations

import sys
import time

from jaxbiped.cli import inputs, process
from jaxbiped.cli.args import out_dir
from jaxbiped.errors import UsageError
from jaxbiped.plots import paper as figures
from jaxbiped.study import paper


def run(args):
    """Simulate the study to --t-end, write metrics.json and report.md, draw the figures, print the report and
    the files written."""
    out = out_dir(args.out)
    process.x64("float64" if args.float64 else "float32")
    if not 1.2 < args.t_end <= paper.T_END:
        raise UsageError(f"--t-end must be in (1.2, {paper.T_END}] s (the study's walk ends at {paper.T_END} s), "
                         f"got {args.t_end}")
    overrides = inputs.params_file(args.params)
    t0 = time.time()
    text, files, res = paper.reproduce(out, float64=args.float64, t_end=args.t_end, overrides=overrides,
                                       figures=figures.FIGURES)
    files += figures.plot_figures(res, out)
    print(text)
    for f in files:
        print(f"wrote {f}")
    print(f"done in {time.time() - t0:.1f} s", file=sys.stderr)
