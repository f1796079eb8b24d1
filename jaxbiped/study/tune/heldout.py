"""The tuned gains against the default ones on held-out pushes: two sweeps (``heldout_sweeps``), their
summaries (``summarize``), the paired test (``paired_heldout``), the evaluation document (``evaluation``), and
the tuned gains as a parameter file (``write_tuned_params``)."""
from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np

from jaxbiped.study import paths, runner, stats
from jaxbiped.study import spec as sweep_specs
from jaxbiped.study.tune.spec import TuneSpec, sweep_spec


def heldout_sweeps(spec: TuneSpec, tuned_values: dict, out_dir: Path, log=print):
    """Run the held-out pushes with the default and the tuned gains as two sweeps (``runner.run_sweep``) into
    out_dir/heldout_{default,tuned}.zarr (replaced if present). Returns (ds_default, ds_tuned)."""
    res = []
    for label, extra in (("default", {}), ("tuned", tuned_values)):
        path = out_dir / f"heldout_{label}.zarr"
        if path.exists():
            shutil.rmtree(path)
        s = sweep_spec(spec, "heldout", {**spec.defaults, **extra}, name=f"{spec.name}-heldout-{label}")
        t = time.time()
        ds = runner.run_sweep(s, path, progress=False)
        log(f"held-out {label}: {s.n_runs} walks of {s.duration:g} s in {time.time() - t:.1f} s -> {path}")
        res.append(ds)
    return res


def summarize(ds):
    """Success (its n and Wilson 95 % interval; a diverged run is neither a success nor a failure, so it leaves
    n), min ZMP margin and base rise of a held-out sweep (SI units)."""
    succ = np.asarray(ds["success"].values, bool)
    div = np.asarray(ds["diverged"].values, bool)
    ok = succ.ravel()
    marg = np.asarray(ds["min_margin_m"].values, float).ravel()
    rise = np.asarray(ds["base_rise_max_m"].values, float).ravel()
    fin = ok & np.isfinite(marg)
    forces = np.asarray(ds["push.force"].values, float)
    k, n = stats.cell_counts(ok, div.ravel())
    _, lo, hi = stats.wilson(k, n)
    f_ax = ds["success"].dims.index("push.force")
    k_f, n_f = stats.cell_counts(np.moveaxis(succ, f_ax, 0).reshape(len(forces), -1),
                                 np.moveaxis(div, f_ax, 0).reshape(len(forces), -1))

    def stat(f, a, m):
        return float(f(a[m])) if np.any(m) else None

    return dict(
        n_runs=int(n), success_fraction=float(k / n) if n else None, success_ci95=[float(lo), float(hi)],
        n_diverged=int(div.sum()),
        min_margin_m=dict(mean_over_survivors=stat(np.mean, marg, fin), worst_over_survivors=stat(np.min, marg, fin)),
        base_rise_max_m=dict(mean_over_survivors=stat(np.mean, rise, ok), max_over_survivors=stat(np.max, rise, ok)),
        success_by_force={f"{f:g}": (float(a / b) if b else None) for f, a, b in zip(forces, k_f, n_f)})


def paired_heldout(ds_default, ds_tuned):
    """The tuned gains against the default ones on the same held-out pushes (run by run, docs/metrics.md
    section 10): the exact McNemar test on the discordant pairs (pairs where either run diverged are left out)."""
    a = np.asarray(ds_default["success"].values, bool).ravel()
    b = np.asarray(ds_tuned["success"].values, bool).ravel()
    keep = ~(np.asarray(ds_default["diverged"].values, bool).ravel() | np.asarray(ds_tuned["diverged"].values,
                                                                                  bool).ravel())
    only_default, only_tuned, p = stats.mcnemar(a[keep], b[keep])
    return dict(n_pairs=int(keep.sum()), only_default=int(only_default), only_tuned=int(only_tuned),
                difference=float(b[keep].mean() - a[keep].mean()) if keep.any() else None, mcnemar_p=float(p))


def write_tuned_params(path, spec: TuneSpec, tuned: dict, meta: dict):
    """Write the tuned gains (with the spec's numeric comp.* defaults, e.g. kind and order, so that the file alone
    selects the tuned compensator) as a parameter file for ``--params`` (``paths.write_params_file``). meta
    values must be numbers or strings (TOML scalars); anything else is written as its str()."""
    values = {**{k: v for k, v in spec.defaults.items() if k.startswith("comp.") and not isinstance(v, str)},
              **tuned}
    meta = {k: (v if isinstance(v, (int, float, str)) and not isinstance(v, bool) else str(v))
            for k, v in meta.items()}
    paths.write_params_file(path, values, meta)
    return Path(path)


def train_points(spec: TuneSpec):
    """(forces [N], phases) of the training pushes, each (n_train,), for the held-out map's markers; None if the
    training set does not vary push.phase."""
    s = sweep_spec(spec, "train")
    cols = sweep_specs.point_table(s)
    if "push.phase" not in cols:
        return None
    return np.asarray(cols["push.force"], float), np.asarray(cols["push.phase"], float)


DEFINITIONS = ("success = not fell and not diverged (metrics.evaluate over the whole walk); "
               "min_margin_m: per run, smallest ZMP distance to the support polygon's edge in "
               "single support within [push start, push end + 1 s]; base_rise_max_m: per run, "
               "largest base height above the nominal in that window; both over surviving runs")


def evaluation(spec: TuneSpec, default_gains, tuned_gains, ds_default, ds_tuned, wall_s):
    """The evaluation.json document: per gain set its gains and held-out summary (``summarize``), the paired
    comparison (``paired_heldout``), the push sets, the definitions and wall_s {tuning, total} [s]."""
    return dict(default=dict(gains=default_gains, **summarize(ds_default)),
                tuned=dict(gains=tuned_gains, **summarize(ds_tuned)),
                paired=paired_heldout(ds_default, ds_tuned),
                heldout_pushes={k: list(map(float, v)) for k, v in spec.heldout.items()},
                train_pushes={k: list(map(float, v)) for k, v in spec.train.items()},
                definitions=DEFINITIONS, wall_s=wall_s)


def log_evaluation(ev, log=print):
    """The evaluation's lines: success, margin and rise per gain set, then the paired comparison."""
    for lab in ("default", "tuned"):
        e = ev[lab]
        mm = e["min_margin_m"]["mean_over_survivors"]
        br = e["base_rise_max_m"]["mean_over_survivors"]
        log(f"held-out {lab:8s}: success {e['success_fraction']:.3f} (n = {e['n_runs']}, 95 % "
            f"[{e['success_ci95'][0]:.3f}, {e['success_ci95'][1]:.3f}]), min margin (mean over survivors) "
            f"{'-' if mm is None else f'{100 * mm:.2f} cm'}, base rise (mean) {'-' if br is None else f'{100 * br:.2f} cm'}")
    pr = ev["paired"]
    log(f"held-out tuned vs default on the same {pr['n_pairs']} pushes: {pr['only_tuned']} survived only with the "
        f"tuned gains, {pr['only_default']} only with the default; exact McNemar p = {pr['mcnemar_p']:.3g}")
