"""Mean first-passage time: long walks under random pushes, the expected number of steps before a fall
(Byl and Tedrake, IJRR 2009), per compensator setting, on the same push sequences (``jaxbiped mfpt``;
docs/metrics.md section 9).

The walk runs in segments of one gait step T (the walk's steps start at t0 = t_hold + t_start). In each
step a push arrives with probability p = 1 - exp(-rate T), the probability that a Poisson process of the
given rate has an arrival in it; it then starts at a uniform time in the step and ends inside it (at most one
push per step: the discrete-time version of the Poisson process, exact in the limit rate T -> 0). Its
force, duration and angle are drawn uniformly from the spec's ranges (a negative force pushes from the
front). The draws are seeded and belong to the walk (the ensemble member): every compensator setting meets
the same sequence. Between segments only the push parameters change; a walk that fell stays frozen
(``metrics.observer``), and its steps walked are those it completed, floor((t_fall - t0) / T). Walks that
survive the horizon are right-censored: the MFPT comes from the exponential estimate with its chi-square interval
(``stats.mfpt``), the survival curve from Kaplan-Meier (``stats.kaplan_meier``); each setting is compared
with the first on the same sequences by the exact sign test on the steps walked and McNemar on survival.
The study checkpoints every few steps (``_Checkpoint``): killed and run again on the same folder, it goes on.

Spec: a sweep file whose axes are compensator settings (``comp.*``), with an [mfpt] table::

    [mfpt]  walks (per setting), horizon_steps, rate [1/s], force = [lo, hi] [N], duration = [lo, hi] [s],
            angle = [lo, hi] [rad] (default [0, 0])
"""
from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxbiped import engine, metrics, pipeline
from jaxbiped.errors import SpecError
from jaxbiped.study import runner, stats, validate
from jaxbiped.study.paths import read_toml, set_path
from jaxbiped.study.spec import Spec, build_params, parse_spec, point_table
from jaxbiped.study.validate import number

FIELDS = ("walks", "horizon_steps", "rate", "force", "duration", "angle")


@dataclasses.dataclass
class MfptSpec:
    """A parsed [mfpt] study: the sweep ``Spec`` of its settings (``ensemble_n`` = walks) and the push
    process (SI)."""

    spec: Spec
    horizon_steps: int
    rate: float  # [1/s]
    force: tuple  # [N] (lo, hi)
    duration: tuple  # [s]
    angle: tuple  # [rad]


def _range(name, v, default=None, positive=False):
    if v is None and default is not None:
        return default
    if not (isinstance(v, list) and len(v) == 2):
        raise SpecError(f"mfpt.{name} must be [lo, hi], got {v!r}")
    lo, hi = (number(f"mfpt.{name}", x) for x in v)
    if hi < lo:
        raise SpecError(f"mfpt.{name} is reversed: {v!r}")
    if positive and lo <= 0:
        raise SpecError(f"mfpt.{name} must be > 0, got {v!r}")
    return float(lo), float(hi)


def parse_mfpt(d, text, params) -> MfptSpec:
    """An ``MfptSpec`` from the parsed TOML ``d``. Raises SpecError (one line) on any problem."""
    if "mfpt" not in d or not isinstance(d["mfpt"], dict):
        raise SpecError("the spec has no [mfpt] table (walks, horizon_steps, rate, force, duration)")
    m = d["mfpt"]
    for k in m:
        if k not in FIELDS:
            raise SpecError(f"unknown field mfpt.{k} (allowed: {', '.join(FIELDS)})")
    for k in ("ensemble", "boundary"):
        if k in d:
            raise SpecError(f"[{k}] does not apply to an mfpt study (walks per setting: mfpt.walks)")
    walks = int(number("mfpt.walks", m.get("walks", 32), positive=True, integer=True))
    horizon = int(number("mfpt.horizon_steps", m.get("horizon_steps", 100), positive=True, integer=True))
    rate = number("mfpt.rate", m.get("rate", 0.2), positive=True)
    rest = {k: v for k, v in d.items() if k != "mfpt"}
    rest["ensemble"] = {"n": walks, "paired": [a["name"] for a in rest.get("axis", []) if isinstance(a, dict)
                                                and "name" in a]}
    if not rest.get("axis"):
        rest["axis"] = [{"name": "comp.variant", "values": ["none"]}]
    spec = parse_spec(rest, text, params)
    bad = [a.path for a in spec.axes if not a.path.startswith("comp.")]
    if bad:
        raise SpecError(f"an mfpt study's axes are compensator settings (comp.*); {bad[0]!r} is not")
    if spec.mode != "grid":
        raise SpecError("an mfpt study needs sweep.mode = 'grid'")
    ignored = [k for k in ("warm_start", "duration", "cycle_step", "chunk_size") if k in d.get("sweep", {})]
    if ignored:
        raise SpecError(f"sweep.{ignored[0]} does not apply to an mfpt study (it walks from standing for "
                        f"mfpt.horizon_steps steps, all walks in one batch)")
    ms = MfptSpec(spec, horizon, float(rate), _range("force", m.get("force")),
                  _range("duration", m.get("duration"), positive=True), _range("angle", m.get("angle"), (0.0, 0.0)))
    T = float(params.gait.T)
    if ms.duration[1] + 0.02 > T:
        raise SpecError(f"mfpt.duration's upper end {ms.duration[1]:g} s must leave 20 ms of the gait step "
                        f"T = {T:g} s (one push per step)")
    validate.check_size((horizon * spec.n_runs,), what="mfpt walks x steps")
    return ms


