"""``jaxbiped tune``: gradient tuning of the compensator's gains (``jaxbiped.study.tune``: tuned_params.toml,
history.json, and with the held-out evaluation evaluation.json) and its figures objective.png and
stability_map.png (``jaxbiped.plots.tuning``, drawn here from what the study returns)."""
from __future__ import annotations

import sys
import time
from pathlib import Path

from jaxbiped.cli import COMMANDS, inputs, process
from jaxbiped.cli.args import out_dir, positive
from jaxbiped.errors import UsageError
from jaxbiped.plots import tuning
from jaxbiped.study import tune
from jaxbiped.study.tune import f50


def add(sub):
    """``jaxbiped tune``'s parser: gradient tuning of the compensator's gains."""
    s = sub.add_parser("tune", help=COMMANDS["tune"],
                       description="Minimize a smooth push-robustness objective over a batch of pushes by optax "
                                   "(gradients through the closed-loop rollout), write DIR/tuned_params.toml (for "
                                   "--params), DIR/objective.png, DIR/history.json, and evaluate default vs tuned "
                                   "gains on held-out pushes: DIR/evaluation.json, DIR/stability_map.png.")
    s.add_argument("spec", help="tuning spec (TOML), e.g. sweeps/tune.toml")
    s.add_argument("--out", required=True, help="output folder, e.g. out/tune (its tune outputs are replaced)")
    s.add_argument("--iterations", type=positive("--iterations"), default=None,
                   help="optimizer iterations (default: the spec's tune.iterations)")
    s.add_argument("--lr", type=positive("--lr"), default=None, help="learning rate (default: the spec's)")
    s.add_argument("--optimizer", choices=("adam", "adamw", "sgd", "rmsprop", "adabelief", "lion"), default=None,
                   help="optax optimizer (default: the spec's tune.optimizer, adam)")
    s.add_argument("--no-heldout", action="store_true", help="skip the held-out evaluation and the stability map")
    s.add_argument("--grad", choices=("ad", "fd"), default=None,
                   help="gradient of every tuned gain: ad = forward-mode automatic differentiation through the "
                        "rollout, fd = central differences of the objective (h_max is always fd: its automatic "
                        "gradient is 0); default: the spec's")
    s.add_argument("--method", choices=("gradient", "cmaes"), default="gradient",
                   help="for a critical-push spec ([objective] kind = \"f50\"): gradient = Adam on the smoothed "
                        "F50 (default), cmaes = CMA-ES on the same objective and walk budget")
    s.add_argument("--walks", type=positive("--walks"), default=None,
                   help="with --method cmaes: the walk budget (default: the spec's objective.cmaes_walks, or "
                        "three times the gradient method's)")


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
    if spec.critical is None and (args.method != "gradient" or args.walks is not None):
        raise UsageError(f"--method and --walks apply to critical-push specs ([objective] kind = \"f50\"); "
                         f"{args.spec} tunes the surrogate objective")
    process.x64(spec.dtype)
    out = out_dir(args.out)

    def log(m):
        print(m, file=sys.stderr, flush=True)

    if spec.critical is not None:
        return _run_f50(args, spec, out, log)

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


def _run_f50(args, spec, out, log):
    """The critical-push tuning (``jaxbiped.study.tune.f50.run``) and its figure f50.png."""
    t0 = time.time()
    doc, files = f50.run(spec, out, method=args.method,
                         iterations=None if args.iterations is None else int(args.iterations),
                         learning_rate=args.lr, budget=None if args.walks is None else int(args.walks), log=log)
    files["figure"] = tuning.plot_f50(doc, out / "f50.png")
    log(f"done in {time.time() - t0:.1f} s")
    for f in files.values():
        print(f"wrote {f}")
