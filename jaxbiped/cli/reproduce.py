"""``jaxbiped reproduce``: the paper's simulation study (``jaxbiped.study.paper``: metrics.json, report.md)
and its Figs. 4-8 (``jaxbiped.plots.paper``, drawn here from the study's results)."""
from __future__ import annotations

import sys
import time

from jaxbiped.cli import COMMANDS, inputs, process
from jaxbiped.cli.args import out_dir, positive
from jaxbiped.errors import UsageError
from jaxbiped.plots import paper as figures
from jaxbiped.study import paper


def add(sub):
    """``jaxbiped reproduce``'s parser: the paper's simulation study."""
    s = sub.add_parser("reproduce", help=COMMANDS["reproduce"],
                       description="Simulate the paper's Sec. 5 cases (nominal walk; a 15 N push with no "
                                   "compensator, cubic and quintic return, ref. [9]) as one batch, and write "
                                   "metrics.json, report.md (claims vs our numbers) and fig4-fig8 PNGs.")
    s.add_argument("--out", default="out/reproduce", help="output folder (default: out/reproduce)")
    s.add_argument("--float64", action="store_true", help="simulate in float64 (default float32)")
    s.add_argument("--t-end", type=positive("--t-end"), default=5.2,
                   help="end of the simulation [s] (default and maximum 5.2, the end of the 4-step walk; shorter "
                        "only for quick tests: the report then says it is not the study)")
    s.add_argument("--params", default=None, help="parameter file (e.g. tuned gains): its comp.* entries apply "
                                                  "to every compensated case (not kind/order)")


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
