"""Tuning the critical push itself (``[objective] kind = "f50"``, docs/studies.md "Tuning the critical push",
docs/metrics.md section 11): maximize the ensembles' F50 over the training phases, by a smoothed gradient or
by CMA-ES on the same runs, reparametrization and walk count, then compare default and tuned gains on
held-out phases and members.

* ``PushSetF50``: the F50 of a push set at several gain points in one batch (``critical.bisect`` on every
  run of every point at once; one compiled program per number of points).
* ``tune_gradient``: Adam on the Gaussian-smoothed F50 objective. Its gradient is the antithetic estimate
  (1 / D) sum_d (J(z + s u_d) - J(z - s u_d)) / (2 s) u_d over D random directions u_d, the 2 D + 1 points in
  one batch with the same members (common random numbers). Why not the implicit gradient of the fall margin:
  on this walker the margin jumps at the critical push (docs/metrics.md section 11); ``gradient_check``
  records both.
* ``tune_cmaes``: CMA-ES (the ``cmaes`` package: small, numpy, ask/tell) on the same objective, until it has
  simulated its walk budget.
* ``evaluate``: held-out F50 per phase, paired by phase: the mean gain with a bootstrap interval over the
  phases, the exact sign-flip test's p, the worst phase.
"""
from __future__ import annotations

import itertools
import json
import math
import time
from pathlib import Path

import numpy as np

import jax.numpy as jnp
import optax
from cmaes import CMA

from jaxbiped.study.tune import critical
from jaxbiped.study.tune.heldout import write_tuned_params
from jaxbiped.study.tune.spec import CriticalObjective, PushSet, TuneSpec, gains, initial_z


class PushSetF50:
    """The F50 [N] of one push set at up to ``k`` gain points per call: the set's runs (``critical.runs``, the
    walk before each push simulated with the gains ``z_prefix``, default the spec's start) tiled k times,
    bisected together; ``walks`` counts the walks simulated."""

    def __init__(self, spec: TuneSpec, pset: PushSet, k, z_prefix=None):
        self.spec, self.pset, self.k = spec, pset, int(k)
        r = critical.runs(spec, pset.phases, pset.members, pset.seed, pset.cell, pset.angles, z_prefix)
        self.phases, self.angles = r.phases, r.angles  # (G, M), (G,): the groups (direction, phase)
        self.n = int(r.phases.size)
        self.params, self.states = critical.tiled(r.params, self.k), critical.tiled(r.states, self.k)
        self.margins = critical.make_margins(spec, r.params)
        self.walks = 0

    def __call__(self, Z):
        """(F50 (len(Z), G) [N] per group (push direction and phase), ``critical.Critical`` of the runs) at the
        gain points Z (<= k, n_params)."""
        Z = np.atleast_2d(np.asarray(Z))
        m = Z.shape[0]
        if m > self.k:
            raise ValueError(f"{m} gain points, at most {self.k}")
        Zp = np.concatenate([Z, np.repeat(Z[-1:], self.k - m, axis=0)])  # padded to the compiled batch
        ob = self.spec.critical
        dtype = np.float64 if self.spec.dtype == "float64" else np.float32
        crit = critical.bisect(self.margins, jnp.asarray(np.repeat(Zp, self.n, axis=0), dtype), self.params,
                               self.states, ob.lo, ob.hi, ob.tolerance)
        self.walks += crit.walks * m // self.k
        f = crit.force.reshape(self.k, self.n)[:m]
        return np.stack([critical.f50(fj, self.pset.members)[0] for fj in f]), crit


def aggregate(f, ob: CriticalObjective):
    """The objective [N] from the F50 per phase f (..., P): their mean, or the soft minimum
    -s ln(mean exp(-f / s)) with s = ``softmin_scale`` (between the minimum and the mean)."""
    f = np.asarray(f, float)
    if ob.aggregate == "mean":
        return f.mean(-1)
    s = ob.softmin_scale
    lo = f.min(-1, keepdims=True)
    return lo[..., 0] - s * np.log(np.mean(np.exp(-(f - lo) / s), axis=-1))


def _record(it, J, f, spec, z, walks, t0):
    return dict(iteration=it, J=float(J), f50=[float(x) for x in f], gains=gains(spec, z), walks=int(walks),
                wall_s=time.time() - t0)