def load_mfpt(path) -> MfptSpec:
    d, text = read_toml(path, "mfpt spec")
    return parse_mfpt(d, text, pipeline.default_params())


def draws(ms: MfptSpec, T):
    """The push sequence of every walk (member): dict of (walks, horizon_steps) arrays: occurs (bool), offset
    [s] of the start in its step, force [N], duration [s], angle [rad]. Seeded by the spec's seed."""
    rng = np.random.default_rng([ms.spec.seed, 7])
    shape = (ms.spec.ensemble_n, ms.horizon_steps)
    p = 1.0 - math.exp(-ms.rate * T)
    occurs = rng.random(shape) < p
    duration = rng.uniform(*ms.duration, shape)
    ramp = 0.01  # the push's C1 edges stay inside the step
    offset = ramp + rng.random(shape) * (T - duration - 2 * ramp)
    return dict(occurs=occurs, offset=offset, force=rng.uniform(*ms.force, shape), duration=duration,
                angle=rng.uniform(*ms.angle, shape), p_step=p)


def run_mfpt(ms: MfptSpec, out_dir, progress=True, n_devices=None):
    """Simulate the study; write ``out_dir/mfpt.json`` (per setting: the MFPT in steps and seconds with its
    interval, falls, walks, the survival curve; and each setting against the first on the same sequences) and
    return it."""
    spec = ms.spec
    try:
        engine.require_x64(spec.dtype)
    except ValueError as e:
        raise SpecError(f"sweep.dtype = 'float64': {e}")
    t_start = time.time()
    cols = point_table(spec)
    params = build_params(spec, cols, slice(None))
    T = float(np.asarray(params.gait.T).ravel()[0])
    t0 = float(np.asarray(params.gait.t_hold).ravel()[0] + np.asarray(params.gait.t_start).ravel()[0])
    params = set_path(params, "walk_steps", np.full(spec.n_runs, ms.horizon_steps + 2.0))
    validate.check(jax.tree_util.tree_map(np.asarray, params), spec.dt, duration=None)
    dr = draws(ms, T)
    member = np.arange(spec.n_runs) % spec.ensemble_n
    n_dev = len(jax.local_devices()) if n_devices is None else n_devices
    pad_to = engine.padded_batch(spec.n_runs, n_dev)
    dtype = jnp.float64 if spec.dtype == "float64" else jnp.float32
    options = runner.step_options(params)  # the code the runs use, no more
    step = pipeline.StepConfig(dt=spec.dt, **options)
    lead = pipeline.Config(step, n_steps=int(round(t0 / spec.dt)), record_every=1)
    seg = pipeline.Config(step, n_steps=int(round(T / spec.dt)), record_every=1)
    state = jax.vmap(lambda p: pipeline.initial_state(lead, p))(params)
    params = engine.pad_rows(params, pad_to)
    state = engine.pad_rows(state, pad_to)
    fell = np.zeros(spec.n_runs, bool)
    diverged = np.zeros(spec.n_runs, bool)
    t_fall = np.full(spec.n_runs, np.inf)

    def run(cfg, p, s):
        s, acc = engine.segment(cfg, metrics.observer, n_dev)(p, s)
        return s, acc.m

    ckpt = _Checkpoint(Path(out_dir) / "mfpt_state.npz", spec.text + repr(sorted(spec.defaults.items())))
    first, saved = ckpt.load(state)
    if saved is None:
        quiet = lambda p: set_path(p, "push.force", np.zeros(pad_to))  # noqa: E731
        state, m = run(lead, pipeline.canonical(quiet(params), dtype), state)  # standing up to the first step
    else:
        state, fell, diverged, t_fall = saved
        if progress:
            print(f"resuming at step {first} of {ms.horizon_steps} from {ckpt.path}", file=sys.stderr)
    t_sim = time.time()
    for k in range(first, ms.horizon_steps):
        rows = lambda a: np.asarray(engine.pad_rows(a[member, k], pad_to))  # noqa: E731
        p = set_path(params, "push.force", rows(np.where(dr["occurs"], dr["force"], 0.0)))
        p = set_path(p, "push.start", t0 + k * T + rows(dr["offset"]))
        p = set_path(p, "push.duration", rows(dr["duration"]))
        p = set_path(p, "push.angle", rows(dr["angle"]))
        state, m = run(seg, pipeline.canonical(p, dtype), state)
        new_fell = np.asarray(m.fell)[: spec.n_runs] & ~fell & ~diverged
        new_div = np.asarray(m.diverged)[: spec.n_runs] & ~fell & ~diverged
        t_fall = np.where(new_fell | new_div, np.asarray(m.t_fall)[: spec.n_runs], t_fall)
        fell |= new_fell
        diverged |= new_div
        if (k + 1) % CHECKPOINT_EVERY == 0:
            ckpt.save(k + 1, state, fell, diverged, t_fall)
        if progress and (k + 1) % 10 == 0:
            print(f"\rstep {k + 1}/{ms.horizon_steps}: {int(fell.sum())} of {spec.n_runs} walks fell "
                  f"({time.time() - t_sim:.0f} s)", end="", file=sys.stderr, flush=True)
        if (fell | diverged).all():
            break
    if progress:
        print(file=sys.stderr)
    steps = np.where(fell, np.floor((t_fall - t0) / T), float(ms.horizon_steps))  # steps completed
    steps = np.where(diverged, np.nan, steps)
    res = summarize(ms, cols, steps, fell, diverged, dr["p_step"], T)
    res["meta"].update(wall_s=time.time() - t_start, dtype=spec.dtype, jax_version=jax.__version__)
    Path(out_dir, "mfpt.json").write_text(json.dumps(res, indent=1) + "\n")
    return res


