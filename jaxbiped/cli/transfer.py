"""``jaxbiped transfer``: the package's walking controller on its own physics and on MuJoCo's
(``jaxbiped.study.transfer``): a table, the engines' agreement, DIR/transfer.json and, for the study cases,
DIR/transfer.png (``jaxbiped.plots.transfer``). Always float64 (switched on by ``process.set_up``)."""
from __future__ import annotations

from jaxbiped import metrics, pipeline
from jaxbiped.cli.args import out_dir
from jaxbiped.plots import transfer as plots
from jaxbiped.study import transfer


def run(args):
    """Walk the cases (or the --forces x --phases grid) on the engines, print the table and where the engines'
    outcomes differ, write transfer.json and, for the cases, the figure."""
    out = out_dir(args.out)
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
        robot = pipeline.default_params().robot
        loaded = float(metrics.LOADED * metrics.weight(robot))  # [N], metrics.loaded's threshold
        print(f"wrote {plots.plot_transfer(series, robot, out, loaded)}")