def tune_gradient(spec: TuneSpec, iterations=None, learning_rate=None, log=print, seed=0):
    """Adam (optax) ascent on the smoothed objective from the spec's start gains. Returns (best z, history):
    z with the highest unperturbed objective among the iterates, and per iteration its J, F50 per phase,
    gains and the walks simulated so far."""
    ob = spec.critical
    n, D, s = len(spec.params), ob.directions, ob.smoothing
    ev = PushSetF50(spec, ob.train, 2 * D + 1)
    opt = optax.adam(learning_rate or spec.learning_rate)
    z = np.asarray(initial_z(spec), float)
    state = opt.init(jnp.asarray(z))
    rng = np.random.default_rng(seed)
    hist, best, t0 = [], (-math.inf, z), time.time()
    for it in range(int(iterations or spec.iterations) + 1):
        U = rng.standard_normal((D, n))
        Z = np.concatenate([z[None], z[None] + s * U, z[None] - s * U])
        f, _ = ev(Z)
        J = aggregate(f, ob)
        g = np.mean(((J[1:D + 1] - J[D + 1:]) / (2.0 * s))[:, None] * U, axis=0)
        hist.append(_record(it, J[0], f[0], spec, z, ev.walks, t0) | dict(grad=[float(x) for x in g]))
        log(f"it {it:3d}  J = {J[0]:.2f} N  (F50 {np.round(f[0], 1).tolist()})  |g| = {np.linalg.norm(g):.3g}  "
            f"walks {ev.walks}  [{time.time() - t0:.1f} s]")
        if J[0] > best[0]:
            best = (J[0], z.copy())
        upd, state = opt.update(jnp.asarray(-g), state, jnp.asarray(z))
        z = np.asarray(optax.apply_updates(jnp.asarray(z), upd), float)
    return best[1], hist


def gradient_walks(spec: TuneSpec, iterations=None):
    """The walks ``tune_gradient`` simulates: (iterations + 1) x (2 D + 1) points x the training runs x the
    bisection's probes."""
    ob = spec.critical
    runs = len(ob.train.angles or (0,)) * len(ob.train.phases) * ob.train.members
    return ((iterations or spec.iterations) + 1) * (2 * ob.directions + 1) * runs * (
        2 + critical.n_probes(ob.lo, ob.hi, ob.tolerance))


def population(n):
    """CMA-ES's default population for n parameters, 4 + floor(3 ln n) (Hansen's; ``cmaes.CMA``'s too)."""
    return 4 + int(3 * math.log(n))


def cmaes_search(objective, z0, sigma, budget, seed=0, log=print):
    """Maximize ``objective(Z (k, n)) -> (J (k,), walks so far)`` by CMA-ES (``cmaes.CMA``, population
    ``population(n)``) from z0 with step sigma, generation after generation until ``budget`` walks are spent.
    Returns (best z, history [{iteration, J, z, walks, best_J}]); entry 0 is z0 itself."""
    z0 = np.asarray(z0, float)
    es = CMA(mean=z0, sigma=sigma, seed=seed, population_size=population(z0.size))
    J, walks = objective(z0[None])
    best = (float(J[0]), z0)
    hist = [dict(iteration=0, J=best[0], z=z0, walks=int(walks), best_J=best[0])]
    for gen in itertools.count(1):
        if walks >= budget:
            break
        X = np.stack([es.ask() for _ in range(es.population_size)])
        J, walks = objective(X)
        es.tell([(x, -float(j)) for x, j in zip(X, J)])
        i = int(np.argmax(J))
        if J[i] > best[0]:
            best = (float(J[i]), X[i].copy())
        hist.append(dict(iteration=gen, J=float(J[i]), z=X[i], walks=int(walks), best_J=best[0]))
        log(f"gen {gen:3d}  best of {len(X)}: J = {J[i]:.2f} (so far {best[0]:.2f})  walks {walks}")
    return best[1], hist


def tune_cmaes(spec: TuneSpec, budget=None, log=print, seed=0):
    """CMA-ES (``cmaes_search``) maximizing the objective from the spec's start gains with step
    ``cmaes_sigma`` (in z), until ``budget`` walks (default: the spec's ``cmaes_walks``, or three times
    ``gradient_walks``) are simulated. Returns (best z, history)."""
    ob = spec.critical
    budget = int(budget or ob.cmaes_walks or 3 * gradient_walks(spec))
    ev = PushSetF50(spec, ob.train, population(len(spec.params)))
    t0, f_of = time.time(), {}

    def objective(Z):
        f, _ = ev(Z)
        for z, fz in zip(Z, f):
            f_of[z.tobytes()] = fz
        return aggregate(f, ob), ev.walks

    z, hist = cmaes_search(objective, initial_z(spec), ob.cmaes_sigma, budget, seed, log)
    hist = [_record(h["iteration"], h["J"], f_of[np.asarray(h["z"]).tobytes()], spec, h["z"], h["walks"], t0)
            | dict(best_J=h["best_J"]) for h in hist]
    return z, hist


