"""The paper's simulation study (Sec. 5, Figs. 4-8): five cases in one vmapped batch, metrics, figures, report.

Cases (``CASES``): ``nominal`` (no push, no compensator), then a push from behind at the base centre
(``PUSH_FORCE`` = 15 N, t = 1.8-2.0 s) with no compensator (``push_none``), the paper's f(d) compensator with a
cubic (``push_cubic``) or quintic (``push_quintic``) return path, and the earlier method of ref. [9]
(``push_ref9``). The compensator's kind and order are data (``compensator.Compensator``), so the five cases are
one ``vmap`` of one jitted function, each case simulated once (``pipeline.simulate``): the time series every
``record_every`` steps and the per-run metrics (``metrics.observer``, every step, its definitions as they are).

The walk has ``WALK_STEPS`` = 4 steps and ends at t_hold + t_start + 4 T = 5.2 s. The simulation stops there:
the stop transition after the last step is not part of the paper's study.

Derived here from the time series (numpy, output side only):

* ``zmp_settle_s``: the time from the start of the return (first sample with comp_mode == 2) until the ZMP
  deviation d of the support foot stays within ``SETTLE_BAND_M`` of the nominal walk's d at the same time, for
  the rest of the simulation. Compared only at samples where both runs are in single support after the load
  transfer (the compensator's gate ``ss``): in double support d is the rolling rear foot's ZMP, which moves to
  its toe by design, and the two runs switch support a few ms apart. 0 when the band is never left after the
  return starts; null when no return happened. ``zmp_settle_2mm_s`` is the same with a 2 mm band (how much the
  answer depends on the band), ``zmp_settle_after_push_s`` the same measured from the end of the push (defined
  for every pushed case, the uncompensated one included), ``zmp_dev_rms_m`` the RMS of that deviation over the
  same samples in the second after the return starts.
"""
from __future__ import annotations

import dataclasses
import json
import time
import functools
from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np

from jaxbiped import engine, metrics, pipeline
from jaxbiped.physics import kinematics
from jaxbiped.study import paths
from jaxbiped.study.variants import VARIANTS, with_variant

CASES = ("nominal", "push_none", "push_cubic", "push_quintic", "push_ref9")
# name: (push force [N], compensator variant of jaxbiped.study.variants.VARIANTS)
CASE_SPEC = {
    "nominal": (0.0, "none"),
    "push_none": (15.0, "none"),
    "push_cubic": (15.0, "cubic"),
    "push_quintic": (15.0, "quintic"),
    "push_ref9": (15.0, "ref9"),
}
PUSH_FORCE = 15.0  # [N], from behind (angle 0), at the base centre
PUSH_START = 1.8  # [s]
PUSH_DURATION = 0.2  # [s]
WALK_STEPS = 4
T_END = 5.2  # [s] end of the 4th step (the study's window)
SETTLE_BAND_M = 0.005
SETTLE_BAND_2MM = 0.002
RMS_WINDOW_S = 1.0


def case_params(base=None, cases=CASES, overrides=None):
    """Params stacked along a leading axis, one row per case (same order as ``cases``). overrides: {dotted
    path: value} (a parameter file, e.g. tuned gains); ``comp.*`` entries apply to every case's compensator
    except the variant's fields (kind, order, channel), which define the case (``CASE_SPEC``)."""
    overrides = overrides or {}
    comp_over = {k: v for k, v in overrides.items()
                 if k.startswith("comp.") and k[len("comp."):] not in VARIANTS["none"]}
    base = pipeline.default_params() if base is None else base
    base = paths.apply_overrides(base, {k: v for k, v in overrides.items() if not k.startswith("comp.")})
    base = dataclasses.replace(base, walk_steps=jnp.asarray(float(WALK_STEPS)))
    rows = []
    for name in cases:
        force, variant = CASE_SPEC[name]
        comp = with_variant(base.comp, variant)
        comp = paths.apply_overrides(dataclasses.replace(base, comp=comp), comp_over).comp
        push = dataclasses.replace(base.push, force=jnp.asarray(force), angle=jnp.asarray(0.0),
                                   start=jnp.asarray(PUSH_START), duration=jnp.asarray(PUSH_DURATION),
                                   point=jnp.zeros(2))
        rows.append(dataclasses.replace(base, comp=comp, push=push))
    return jax.tree_util.tree_map(lambda *x: jnp.stack([jnp.asarray(v) for v in x]), *rows)


def study_config(t_end=T_END, dt=1e-3, record_every=1):
    n = int(round(t_end / dt / record_every)) * record_every
    return pipeline.Config(pipeline.StepConfig(dt=dt), n_steps=n, record_every=record_every)