CHECKPOINT_EVERY = 5  # steps between checkpoints


class _Checkpoint:
    """The study's state after a whole number of steps (every walk's state, falls, fall times), in ``path``
    (npz, with the spec's text), written atomically every ``CHECKPOINT_EVERY`` steps: a killed study, run again
    on the same folder, goes on from the last checkpoint (the push draws are seeded, so the result is the
    same). A checkpoint of another spec is ignored and replaced."""

    def __init__(self, path, text):
        self.path, self.text = Path(path), text

    def load(self, like_state):
        """(first step, (state, fell, diverged, t_fall)) from the checkpoint, or (0, None)."""
        if not self.path.exists():
            return 0, None
        try:
            z = np.load(self.path, allow_pickle=False)
            if str(z["text"]) != self.text:
                return 0, None
            leaves, tree = jax.tree_util.tree_flatten(like_state)
            new = [jnp.asarray(z[f"s{i}"], dtype=leaf.dtype) for i, leaf in enumerate(leaves)]
            if any(a.shape != leaf.shape for a, leaf in zip(new, leaves)):
                return 0, None
            return int(z["step"]), (jax.tree_util.tree_unflatten(tree, new), z["fell"].copy(),
                                    z["diverged"].copy(), z["t_fall"].copy())
        except (OSError, KeyError, ValueError):
            return 0, None

    def save(self, step, state, fell, diverged, t_fall):
        leaves = {f"s{i}": np.asarray(x) for i, x in enumerate(jax.tree_util.tree_leaves(state))}
        tmp = self.path.with_suffix(".tmp.npz")
        np.savez(tmp, text=np.asarray(self.text), step=np.asarray(step), fell=fell, diverged=diverged,
                 t_fall=t_fall, **leaves)
        tmp.replace(self.path)  # atomic: a kill mid-write leaves the previous checkpoint


