"""Gradient-based tuning of the compensator's gains through the closed-loop walk (optax).

``jaxbiped tune SPEC --out DIR`` (spec format: ``sweeps/tune.toml``) minimizes a smooth surrogate of "the push
did not endanger the walk" over a batch of pushes, by gradient descent on the gains of the strategy the spec
switches on (the paper compensator's ``comp.d0``, ``comp.ds``, ``comp.amax``, ``comp.t_return``,
``comp.h_max``; the DCM gain; the capture step's gains), differentiating through ``pipeline.step``: contact,
controller, compensator state machine and integrator. Then it runs the held-out pushes with the default and
the tuned gains.

Modules: ``spec`` (the spec, the tunable gains, the reparametrization value = lo + (hi - lo) sigmoid(z)),
``objective`` (the surrogate cost over a window around each push, the walk before it), ``train`` (the
optimizer, the jitted update, the loop), ``heldout`` (the held-out sweeps, their summaries and paired test,
the parameter file of the tuned gains).

What the gradient can and cannot see (measured; docs/studies.md, "Tuning the compensator", and
docs/results.md section 8): J
is piecewise smooth in the gains, with a jump (~0.17 for 24 runs) wherever a run starts or stops falling.
Automatic differentiation gives the exact derivative of the smooth pieces (checked against central
differences in float64); it does not see the jumps.

This package computes and saves (tuned_params.toml, history.json, evaluation.json); the figures
(objective.png, stability_map.png) are drawn by the CLI's tune command from what ``optimize`` and
``evaluate`` return (``jaxbiped.plots.tuning``).
"""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

from jaxbiped.study.tune.heldout import (evaluation, heldout_sweeps, log_evaluation, paired_heldout, summarize,
                                         train_points, write_tuned_params)
from jaxbiped.study.tune.objective import (freeze_test, make_run_objective, prefix_states, step_cost, window_cost,
                                           window_observer)
from jaxbiped.study.tune.spec import (DCM_GAINS, OPTIMIZERS, PAPER_GAINS, STEP_GAINS, TERMS, TUNABLE, Objective,
                                      TunedParam, TuneSpec, apply_values, batch_params, gains, initial_z,
                                      load_tune_spec, parse_tune_spec, sweep_spec, term_weights, values_from_z,
                                      with_grad)
from jaxbiped.study.tune.train import StepInfo, TuneResult, make_optimizer, make_train_step, tune

__all__ = ["DCM_GAINS", "OPTIMIZERS", "PAPER_GAINS", "STEP_GAINS", "TERMS", "TUNABLE", "Evaluated", "Objective",
           "StepInfo", "Tuned", "TunedParam", "TuneResult", "TuneSpec", "apply_values", "batch_params",
           "evaluate", "evaluation", "freeze_test", "gains", "heldout_sweeps", "initial_z", "load_tune_spec",
           "log_evaluation", "make_optimizer", "make_run_objective", "make_train_step", "optimize",
           "paired_heldout", "parse_tune_spec", "prefix_states", "run", "step_cost", "summarize", "sweep_spec",
           "term_weights", "train_points", "tune", "values_from_z", "window_cost", "window_observer", "with_grad",
           "write_tuned_params"]


@dataclasses.dataclass
class Tuned:
    """What ``optimize`` returns: the spec it ran (gradient sources applied), the ``TuneResult``, the files it
    wrote {"params": tuned_params.toml, "history": history.json}, and its start (time.time(), for the total
    wall time of the evaluation)."""

    spec: TuneSpec
    result: TuneResult
    files: dict
    t0: float


@dataclasses.dataclass
class Evaluated:
    """What ``evaluate`` returns: the evaluation.json document and its path, the two held-out sweeps' results
    (xarray Datasets, default and tuned gains), and the training pushes (``train_points``) for the map."""

    doc: dict
    path: Path
    ds_default: object
    ds_tuned: object
    train_points: tuple | None


def optimize(spec: TuneSpec, out_dir, iterations=None, learning_rate=None, optimizer=None, grad=None, log=print):
    """Optimize the gains on the training pushes (``tune``), then write out_dir/tuned_params.toml (a parameter
    file for ``--params``) and out_dir/history.json. grad: override every parameter's gradient source ("ad" |
    "fd", see ``with_grad``). Returns a ``Tuned``."""
    if grad is not None:
        spec = with_grad(spec, grad)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    res = tune(spec, iterations, learning_rate, optimizer, log)
    meta = dict(tool="jaxbiped tune", spec=spec.name, optimizer=optimizer or spec.optimizer,
                learning_rate=learning_rate or spec.learning_rate, iterations=len(res.history) - 1,
                best_iteration=res.best_iteration, objective_start=res.history[0]["J"],
                objective_best=res.history[res.best_iteration]["J"],
                gradients=", ".join(f"{p.path} {p.grad}" for p in spec.params),
                note="tuned gains with the spec's comp.* defaults (the strategy they belong to); apply on top of the "
                     "spec's [defaults]")
    files = dict(params=write_tuned_params(out_dir / "tuned_params.toml", spec, res.gains, meta),
                 history=out_dir / "history.json")
    files["history"].write_text(json.dumps(dict(history=res.history, default_gains=res.default_gains,
                                                tuned_gains=res.gains, best_iteration=res.best_iteration,
                                                tune_wall_s=res.wall_s), indent=1) + "\n")
    log(f"tuning: {res.wall_s:.1f} s; best iteration {res.best_iteration}: J {res.history[0]['J']:.5f} -> "
        f"{res.history[res.best_iteration]['J']:.5f}; wrote {files['params']}")
    return Tuned(spec, res, files, t0)


def evaluate(tuned: Tuned, out_dir, log=print):
    """Run the held-out pushes with the default and the tuned gains (``heldout_sweeps``: out_dir/heldout_*.zarr)
    and write out_dir/evaluation.json (``evaluation``). Returns an ``Evaluated``."""
    out_dir = Path(out_dir)
    spec, res = tuned.spec, tuned.result
    ds_d, ds_t = heldout_sweeps(spec, res.gains, out_dir, log)
    ev = evaluation(spec, res.default_gains, res.gains, ds_d, ds_t,
                    dict(tuning=res.wall_s, total=time.time() - tuned.t0))
    path = out_dir / "evaluation.json"
    path.write_text(json.dumps(ev, indent=1) + "\n")
    return Evaluated(ev, path, ds_d, ds_t, train_points(spec))


def run(spec: TuneSpec, out_dir, iterations=None, learning_rate=None, optimizer=None, heldout=True, grad=None,
        log=print):
    """Optimize and write tuned_params.toml and history.json (``optimize``), then, with heldout, the held-out
    evaluation.json (``evaluate``, its lines logged). No figures. Returns {name: path} of the files written."""
    tuned = optimize(spec, out_dir, iterations, learning_rate, optimizer, grad, log)
    files = dict(tuned.files)
    if heldout:
        ev = evaluate(tuned, out_dir, log)
        files["evaluation"] = ev.path
        log_evaluation(ev.doc, log)
    log(f"done in {time.time() - tuned.t0:.1f} s")
    return files