def _one(cfg, params):
    """One case, simulated once: (StepOut time series, Metrics), from the walk's initial pose, in the dtype of
    params. The metrics observe every step (``metrics.observer``); the state is not frozen at a fall, so the
    recording shows it (the metrics are the same either way)."""
    s0 = pipeline.canonical(pipeline.initial_state(cfg, params), params.robot.m_base.dtype)
    _, acc, out = pipeline.simulate(cfg, params, s0, metrics.observer(freeze=False), record=lambda s, o: o)
    return out, acc.m


@functools.partial(engine.jit, static_argnums=0)
def run_batch(cfg, params_b):
    """All rows of ``params_b`` (a stacked Params) in one jitted vmap: (StepOut, Metrics), leading axis = case."""
    return jax.vmap(lambda q: _one(cfg, q))(params_b)


def run_study(t_end=T_END, float64=False, record_every=1, overrides=None):
    """Simulate the five cases. Returns a dict: cfg, params (stacked), out (StepOut of numpy arrays, leading
    axis = case), metrics (Metrics of numpy arrays), feet (case, sample, leg, 3) foot reference points (x, z,
    angle), wall_s (simulation wall time incl. compilation), dtype. float64 needs jax_enable_x64
    (``engine.require_x64``)."""
    engine.require_x64("float64" if float64 else "float32")
    dtype = jnp.float64 if float64 else jnp.float32
    cfg = study_config(t_end, record_every=record_every)
    params_b = pipeline.canonical(case_params(overrides=overrides), dtype)
    t0 = time.time()
    out, m = run_batch(cfg, params_b)
    jax.block_until_ready((out, m))
    wall = time.time() - t0
    t0 = time.time()
    jax.block_until_ready(run_batch(cfg, params_b))  # again, compiled: the simulation's own time
    wall_run = time.time() - t0
    robot = jax.tree_util.tree_map(lambda x: x[0], params_b.robot)
    feet = jax.jit(jax.vmap(jax.vmap(lambda q: kinematics.feet(robot, q, jnp.zeros_like(q)).x)))(out.q)
    hull = jax.jit(jax.vmap(jax.vmap(metrics.support_hull, in_axes=(0, None)), in_axes=(0, 0)))(out, params_b.robot)
    to_np = lambda tree: jax.tree_util.tree_map(np.asarray, tree)  # noqa: E731
    study = dict(cases=CASES, push_force=PUSH_FORCE, push_start=PUSH_START, push_duration=PUSH_DURATION,
                 settle_band_m=SETTLE_BAND_M, settle_band_2mm_m=SETTLE_BAND_2MM)
    return dict(cfg=cfg, params=to_np(params_b), out=to_np(out), metrics=to_np(m), feet=np.asarray(feet),
                hull=to_np(hull), study=study, wall_s=wall, wall_run_s=wall_run, dtype=np.dtype(dtype).name,
                t_end=float(cfg.n_steps * cfg.step.dt))


# --------------------------------------------------------- derived quantities (numpy, from the recorded time series)


def _robot(res, i):
    """Case i's robot (its row of the stacked parameters)."""
    return jax.tree_util.tree_map(lambda x: x[i], res["params"].robot)


def _num(x):
    x = float(x)
    return x if np.isfinite(x) else None


def _settle(t, dev, compared, t_from, band, dt):
    """Time from t_from until |dev| < band for good, over the samples ``compared`` with t >= t_from."""
    sel = compared & (t >= t_from - 1e-9)
    bad = sel & (np.abs(dev) >= band)
    if not bad.any():
        return 0.0
    return float(t[bad][-1] + dt - t_from)


def _sign_changes(x, h):
    """Number of sign changes of x with hysteresis h (a change counts once x passes -h or +h)."""
    n, sgn = 0, 0
    for v in x:
        s = 1 if v > h else -1 if v < -h else 0
        if s and sgn and s != sgn:
            n += 1
        sgn = s or sgn
    return n


