"""``jaxbiped transfer``: the package's walking controller on its own physics and on MuJoCo's
(``jaxbiped.study.transfer``): a table, the engines' agreement, DIR/transfer.json and, for the study cases,
DIR/transfer.png (``jaxbiped.plots.transfer``). Always float64 (switched on by ``process.set_up``)."""
from __future__ import annotations

from jaxbiped.cli import COMMANDS
from jaxbiped.cli.args import float_list, out_dir, positive
from jaxbiped import metrics, pipeline
from jaxbiped.plots import transfer as plots
from jaxbiped.study import transfer


def add(sub):
    """``jaxbiped transfer``'s parser: the controller on the package's physics and on MuJoCo's."""
    s = sub.add_parser("transfer", help=COMMANDS["transfer"],
                       description="Walk the paper's study cases (or a small push map with --forces and --phases) "
                                   "with the package's controller on its own physics and, with --engine mujoco, "
                                   "closing the loop on MuJoCo's physics of the exported robot; writes "
                                   "DIR/transfer.json (fall, steps, sole tilt, slide, ZMP on the sole edge, peak "
                                   "normal force per walk and engine) and DIR/transfer.png.")
    s.add_argument("--engine", choices=("jaxbiped", "mujoco"), default="mujoco",
                   help="mujoco (default): both engines; jaxbiped: the package's only")
    s.add_argument("--out", required=True, help="output folder, e.g. out/transfer")
    s.add_argument("--cases", default=None, help="comma-separated study cases (default: all of the paper's)")
    s.add_argument("--forces", type=float_list("--forces"), default=None, help="grid mode: push forces [N]")
    s.add_argument("--phases", type=float_list("--phases"), default=None,
                   help="grid mode: push phases in the gait cycle, 0..1")
    s.add_argument("--variants", default=None,
                   help="grid mode: comma-separated compensator variants (default none,quintic; any of "
                        "comp.variant's, e.g. step)")
    s.add_argument("--solref-timeconst", type=positive("--solref-timeconst"), default=0.02,
                   help="MuJoCo contact solref time constant [s] (default 0.02)")
    s.add_argument("--dampratio", type=positive("--dampratio"), default=1.0,
                   help="MuJoCo contact solref damping ratio (default 1)")
    s.add_argument("--friction", type=positive("--friction"), default=None,
                   help="MuJoCo friction coefficient (default: the package's ground, 0.8)")
    s.add_argument("--t-end", type=positive("--t-end"), default=None,
                   help="walk length [s] (default: 5.2 for the cases, 1 s after the last push for a grid)")
    s.add_argument("--quiet", action="store_true", help="no progress lines")


def run(args):
    """Walk the cases (or the --forces x --phases grid) on the engines, print the table and where the engines'
    outcomes differ, write transfer.json and, for the cases, the figure."""
    out = out_dir(args.out)
    engines = ("jaxbiped", args.engine) if args.engine == "mujoco" else ("jaxbiped",)
    cases = None if args.cases is None else [c for c in args.cases.split(",") if c]
    variants = None if args.variants is None else [v for v in args.variants.split(",") if v]
    doc, series = transfer.run_transfer(out, engines=engines, cases=cases, forces=args.forces, phases=args.phases,
                                        variants=variants,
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
        robot = pipeline.default_params().robot
        loaded = float(metrics.LOADED * metrics.weight(robot))  # [N], metrics.loaded's threshold
        print(f"wrote {plots.plot_transfer(series, robot, out, loaded)}")