def summarize(ms: MfptSpec, cols, steps, fell, diverged, p_step, T):
    """The per-setting results of walks with ``steps`` to the fall or the horizon (NaN: diverged, left out)."""
    spec = ms.spec
    m = spec.ensemble_n
    settings = []
    first = None
    for g in range(spec.n_runs // m):
        sl = slice(g * m, (g + 1) * m)
        ok = ~diverged[sl]
        st, fl = steps[sl][ok], fell[sl][ok]
        est = stats.mfpt(st, fl)
        t, S, lo, hi = stats.kaplan_meier(st, fl)
        rec = {a.path: (str(cols[a.path][g * m]) if a.si is None else float(cols[a.path][g * m])) for a in spec.axes}
        inf = lambda x: None if not math.isfinite(x) else float(x)  # noqa: E731
        rec.update(walks=int(ok.sum()), falls=int(fl.sum()), diverged=int((~ok).sum()),
                   mfpt_steps=inf(est["mfpt"]), mfpt_low_steps=inf(est["lower"]), mfpt_high_steps=inf(est["upper"]),
                   mfpt_s=inf(est["mfpt"] * T), exposure_steps=float(est["exposure"]),
                   survival=dict(steps=t.tolist(), S=S.tolist(), lower=lo.tolist(), upper=hi.tolist()),
                   steps_walked=[None if not math.isfinite(x) else float(x) for x in steps[sl]])
        if first is None:
            first = (rec, sl)
        else:
            both = ~diverged[sl] & ~diverged[first[1]]
            a_only, b_only, p = stats.mcnemar(~fell[first[1]][both], ~fell[sl][both])
            sa, sb = steps[first[1]][both], steps[sl][both]
            a_longer, b_longer, p_sign = stats.mcnemar(sa > sb, sb > sa)  # exact sign test on the pairs
            rec["vs_first"] = dict(n_pairs=int(both.sum()), survived_only_first=int(a_only),
                                   survived_only_this=int(b_only), p=float(p), longer_first=int(a_longer),
                                   longer_this=int(b_longer), p_sign=float(p_sign))
        settings.append(rec)
    meta = dict(name=spec.name, horizon_steps=ms.horizon_steps, rate_per_s=ms.rate, p_push_per_step=p_step,
                step_s=T, force_N=list(ms.force), duration_s=list(ms.duration), angle_rad=list(ms.angle),
                walks_per_setting=m)
    return dict(meta=meta, settings=settings)


def summary(res):
    """The text the CLI prints."""
    mt = res["meta"]
    lines = [f"{mt['walks_per_setting']} walks per setting, {mt['horizon_steps']} steps each; a push in a step with "
             f"probability {mt['p_push_per_step']:.3f} (rate {mt['rate_per_s']:g}/s), force "
             f"{mt['force_N'][0]:g}..{mt['force_N'][1]:g} N, duration {mt['duration_s'][0]:g}.."
             f"{mt['duration_s'][1]:g} s; MFPT from the exponential estimate with its 95 % interval (survivors "
             f"censored at the horizon)"]
    fmt = lambda x: "inf" if x is None else f"{x:.1f}"  # noqa: E731
    for r in res["settings"]:
        name = ", ".join(f"{k} = {v}" for k, v in r.items() if k.startswith("comp."))
        line = (f"  {name}: MFPT {fmt(r['mfpt_steps'])} steps [{fmt(r['mfpt_low_steps'])}, {fmt(r['mfpt_high_steps'])}]"
                f"; {r['falls']} of {r['walks']} walks fell")
        if "vs_first" in r:
            v = r["vs_first"]
            line += (f"; vs the first (same pushes): walked longer in {v['longer_this']} sequences, shorter in "
                     f"{v['longer_first']} (sign test p = {v['p_sign']:.3g}); survived the horizon only with this "
                     f"one {v['survived_only_this']}, only with the first {v['survived_only_first']} "
                     f"(McNemar p = {v['p']:.3g})")
        lines.append(line)
    lines.append(f"done in {mt['wall_s']:.1f} s")
    return "\n".join(lines)