def case_summary(res, i):
    """Everything reported about case i: the metrics.py numbers plus the derived ones (see the module doc)."""
    out, m, p = res["out"], res["metrics"], res["params"]
    dt = res["cfg"].step.dt * res["cfg"].record_every
    t = out.t[i]
    cmd, cmd0 = out.cmd, out.cmd
    d, d_nom = cmd.d[i], cmd0.d[0]
    compared = (cmd.ss[i] > 0.5) & (cmd0.ss[0] > 0.5)
    dev = d - d_nom
    row = {}
    for f in metrics.FIELDS:
        v = np.asarray(getattr(m, f)[i])
        row[f] = bool(v) if v.dtype == bool else _num(v)
    mode = cmd.comp_mode[i]
    ret = np.nonzero(mode > 1.5)[0]
    act = np.nonzero(mode > 0.5)[0]
    row["comp_acting_from_s"] = _num(t[act[0]]) if act.size else None
    push_end = float(p.push.start[i] + p.push.duration[i])
    if ret.size:
        k = ret[0]
        t_ret = float(t[k])
        h_max, d0 = float(p.comp.h_max[i]), float(p.comp.d0[i])
        dead = float(p.comp.d_boundary[i]) if p.comp.kind[i] > 1.5 else d0
        cause = ("the single-support gate closing" if cmd.ss[i][k] < 0.5 else
                 "the height offset reaching h_max" if abs(cmd.comp_u[i][k]) >= h_max - 1e-6
                 else "the ZMP returning inside the dead zone" if abs(d[k]) <= dead else "other")
        row.update(return_start_s=t_ret, return_cause=cause, u_at_return_m=_num(cmd.comp_u[i][k]),
                   ud_at_return_mps=_num((cmd.comp_u[i][k] - cmd.comp_u[i][k - 1]) / dt) if k else None,
                   udd_before_return=_num(cmd.comp_udd[i][k - 1]) if k else None,
                   udd_at_return=_num(cmd.comp_udd[i][k]),
                   zmp_settle_s=_settle(t, dev, compared, t_ret, SETTLE_BAND_M, dt),
                   zmp_settle_2mm_s=_settle(t, dev, compared, t_ret, SETTLE_BAND_2MM, dt))
        w = compared & (t >= t_ret) & (t < t_ret + RMS_WINDOW_S)
        row["zmp_dev_rms_m"] = _num(np.sqrt(np.mean(dev[w] ** 2))) if w.any() else None
        row["zmp_dev_sign_changes"] = _sign_changes(dev[w], 5e-4) if w.any() else None
        t_back = t_ret + float(p.comp.t_return[i])
        after = t >= t_back
        # the end of the return path (the cubic's second acceleration jump): change of d - d_nominal across it
        kb = int(np.searchsorted(t, t_back))
        k1, k2 = kb - 3, kb + 10
        ok = 0 <= k1 and k2 < len(t) and compared[k1:k2 + 1].all()
        row["udd_jump_at_return_end"] = _num(cmd.comp_udd[i][kb - 2] - cmd.comp_udd[i][kb + 2]) if ok else None
        row["zmp_step_at_return_end_m"] = _num(dev[k2] - dev[k1]) if ok else None
        row["base_dev_after_return_m"] = _num(np.max(np.abs(out.q[i][after, 1] - out.q[0][after, 1]))) \
            if after.any() else None
    else:
        row.update(return_start_s=None, return_cause=None, u_at_return_m=None, ud_at_return_mps=None,
                   udd_before_return=None, udd_at_return=None, zmp_settle_s=None, zmp_dev_sign_changes=None,
                   udd_jump_at_return_end=None, zmp_step_at_return_end_m=None,
                   zmp_settle_2mm_s=None, zmp_dev_rms_m=None, base_dev_after_return_m=None)
    row["zmp_settle_after_push_s"] = (_settle(t, dev, compared, push_end, SETTLE_BAND_M, dt)
                                      if p.push.force[i] != 0 and t[-1] > push_end else None)
    row["desired_height_offset_max_m"] = _num(np.max(cmd.comp_u[i]))
    # the whole walk, not only the metrics window (claim 1 is about the undisturbed walk)
    gp = p.gait
    standing = np.asarray(metrics.standing(out.fz[i], _robot(res, i)))
    after_hold = t >= float(gp.t_hold[i])
    walk = (t >= float(gp.t_hold[i] + gp.t_start[i])) & (cmd.ss[i] > 0.5)
    row["walk_ss_abs_d_max_m"] = _num(np.max(np.abs(d[walk]))) if walk.any() else None
    margin = support_margin_series(res, i)
    sel = after_hold & standing
    row["walk_margin_min_m"] = _num(np.min(margin[sel])) if sel.any() else None
    row["walk_margin_min_at_s"] = _num(t[sel][np.argmin(margin[sel])]) if sel.any() else None
    row["not_standing_s"] = float(np.sum(after_hold & ~standing) * dt)
    # the double support after the push (d is the rear, constrained foot's ZMP there; not in the settle time)
    if t[-1] > push_end:
        k0 = np.searchsorted(t, push_end)
        nxt = np.flatnonzero((t > push_end) & (cmd.ss[i] > 0.5))
        t_next = t[nxt[0]] if nxt.size else t[-1] + dt
        w = ((t >= push_end) & (t < t_next) & (cmd.ss[i] < 0.5) & standing
             & (cmd.support[i] == cmd.support[i][min(k0, len(t) - 1)]))
        row["zmp_ds_median_m"] = _num(np.median(d[w])) if w.any() else None
    else:
        row["zmp_ds_median_m"] = None
    return row


def support_margin_series(res, i):
    """Per-sample distance of the total ZMP to the loaded soles' hull (metrics.support_margin), all samples."""
    one = jax.tree_util.tree_map(lambda x: jnp.asarray(x[i]), res["out"])
    robot = _robot(res, i)
    return np.asarray(jax.vmap(lambda o: metrics.support_margin(o, robot))(one))


def summarize(res):
    return {name: case_summary(res, i) for i, name in enumerate(CASES)}


