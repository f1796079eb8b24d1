"""``jaxbiped tune``: gradient tuning of the compensator's gains (``jaxbiped.study.tune``: tuned_params.toml,
history.json, and with the held-out evaluation evaluation.json) and its figures objective.png and
stability_map.png (``jaxbiped.plots.tuning``, drawn here from what the study returns)."""
from __future__ import annotations

import sys
import time
from pathlib import Path

from jaxbiped.cli import inputs, process
from jaxbiped.cli.args import out_dir
from jaxbiped.errors import UsageError
from jaxbiped.plots import tuning
from jaxbiped.study import tune


def run(args):
    """Optimize (writing tuned_params.toml, history.json), draw objective.png; unless --no-heldout, evaluate on
    the held-out pushes (evaluation.json) and draw stability_map.png; print the files written."""
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out: {str(out)!r} exists and is not a folder")
    if args.iterations is not None and (args.iterations < 1 or args.iterations != int(args.iterations)):
        raise UsageError(f"--iterations must be a whole number >= 1, got {args.iterations}")
    inputs.check_kind(args.spec, "tune")
    spec = tune.load_tune_spec(args.spec)
    process.x64(spec.dtype)
    out = out_dir(args.out)

    def log(m):
        print(m, file=sys.stderr, flush=True)

    tuned = tune.optimize(spec, out, iterations=None if args.iterations is None else int(args.iterations),
                          learning_rate=args.lr, optimizer=args.optimizer, grad=args.grad, log=log)
    files = dict(params=tuned.files["params"],
                 objective=tuning.plot_objective(tuned.result.history, tuned.spec.objective_summary(),
                                                 out / "objective.png"),
                 history=tuned.files["history"])
    if not args.no_heldout:
        ev = tune.evaluate(tuned, out, log)
        files["evaluation"] = ev.path
        files["map"] = tuning.plot_compare(ev.ds_default, ev.ds_tuned, out / "stability_map.png",
                                           train=ev.train_points)
        tune.log_evaluation(ev.doc, log)
    log(f"done in {time.time() - tuned.t0:.1f} s")
    for f in files.values():
        print(f"wrote {f}")