def paired(default, tuned, seed=0, n_boot=10000):
    """The paired comparison of per-phase F50s (P,) [N]: mean gain, 95 % bootstrap interval over the phases,
    the two-sided sign-flip test's p of the mean gain (exact up to 16 phases, else from 20000 random sign
    patterns), worst phase."""
    d = np.asarray(tuned, float) - np.asarray(default, float)
    rng = np.random.default_rng(seed)
    boot = d[rng.integers(0, d.size, (n_boot, d.size))].mean(1)
    if d.size <= 16:  # every sign pattern: the exact p
        signs = np.array(list(itertools.product((-1.0, 1.0), repeat=d.size)))
        p = float(np.mean(np.abs((signs * d).mean(1)) >= abs(d.mean()) - 1e-12))
    else:  # random sign patterns, the observed one counted among them (p >= 1 / (n + 1))
        signs = rng.choice((-1.0, 1.0), (20000, d.size))
        p = float((np.sum(np.abs((signs * d).mean(1)) >= abs(d.mean()) - 1e-12) + 1) / (len(signs) + 1))
    return dict(mean_gain_N=float(d.mean()), ci_N=[float(x) for x in np.percentile(boot, [2.5, 97.5])], p=p,
                worst_phase_gain_N=float(d.min()), gains_N=[float(x) for x in d])