# --------------- the claims of Sec. 5: the paper's statement next to our number, a verdict by a criterion fixed here


def _cm(x):
    return "n/a" if x is None else f"{100 * x:.2f} cm"


def _s(x):
    return "n/a (no return)" if x is None else f"{x:.3f} s"


def _peak_effect(res, i, j):
    """At the uncompensated run j's peak of d (single support, metrics window): case i's desired extra base
    acceleration, its extra total vertical ground force over run j, the ZMP shift that force would give
    quasi-statically, (x0 - x_zmp) dF / F (Eq. 12 integrated, x0 = the base frame's x), and the measured d_i - d_j."""
    out, p = res["out"], res["params"]
    t = out.t[j]
    w = (out.cmd.ss[j] > 0.5) & (t >= float(p.push.start[j])) & (t <= float(p.push.start[j] + p.push.duration[j]) + 1.0)
    if not w.any():
        return None
    k = np.flatnonzero(w)[np.argmax(out.cmd.d[j][w])]
    F_i, F_j = out.fz[i][k].sum(), out.fz[j][k].sum()
    pred = (out.q[i][k, 0] - out.zmp[i][k]) * (F_i - F_j) / F_i
    return dict(t=float(t[k]), udd=float(out.cmd.comp_udd[i][k]), dF=float(F_i - F_j), pred=float(pred),
                meas=float(out.cmd.d[i][k] - out.cmd.d[j][k]))


def _claim(claim, paper, ours, ok, note=""):
    """One claim's row; the verdict: "holds" / "does not hold" from a bool, or a qualified string as given."""
    verdict = {True: "holds", False: "does not hold"}.get(ok, ok)
    return dict(claim=claim, paper=paper, ours=ours, verdict=verdict, note=note)


def mm(x):
    return "n/a" if x is None else f"{1000 * x:.1f} mm"


def claims(res, rows):
    """The claims of Sec. 5: list of dicts (claim, paper, ours, verdict, note). Each verdict follows from a
    criterion stated in its note and fixed in this code, not from the numbers of a particular run."""
    p = res["params"]
    c = SimpleNamespace(res=res, rows=rows, d0=float(p.comp.d0[0]), half=0.5 * float(p.robot.sole_length[0]),
                        h_max=float(p.comp.h_max[CASES.index("push_quintic")]),
                        **dict(zip(("nom", "none", "cub", "qui", "r9"), (rows[n] for n in CASES))))
    return [f(c) for f in (_claim_safety_region, _claim_near_toe, _claim_margin, _claim_rise, _claim_settle, _claim_accel_jump, _claim_height_order)]


def _claim_safety_region(c):
    """Claim 1: Undisturbed, the ZMP stays inside the safety region (Fig. 4)."""
    d0, nom = c.d0, c.nom
    a = nom["walk_ss_abs_d_max_m"]
    return _claim("Undisturbed, the ZMP stays inside the safety region",
        "Fig. 4: \"Although the ZMP oscillates severely when a swinging leg contacts with ground, it still "
        "remains within its safety region.\"",
        f"nominal walk, single support: max |d| = {_cm(a)} < d0 = {_cm(d0)}",
        a is not None and a < d0,
        f"criterion: |d| < d0 at every single-support sample of the walk. Double support: the ZMP's smallest "
        f"distance to the support polygon's edge is {_mm2(nom['walk_margin_min_m'])} (at t = "
        f"{nom['walk_margin_min_at_s'] or float('nan'):.3f} s; negative = outside), i.e. it touches the edge in the "
        f"touch-down transients (the paper's \"oscillates severely\"), and the robot carried less than half its "
        f"weight for {1000 * nom['not_standing_s']:.0f} ms in all (the known hop after support switches)")


def _claim_near_toe(c):
    """Claim 2: Without compensation the ZMP nearly reaches the toe (Fig. 5)."""
    half = c.half
    none = c.none
    z = none["zmp_max_forward_m"]
    frac = None if z is None else z / half
    return _claim("Without compensation the ZMP nearly reaches the toe",
        "Fig. 5: \"the ZMP nearly reaches the toe when no compensation is implemented. The foot length of the "
        "robot is 20 cm.\"",
        f"push_none: max forward d = {_cm(z)} of a {_cm(half)} half-sole"
        + ("" if z is None else f" ({100 * frac:.0f} %, {_cm(half - z)} short of the toe)")
        + f"; fell = {none['fell']}",
        frac is not None and frac >= 0.8,
        "criterion: at least 80 % of the way from the sole centre to the toe"
        + ("" if frac is None or frac >= 0.9 else " (met only marginally)")
        + f". Our robot {'falls' if none['fell'] else 'survives the push uncompensated'}; the paper does not say "
          "whether its robot would have fallen")


def _claim_margin(c):
    """Claim 3: With compensation the stability margin is larger (Fig. 5)."""
    p, none, cub, qui, r9, res = c.res["params"], c.none, c.cub, c.qui, c.r9, c.res
    mc, mq, mn = cub["min_margin_m"], qui["min_margin_m"], none["min_margin_m"]
    ok3 = None not in (mc, mq, mn) and mc > mn and mq > mn
    pe = _peak_effect(res, CASES.index("push_quintic"), CASES.index("push_none"))
    note3 = "criterion: both paper compensators' min margin > the uncompensated one"
    if None not in (mc, mq, mn):
        note3 += f". Gain: cubic {mm(mc - mn)}, quintic {mm(mq - mn)}"
    if pe is not None:
        note3 += (f". At the uncompensated ZMP peak (t = {pe['t']:.3f} s) the desired extra base acceleration was "
                  f"{pe['udd']:.2f} m/s^2 (amax = {float(p.comp.amax[3]):g}); it raised the ground force by "
                  f"{pe['dF']:.1f} N, which quasi-statically (Eq. 12) would move the ZMP by {mm(pe['pred'])}, but d "
                  f"moved by {mm(pe['meas'])} (where the rest goes, e.g. the controller's reaction in x and pitch, "
                  f"was not investigated). The margin's minimum comes before the return, where cubic and quintic "
                  f"are identical")
    return _claim("With compensation the stability margin is larger",
        "Fig. 5: \"the biped robot with the on-line compensation has a larger stability margin than that "
        "without the compensation\"",
        f"min margin: none {_cm(mn)}, cubic {_cm(mc)}, quintic {_cm(mq)}, ref. [9] {_cm(r9['min_margin_m'])}",
        ok3, note3)


def _claim_rise(c):
    """Claim 4: The base rises about 1.5 cm and returns smoothly (Fig. 8)."""
    cub, qui = c.cub, c.qui
    rc, rq = cub["base_rise_max_m"], qui["base_rise_max_m"]
    ok_rise = {o: r is not None and 0.010 <= r <= 0.020 for o, r in (("cubic", rc), ("quintic", rq))}
    back = [x for x in (cub["base_dev_after_return_m"], qui["base_dev_after_return_m"]) if x is not None]
    ok_back = len(back) == 2 and max(back) < 0.003
    verdict = (("holds" if all(ok_rise.values()) else "holds for the cubic only" if ok_rise["cubic"] else
                "holds for the quintic only" if ok_rise["quintic"] else False) if ok_back else False)
    note4 = "criterion: rise in [1.0, 2.0] cm, and within 3 mm of the nominal walk's height once the return ends"
    if cub["return_start_s"] is not None:
        note4 += (f". The paper returns \"when the height of the base reaches a specific value\"; here the return "
                  f"started at t = {cub['return_start_s']:.3f} s, triggered by {cub['return_cause']}, at u = "
                  f"{_cm(cub['u_at_return_m'])} (h_max = {_cm(c.h_max)}) with the offset still rising at "
                  f"{100 * (cub['ud_at_return_mps'] or 0):.1f} cm/s"
                  + (", so both return paths first overshoot" if (cub["ud_at_return_mps"] or 0) > 0 else ""))
    return _claim("The base rises about 1.5 cm and returns smoothly",
        "Fig. 8: \"the height of the base link increases up to about 1.5 cm; however, it returns to its nominal "
        "level smoothly\"",
        f"actual rise above the nominal height: cubic {_cm(rc)}, quintic {_cm(rq)}; after the return ends the base "
        f"stays within {mm(max(back) if back else None)} of the nominal walk's height", verdict, note4)