def evaluate(spec: TuneSpec, z_default, z_tuned, log=print):
    """Held-out F50 per phase with the default and the tuned gains (the same held-out members, each gain set
    from its own walk before the pushes):
    {phases, default_f50_N, tuned_f50_N, mean_gain_N, ci_N, p, worst_phase_gain_N, walks, the members'
    critical forces per phase, and how many runs lay outside the bisection's range}."""
    ho = spec.critical.heldout
    res = []
    for z in (z_default, z_tuned):  # each gain set from its own walk before the pushes
        ev = PushSetF50(spec, ho, 1, z_prefix=z)
        res.append(ev(np.asarray(z)[None]))
    f = np.concatenate([r[0] for r in res])
    force = np.concatenate([r[1].force for r in res])
    bracket = np.concatenate([r[1].bracket for r in res])
    runs = force.reshape(2, ev.phases.shape[0], ho.members)
    n_ph = len(ho.phases)
    out = dict(phases=[float(x) for x in np.tile(ho.phases, ev.phases.shape[0] // n_ph)],
               angles=[float(x) for x in ev.angles], members=ho.members, seed=ho.seed,
               default_f50_N=[float(x) for x in f[0]], tuned_f50_N=[float(x) for x in f[1]],
               **paired(f[0], f[1]), walks=sum(r[1].walks for r in res),
               default_members_N=runs[0].round(4).tolist(), tuned_members_N=runs[1].round(4).tolist(),
               out_of_range=int(np.sum(bracket != 0)))
    log(f"held-out ({ev.phases.shape[0]} groups of a direction and a phase x {ho.members} members): mean F50 "
        f"{f[0].mean():.2f} -> {f[1].mean():.2f} N, gain {out['mean_gain_N']:+.2f} N "
        f"[{out['ci_N'][0]:+.2f}, {out['ci_N'][1]:+.2f}], p = {out['p']:.3g}, "
        f"worst phase {out['worst_phase_gain_N']:+.2f} N")
    if out["out_of_range"]:
        log(f"warning: {out['out_of_range']} held-out runs fell at or stood beyond objective.range "
            f"[{spec.critical.lo:g}, {spec.critical.hi:g}] N: their critical force is clipped there; widen the range")
    return out


def gradient_check(spec: TuneSpec, z, n_params=3, n_phases=3, h=0.1, log=print):
    """The implicit gradient of each checked phase's median member against a central difference of its
    bisected critical force (the same member, z +- h, tolerance a fifth of the spec's), for the first
    ``n_params`` tuned gains and ``n_phases`` training phases spread over the list. Returns a list of {param,
    phase, ift, fd [N per the gain's SI unit], margin_at_lo, dG_dF [1/N]}: where the margin jumps at the
    critical push (margin_at_lo far from 0) the implicit gradient is not the boundary's."""
    ob = spec.critical
    tr = ob.train
    idx = np.unique(np.linspace(0, len(tr.phases) - 1, n_phases).round().astype(int))
    r = critical.runs(spec, [tr.phases[i] for i in idx], tr.members, tr.seed, tr.cell,
                      None if tr.angles is None else tr.angles[:1])
    k = min(n_params, len(spec.params))
    n = int(r.phases.size)
    dtype = np.float64 if spec.dtype == "float64" else np.float32
    z = np.asarray(z, float)
    pts = [z] + [z + sg * h * np.eye(len(z))[i] for i in range(k) for sg in (1.0, -1.0)]
    params, states = critical.tiled(r.params, len(pts)), critical.tiled(r.states, len(pts))
    margins = critical.make_margins(spec, r.params)
    crit = critical.bisect(margins, jnp.asarray(np.repeat(np.stack(pts), n, axis=0), dtype), params, states,
                           ob.lo, ob.hi, ob.tolerance / 5.0)
    F = crit.force.reshape(len(pts), n)
    _, med = critical.f50(F[0], tr.members)
    ift = critical.make_ift(spec, r.params)
    dF, dG, G = (np.asarray(a) for a in ift(jnp.asarray(np.repeat(z[None], n, axis=0), dtype),
                                            jnp.asarray(crit.lo[:n], dtype), r.params, r.states))
    u = 1.0 / (1.0 + np.exp(-z))
    out = []
    for i in range(k):
        p = spec.params[i]
        dv_dz = (p.hi - p.lo) * u[i] * (1.0 - u[i])  # the gain's SI change per unit z
        for j, m in enumerate(med):
            fd = (F[1 + 2 * i, m] - F[2 + 2 * i, m]) / (2.0 * h)
            out.append(dict(param=p.path, phase=float(r.phases.ravel()[m]), ift=float(dF[m, i] / dv_dz),
                            fd=float(fd / dv_dz), margin_at_lo=float(G[m]), dG_dF=float(dG[m])))
            log(f"gradient check {p.path} at phase {out[-1]['phase']:.3f}: implicit {out[-1]['ift']:+.4g}, "
                f"central difference {out[-1]['fd']:+.4g} N per unit (margin at the last survival "
                f"{out[-1]['margin_at_lo']:.3f}, dG/dF {out[-1]['dG_dF']:+.3g} 1/N)")
    return out


METHODS = ("gradient", "cmaes")


def run(spec: TuneSpec, out_dir, method="gradient", iterations=None, learning_rate=None, budget=None, check=True,
        log=print):
    """Tune with ``method`` (``tune_gradient`` or ``tune_cmaes``), evaluate on the held-out set and, with
    check, record ``gradient_check`` at the start gains; write out_dir/tuned_params.toml, history.json and
    evaluation.json (``method``, ``objective``, ``walks`` of the tuning, ``wall_s``, ``heldout``,
    ``gradient_check``). Returns (evaluation document, {name: path})."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    ob = spec.critical
    z0 = np.asarray(initial_z(spec), float)
    log(f"tune {spec.name!r} ({method}): F50 over {len(ob.train.angles or (0,))} direction(s) x "
        f"{len(ob.train.phases)} phases x {ob.train.members} members, "
        f"{ob.aggregate}, bisection over {ob.lo:g}-{ob.hi:g} N to {ob.tolerance:g} N")
    if method == "gradient":
        z, hist = tune_gradient(spec, iterations, learning_rate, log)
    else:
        z, hist = tune_cmaes(spec, budget, log)
    t_tune = time.time() - t0
    held = evaluate(spec, z0, z, log)
    checks = gradient_check(spec, z0, log=log) if check else []
    J = [h["J"] for h in hist]
    doc = dict(method=method, spec=spec.name,
               objective=dict(kind="f50", aggregate=ob.aggregate, softmin_scale_N=ob.softmin_scale,
                              range_N=[ob.lo, ob.hi], tolerance_N=ob.tolerance, smoothing=ob.smoothing,
                              directions=ob.directions, train_phases=list(ob.train.phases),
                              train_angles=None if ob.train.angles is None else list(ob.train.angles),
                              train_members=ob.train.members, train_seed=ob.train.seed),
               walks=int(hist[-1]["walks"]), wall_s=dict(tuning=t_tune, total=time.time() - t0),
               default_gains=gains(spec, z0), tuned_gains=gains(spec, z),
               train=dict(default_J_N=J[0], best_J_N=float(max(J)), history_J_N=J,
                          history_walks=[h["walks"] for h in hist]),
               heldout=held, gradient_check=checks)
    files = dict(params=write_tuned_params(out_dir / "tuned_params.toml", spec, gains(spec, z),
                                           dict(tool="jaxbiped tune", spec=spec.name, method=method,
                                                objective="f50", walks=int(hist[-1]["walks"]),
                                                heldout_mean_gain_N=held["mean_gain_N"])),
                 history=out_dir / "history.json", evaluation=out_dir / "evaluation.json")
    files["history"].write_text(json.dumps(dict(history=hist), indent=1) + "\n")
    files["evaluation"].write_text(json.dumps(doc, indent=1) + "\n")
    return doc, files