def _claim_settle(c):
    """Claim 5: The quintic's ZMP oscillation dies out faster than the cubic's (Fig. 5)."""
    p, nom, none, cub, qui = c.res["params"], c.nom, c.none, c.cub, c.qui
    sc, sq = cub["zmp_settle_s"], qui["zmp_settle_s"]
    sc2, sq2 = cub["zmp_settle_2mm_s"], qui["zmp_settle_2mm_s"]
    if None in (sc, sq, sc2, sq2):
        ok5 = False
    else:
        ok5 = (True if sq < sc and sq2 < sc2 else False if sq >= sc and sq2 >= sc2 else
               "inconclusive (the 5 mm and 2 mm bands disagree)")
    note5 = (f"criterion: the quintic settles faster than the cubic with both the {1000 * SETTLE_BAND_M:.0f} mm "
             f"and the {1000 * SETTLE_BAND_2MM:.0f} mm band (single-support samples); does not hold if it is "
             f"faster with neither. Caveat: the first single-support samples after the return follow the support "
             f"switch and its hop (the robot carries less than half its weight for a few ms), and the state after "
             f"it is sensitive to rounding: compare with --float64 before reading much into a difference of a few "
             f"mm or ms. In the double support right after the push (not in the settle time; d is the rear "
             f"foot's ZMP there) the median d is: nominal {mm(nom['zmp_ds_median_m'])}, none "
             f"{mm(none['zmp_ds_median_m'])}, cubic {mm(cub['zmp_ds_median_m'])}, quintic "
             f"{mm(qui['zmp_ds_median_m'])} (negative = toward the heel)")
    if ok5 is not True and None not in (sc, sq):
        note5 += (f". Within the {RMS_WINDOW_S:g} s after the return starts, d - d_nominal changes sign "
                  f"{cub['zmp_dev_sign_changes']} time(s) (cubic) and {qui['zmp_dev_sign_changes']} time(s) (quintic) "
                  f"(±0.5 mm hysteresis, single support)"
                  + (": what we see is an offset that decays, not an oscillation that dies out"
                     if max(cub["zmp_dev_sign_changes"] or 0, qui["zmp_dev_sign_changes"] or 0) <= 2 else "")
                  + (f"; the quintic's is the larger (RMS {mm(qui['zmp_dev_rms_m'])} vs {mm(cub['zmp_dev_rms_m'])})"
                     if (qui["zmp_dev_rms_m"] or 0) > (cub["zmp_dev_rms_m"] or 0) else "")
                  + (". Likely reason: the return starts at the end of single support, so the cubic's "
                     "acceleration jump (Fig. 6) falls into double support, where our d is the rear foot's ZMP; the "
                     "paper's return was triggered by the height, within single support"
                     if cub["return_cause"] == "the single-support gate closing" else ""))
    if cub["zmp_step_at_return_end_m"] is not None and qui["zmp_step_at_return_end_m"] is not None:
        note5 += (f". The return's end (t = {cub['return_start_s'] + float(p.comp.t_return[2]):.3f} s) is in single "
                  f"support: there the cubic's desired acceleration drops by {cub['udd_jump_at_return_end']:.2f} "
                  f"m/s^2 and d - d_nominal changes by {mm(cub['zmp_step_at_return_end_m'])} within 13 ms "
                  f"(quintic: {qui['udd_jump_at_return_end']:.2f} m/s^2, {mm(qui['zmp_step_at_return_end_m'])}), "
                  f"the visible effect of the cubic's jump (Fig. 5, bottom)")
    return _claim("The quintic's ZMP oscillation dies out faster than the cubic's",
        "Fig. 5: \"oscillations in ZMP with 5th-order polynomial dies out more quickly than with 3rd-order case\"",
        f"settle time (|d - d_nominal| < {1000 * SETTLE_BAND_M:.0f} mm for good): cubic {_s(sc)}, quintic "
        f"{_s(sq)}; 2 mm band: cubic {_s(cub['zmp_settle_2mm_s'])}, quintic {_s(qui['zmp_settle_2mm_s'])}; RMS of "
        f"d - d_nominal over the next {RMS_WINDOW_S:g} s: cubic {mm(cub['zmp_dev_rms_m'])}, quintic "
        f"{mm(qui['zmp_dev_rms_m'])}", ok5, note5)


def _claim_accel_jump(c):
    """Claim 6: The cubic's desired acceleration jumps, the quintic's does not (Fig. 6)."""
    cub, qui, res = c.cub, c.qui, c.res
    jc, jq = cub["zdd_desired_max_jump"], qui["zdd_desired_max_jump"]
    ok6 = None not in (jc, jq) and jc > 0.5 and jq < 0.1 * jc
    note6 = "criterion: cubic > 0.5 m/s^2 and quintic < 10 % of the cubic's"
    if not ok6 and jq is not None and qui["udd_at_return"] is not None:
        note6 += (f". The quintic's jump is at the return's start: {qui['udd_before_return']:.3f} -> "
                  f"{qui['udd_at_return']:.3f} m/s^2 (cubic: {cub['udd_before_return']:.3f} -> "
                  f"{cub['udd_at_return']:.3f}). The return was triggered by {qui['return_cause']}; the quintic "
                  f"starts exactly at the a0 it is given (the last applied acceleration), so a jump there is that "
                  f"of the command before it, not of the polynomial")
    return _claim("The cubic's desired acceleration jumps, the quintic's does not",
        "Fig. 6: \"continuous desired acceleration of the base cannot be obtained with 3rd-order polynomial "
        "returning path\"",
        f"largest step-to-step change of the desired base vertical acceleration (dt = {1000 * res['cfg'].step.dt:g} ms): "
        f"cubic {_f3(jc)} m/s^2, quintic {_f3(jq)} m/s^2", ok6, note6)


def _claim_height_order(c):
    """Claim 7: The quintic raises the base higher than the cubic (Fig. 7)."""
    cub, qui = c.cub, c.qui
    rc, rq = cub["base_rise_max_m"], qui["base_rise_max_m"]
    hc, hq = cub["desired_height_offset_max_m"], qui["desired_height_offset_max_m"]
    note7 = "criterion: the quintic's desired offset peak > the cubic's"
    if None not in (qui["udd_at_return"], cub["udd_at_return"]):
        note7 += (f". docs/compensator.md section 4: the quintic rises higher at first iff its a0 exceeds the cubic's initial "
                  f"acceleration; here a0 = {qui['udd_at_return']:.3f} vs {cub['udd_at_return']:.3f} m/s^2")
    return _claim("The quintic raises the base higher than the cubic",
        "Fig. 7: \"the 5th-order return path ... generates larger z_0,d than 3rd-order case does\"",
        f"desired height offset peak: cubic {_cm(hc)}, quintic {_cm(hq)}; actual rise: cubic {_cm(rc)}, "
        f"quintic {_cm(rq)}",
        None not in (hc, hq) and hq > hc,
        note7)


def _mm2(x):
    return "n/a" if x is None else f"{1000 * x:.2f} mm"


def _f3(x):
    return "n/a" if x is None else f"{x:.3f}"


# --------------------------------------------------------------------------------------------------------- output


def _config_block(res):
    p, cfg = res["params"], res["cfg"]
    r6 = lambda x: float(f"{float(x):.6g}")
    return dict(t_end_s=res["t_end"], dt_s=cfg.step.dt, record_every=cfg.record_every, dtype=res["dtype"],
                walk_steps=WALK_STEPS, push=dict(force_N=PUSH_FORCE, angle_rad=0.0, start_s=PUSH_START,
                                                  duration_s=PUSH_DURATION, point="base centre"),
                compensator=dict(d0_m=r6(p.comp.d0[2]), ds_m=r6(p.comp.ds[2]), amax=r6(p.comp.amax[2]),
                                 t_return_s=r6(p.comp.t_return[2]), h_max_m=r6(p.comp.h_max[2]),
                                 trigger="ZMP back inside d0 or height offset >= h_max (or the gate closes)",
                                 ref9_boundary_m=r6(p.comp.d_boundary[4])),
                cases={n: dict(push_force_N=CASE_SPEC[n][0], variant=CASE_SPEC[n][1],
                               **VARIANTS[CASE_SPEC[n][1]]) for n in CASES},
                sim_wall_s=round(res["wall_s"], 2), sim_run_s=round(res["wall_run_s"], 3))


DEFINITIONS = {
    "fell, diverged, t_fall, min_margin_m, zmp_max_forward_m, base_rise_max_m, zdd_desired_max_jump":
        "jaxbiped.metrics (window: push start to push end + 1 s, single-support samples for the ZMP ones)",
    "zmp_settle_s": f"time from the return start (first comp_mode == 2 sample) until |d - d_nominal| < "
                    f"{SETTLE_BAND_M} m for the rest of the run, over samples where both runs are in single "
                    f"support after the load transfer; 0 if never left; null if no return",
    "zmp_settle_2mm_s": "the same with a 0.002 m band",
    "zmp_settle_after_push_s": "the same (5 mm band) measured from the end of the push",
    "zmp_dev_rms_m": f"RMS of d - d_nominal over those samples in the {RMS_WINDOW_S} s after the return start",
    "base_dev_after_return_m": "max |z - z_nominal| after the return path has ended",
    "desired_height_offset_max_m": "peak of the compensator's base-height offset (desired z minus nominal)",
    "walk_ss_abs_d_max_m": "max |d| over the walk's single-support samples (whole walk)",
    "walk_margin_min_m": "min distance of the ZMP to the loaded soles' hull (metrics.support_margin) over the "
                         "samples after the hold where the robot stands (total vertical force > half its weight, "
                         "as in metrics.py), double support included; walk_margin_min_at_s: when",
    "not_standing_s": "time after the hold with the total vertical ground force below half the weight (hops)",
    "zmp_ds_median_m": "median of d over the double-support samples from the push's end (nominal: the same "
                       "time) until the support switch (d is the rear, constrained foot's ZMP there; the median "
                       "ignores the touch-down and switch transients)",
    "zmp_dev_sign_changes": "sign changes of d - d_nominal (0.5 mm hysteresis) over the RMS samples",
    "return_start_s, return_cause, u_at_return_m, ud_at_return_mps, udd_before_return, udd_at_return":
        "the compensator's state at its first comp_mode == 2 sample (ud by finite difference of comp_u)",
    "comp_acting_from_s": "first comp_mode >= 1 sample",
    "udd_jump_at_return_end, zmp_step_at_return_end_m": "drop of the desired acceleration across the end of the "
        "return path, and the change of d - d_nominal from 3 samples before to 10 after it (if in single support)",
}


def write_metrics(res, rows, path, cl=None):
    cl = claims(res, rows) if cl is None else cl
    doc = dict(config=_config_block(res), definitions=DEFINITIONS, cases=rows, claims=cl)
    Path(path).write_text(json.dumps(doc, indent=2, allow_nan=False))
    return path


def report_text(res, rows, cl, figures=()):
    """report.md: the setting, the metrics table, the claims with their verdicts and notes, and the list of
    ``figures`` ((file name, what it shows) pairs: the figures drawn beside the report, e.g.
    ``jaxbiped.plots.paper.FIGURES``)."""
    L = []
    full = res["t_end"] >= T_END - 1e-9
    L.append("# jaxbiped reproduce: the paper's simulation study (Sec. 5, Figs. 4-8)\n")
    if not full:
        L.append(f"**REDUCED HORIZON: this run ends at t = {res['t_end']:.2f} s, not {T_END} s (a testing "
                 f"option). The numbers below are not the study's.**\n")
    L.append(f"Walk of {WALK_STEPS} steps (ends at t = {T_END} s), simulated to t = {res['t_end']:.2f} s in "
             f"{res['dtype']}, dt = {1000 * res['cfg'].step.dt:g} ms, recorded every {res['cfg'].record_every} step(s). "
             f"The simulation stops at the end of the 4th step (the stop transition after it is not part of "
             f"the paper's study). Push: {PUSH_FORCE:g} N from behind at the base centre, "
             f"t = {PUSH_START}-{PUSH_START + PUSH_DURATION:.1f} s, in the single support of step 0 (the left "
             f"leg swings). The five cases ran as one vmapped batch: {res['wall_s']:.1f} s including compilation, "
             f"{res['wall_run_s']:.2f} s compiled.\n")
    L.append("## Metrics\n")
    cols = [("fell", "fell", lambda v: str(v)), ("zmp_max_forward_m", "ZMP fwd [cm]", _fmt_cm),
            ("min_margin_m", "min margin [cm]", _fmt_cm), ("base_rise_max_m", "base rise [cm]", _fmt_cm),
            ("desired_height_offset_max_m", "desired offset [cm]", _fmt_cm),
            ("zdd_desired_max_jump", "zdd jump [m/s^2]", lambda v: "-" if v is None else f"{v:.3f}"),
            ("return_start_s", "return at [s]", lambda v: "-" if v is None else f"{v:.3f}"),
            ("zmp_settle_s", "settle 5mm [s]", lambda v: "-" if v is None else f"{v:.3f}"),
            ("zmp_settle_2mm_s", "settle 2mm [s]", lambda v: "-" if v is None else f"{v:.3f}")]
    L.append("| case | " + " | ".join(c[1] for c in cols) + " |")
    L.append("| --- |" + " --- |" * len(cols))
    for name in CASES:
        L.append(f"| {name} | " + " | ".join(f(rows[name][k]) for k, _, f in cols) + " |")
    L.append("")
    L.append("Definitions: see `definitions` in metrics.json. ZMP fwd = largest d (support-foot ZMP minus its "
             "sole centre, toward the toe; the half-sole is 10 cm); min margin = smallest distance of the ZMP to "
             "the support polygon's edge; both in single support within [push start, push end + 1 s]. Settle = "
             "time from the return start until |d - d_nominal| stays below the band (single-support samples).\n")
    L.append("## Claims of Sec. 5\n")
    L.append("| # | claim | paper | ours | verdict |")
    L.append("| --- | --- | --- | --- | --- |")
    for k, c in enumerate(cl, 1):
        cells = [c["claim"], c["paper"], c["ours"]]
        L.append(f"| {k} | " + " | ".join(x.replace("|", "\\|") for x in cells) + f" | **{c['verdict']}** |")
    L.append("")
    L.append("Notes on the verdicts:\n")
    for k, c in enumerate(cl, 1):
        L.append(f"{k}. {c['note']}")
    L.append("")
    n_hold = sum(c["verdict"] == "holds" for c in cl)
    L.append(f"Summary: {n_hold} of {len(cl)} claims hold as stated; "
             + "; ".join(f"#{k} {c['verdict']}" for k, c in enumerate(cl, 1) if c["verdict"] != "holds") + ".\n")
    L.append("## Figures\n")
    for f, what in figures:
        L.append(f"* `{f}`: {what}")
    L.append("")
    return "\n".join(L)


def _fmt_cm(v):
    return "-" if v is None else f"{100 * v:.2f}"


def reproduce(out_dir, float64=False, t_end=T_END, record_every=1, overrides=None, figures=()):
    """Run the study and write metrics.json and report.md into out_dir; ``figures``: the (file name, what it
    shows) pairs report.md lists (drawn by the caller from the results: ``jaxbiped.plots.paper``). Returns
    (report text, [metrics.json, report.md], the results dict of ``run_study`` with "rows", the per-case
    summaries, added)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    res = run_study(t_end=t_end, float64=float64, record_every=record_every, overrides=overrides)
    rows = summarize(res)
    res["rows"] = rows
    cl = claims(res, rows)
    files = [write_metrics(res, rows, out_dir / "metrics.json", cl)]
    text = report_text(res, rows, cl, figures)
    (out_dir / "report.md").write_text(text)
    files.append(out_dir / "report.md")
    return text, files, res
