"""The paper's simulation study (Sec. 5, Figs. 4-8): five cases in one vmapped batch, metrics, figures, report.

Cases (``CASES``): ``nominal`` (no push, no compensator), then a push from behind at the base centre
(``PUSH_FORCE`` = 15 N, t = 1.8-2.0 s) with no compensator (``push_none``), the paper's f(d) compensator with a
cubic (``push_cubic``) or quintic (``push_quintic``) return path, and the earlier method of ref. [9]
(``push_ref9``). The compensator's kind and order are data (``compensator.Compensator``), so the five cases are
one ``vmap`` of one jitted function: the time series (``pipeline.rollout``, every ``record_every`` steps) and the
per-run metrics (``metrics.evaluate``, every step, its definitions reused as they are).

The walk has ``WALK_STEPS`` = 4 steps and ends at t_hold + t_start + 4 T = 5.2 s. The simulation stops there:
the stop transition after the last step is not stable yet, and it is not part of the paper's study.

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
from pathlib import Path

import numpy as np

CASES = ("nominal", "push_none", "push_cubic", "push_quintic", "push_ref9")
# name: (push force [N], compensator kind name, return order)
CASE_SPEC = {
    "nominal": (0.0, "none", 5.0),
    "push_none": (15.0, "none", 5.0),
    "push_cubic": (15.0, "paper", 3.0),
    "push_quintic": (15.0, "paper", 5.0),
    "push_ref9": (15.0, "ref9", 5.0),
}
PUSH_FORCE = 15.0  # [N], from behind (angle 0), at the base centre
PUSH_START = 1.8  # [s]
PUSH_DURATION = 0.2  # [s]
WALK_STEPS = 4
T_END = 5.2  # [s] end of the 4th step; the stop transition after it is not stable yet
SETTLE_BAND_M = 0.005
SETTLE_BAND_2MM = 0.002
RMS_WINDOW_S = 1.0
METRIC_FIELDS = ("fell", "diverged", "t_fall", "min_margin_m", "zmp_max_forward_m", "base_rise_max_m",
                 "zdd_desired_max_jump")


def case_params(base=None, cases=CASES, overrides=None):
    """Params stacked along a leading axis, one row per case (same order as ``cases``). overrides: {dotted
    path: value} (a parameter file, e.g. tuned gains); ``comp.*`` entries apply to every case's compensator
    except its kind and order, which define the case."""
    import jax
    import jax.numpy as jnp

    from jaxbiped import compensator, pipeline

    from jaxbiped import sweep

    overrides = overrides or {}
    comp_over = {k: v for k, v in overrides.items() if k.startswith("comp.") and k not in ("comp.kind", "comp.order")}
    base = pipeline.default_params() if base is None else base
    base = sweep.apply_overrides(base, {k: v for k, v in overrides.items() if not k.startswith("comp.")})
    base = dataclasses.replace(base, walk_steps=jnp.asarray(float(WALK_STEPS)))
    rows = []
    for name in cases:
        force, kind, order = CASE_SPEC[name]
        comp = dataclasses.replace(compensator.default_compensator(kind), order=jnp.asarray(order))
        comp = sweep.apply_overrides(dataclasses.replace(base, comp=comp), comp_over).comp
        push = dataclasses.replace(base.push, force=jnp.asarray(force), angle=jnp.asarray(0.0),
                                   start=jnp.asarray(PUSH_START), duration=jnp.asarray(PUSH_DURATION),
                                   point=jnp.zeros(2))
        rows.append(dataclasses.replace(base, comp=comp, push=push))
    return jax.tree_util.tree_map(lambda *x: jnp.stack([jnp.asarray(v) for v in x]), *rows)


def study_config(t_end=T_END, dt=1e-3, record_every=1):
    from jaxbiped import pipeline

    n = int(round(t_end / dt / record_every)) * record_every
    return pipeline.Config(dt=dt, n_steps=n, record_every=record_every)


def _one(cfg, params):
    """One case: (StepOut time series, Metrics), from the walk's initial pose, in the dtype of params."""
    from jaxbiped import metrics, pipeline

    dtype = params.robot.m_base.dtype
    s0 = pipeline.canonical(pipeline.initial_state(cfg, params, pipeline.walk_initial_pose(params)), dtype)
    _, out = pipeline.rollout(cfg, params, s0)
    return out, metrics.evaluate(cfg, params, s0)


_batch_jit = None


def run_batch(cfg, params_b):
    """All rows of ``params_b`` (a stacked Params) in one jitted vmap: (StepOut, Metrics), leading axis = case."""
    global _batch_jit
    import jax

    from jaxbiped import pipeline

    if _batch_jit is None:
        _batch_jit = pipeline.jit(lambda c, p: jax.vmap(lambda q: _one(c, q))(p), static_argnums=0)
    return _batch_jit(cfg, params_b)


def run_study(t_end=T_END, float64=False, record_every=1, overrides=None):
    """Simulate the five cases. Returns a dict: cfg, params (stacked), out (StepOut of numpy arrays, leading
    axis = case), metrics (Metrics of numpy arrays), feet (case, sample, leg, 3) foot reference points (x, z,
    angle), wall_s (simulation wall time incl. compilation), dtype."""
    import jax
    import jax.numpy as jnp

    if float64:
        jax.config.update("jax_enable_x64", True)
    from jaxbiped import kinematics, pipeline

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
    to_np = lambda tree: jax.tree_util.tree_map(np.asarray, tree)
    return dict(cfg=cfg, params=to_np(params_b), out=to_np(out), metrics=to_np(m), feet=np.asarray(feet),
                wall_s=wall, wall_run_s=wall_run, dtype=np.dtype(dtype).name, t_end=float(cfg.n_steps * cfg.dt))


# ---------------------------------------------------------------------------------------------------------------
# Derived quantities (numpy, from the recorded time series)
# ---------------------------------------------------------------------------------------------------------------


def _weight(res, i):
    """Weight [N] of case i's robot (Robot.total_mass sums over m_seg: take the case's row first)."""
    r = res["params"].robot
    return float(r.m_base[i] + 2.0 * np.sum(r.m_seg[i])) * float(r.gravity[i])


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
    dt = res["cfg"].dt * res["cfg"].record_every
    t = out.t[i]
    cmd, cmd0 = out.cmd, out.cmd
    d, d_nom = cmd.d[i], cmd0.d[0]
    compared = (cmd.ss[i] > 0.5) & (cmd0.ss[0] > 0.5)
    dev = d - d_nom
    row = {}
    for f in METRIC_FIELDS:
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
    weight = _weight(res, i)
    standing = out.fz[i].sum(1) > 0.5 * weight  # metrics.py's "standing" gate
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
    import jax
    import jax.numpy as jnp

    from jaxbiped import metrics

    out, p = res["out"], res["params"]
    one = jax.tree_util.tree_map(lambda x: jnp.asarray(x[i]), out)
    weight = _weight(res, i)
    half = 0.5 * float(p.robot.sole_length[i])
    return np.asarray(jax.vmap(lambda o: metrics.support_margin(o, weight, half))(one))


def summarize(res):
    return {name: case_summary(res, i) for i, name in enumerate(CASES)}


# ---------------------------------------------------------------------------------------------------------------
# Claims of Sec. 5: the paper's statement next to our number, and a verdict by a criterion fixed here
# ---------------------------------------------------------------------------------------------------------------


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


def claims(res, rows):
    """The claims of Sec. 5: list of dicts (claim, paper, ours, verdict, note). Each verdict follows from a
    criterion stated in its note and fixed in this code, not from the numbers of a particular run."""
    p = res["params"]
    d0 = float(p.comp.d0[0])
    half = 0.5 * float(p.robot.sole_length[0])
    h_max = float(p.comp.h_max[CASES.index("push_quintic")])
    nom, none, cub, qui, r9 = (rows[n] for n in CASES)
    out = []

    def add(claim, paper, ours, ok, note=""):
        verdict = {True: "holds", False: "does not hold"}.get(ok, ok)
        out.append(dict(claim=claim, paper=paper, ours=ours, verdict=verdict, note=note))

    def mm(x):
        return "n/a" if x is None else f"{1000 * x:.1f} mm"

    # 1
    a = nom["walk_ss_abs_d_max_m"]
    add("Undisturbed, the ZMP stays inside the safety region",
        "Fig. 4: \"Although the ZMP oscillates severely when a swinging leg contacts with ground, it still "
        "remains within its safety region.\"",
        f"nominal walk, single support: max |d| = {_cm(a)} < d0 = {_cm(d0)}",
        a is not None and a < d0,
        f"criterion: |d| < d0 at every single-support sample of the walk. Double support: the ZMP's smallest "
        f"distance to the support polygon's edge is {_mm2(nom['walk_margin_min_m'])} (at t = "
        f"{nom['walk_margin_min_at_s'] or float('nan'):.3f} s; negative = outside), i.e. it touches the edge in the "
        f"touch-down transients (the paper's \"oscillates severely\"), and the robot carried less than half its "
        f"weight for {1000 * nom['not_standing_s']:.0f} ms in all (the known hop after support switches)")
    # 2
    z = none["zmp_max_forward_m"]
    frac = None if z is None else z / half
    add("Without compensation the ZMP nearly reaches the toe",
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
    # 3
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
    add("With compensation the stability margin is larger",
        "Fig. 5: \"the biped robot with the on-line compensation has a larger stability margin than that "
        "without the compensation\"",
        f"min margin: none {_cm(mn)}, cubic {_cm(mc)}, quintic {_cm(mq)}, ref. [9] {_cm(r9['min_margin_m'])}",
        ok3, note3)
    # 4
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
                  f"{_cm(cub['u_at_return_m'])} (h_max = {_cm(h_max)}) with the offset still rising at "
                  f"{100 * (cub['ud_at_return_mps'] or 0):.1f} cm/s"
                  + (", so both return paths first overshoot" if (cub["ud_at_return_mps"] or 0) > 0 else ""))
    add("The base rises about 1.5 cm and returns smoothly",
        "Fig. 8: \"the height of the base link increases up to about 1.5 cm; however, it returns to its nominal "
        "level smoothly\"",
        f"actual rise above the nominal height: cubic {_cm(rc)}, quintic {_cm(rq)}; after the return ends the base "
        f"stays within {mm(max(back) if back else None)} of the nominal walk's height", verdict, note4)
    # 5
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
    add("The quintic's ZMP oscillation dies out faster than the cubic's",
        "Fig. 5: \"oscillations in ZMP with 5th-order polynomial dies out more quickly than with 3rd-order case\"",
        f"settle time (|d - d_nominal| < {1000 * SETTLE_BAND_M:.0f} mm for good): cubic {_s(sc)}, quintic "
        f"{_s(sq)}; 2 mm band: cubic {_s(cub['zmp_settle_2mm_s'])}, quintic {_s(qui['zmp_settle_2mm_s'])}; RMS of "
        f"d - d_nominal over the next {RMS_WINDOW_S:g} s: cubic {mm(cub['zmp_dev_rms_m'])}, quintic "
        f"{mm(qui['zmp_dev_rms_m'])}", ok5, note5)
    # 6
    jc, jq = cub["zdd_desired_max_jump"], qui["zdd_desired_max_jump"]
    ok6 = None not in (jc, jq) and jc > 0.5 and jq < 0.1 * jc
    note6 = "criterion: cubic > 0.5 m/s^2 and quintic < 10 % of the cubic's"
    if not ok6 and jq is not None and qui["udd_at_return"] is not None:
        note6 += (f". The quintic's jump is at the return's start: {qui['udd_before_return']:.3f} -> "
                  f"{qui['udd_at_return']:.3f} m/s^2 (cubic: {cub['udd_before_return']:.3f} -> "
                  f"{cub['udd_at_return']:.3f}). The return was triggered by {qui['return_cause']}; "
                  f"compensator.comp_update then starts the polynomial from a0 = a_cmd, which the closed gate has "
                  f"just set to 0, instead of the last applied acceleration. The quintic starts exactly at the a0 "
                  f"it is given, so the jump is that of a0, not of the polynomial (a defect of the compensator's "
                  f"state machine); a trigger by the height limit or the dead zone keeps it C2")
    add("The cubic's desired acceleration jumps, the quintic's does not",
        "Fig. 6: \"continuous desired acceleration of the base cannot be obtained with 3rd-order polynomial "
        "returning path\"",
        f"largest step-to-step change of the desired base vertical acceleration (dt = {1000 * res['cfg'].dt:g} ms): "
        f"cubic {_f3(jc)} m/s^2, quintic {_f3(jq)} m/s^2", ok6, note6)
    # 7
    hc, hq = cub["desired_height_offset_max_m"], qui["desired_height_offset_max_m"]
    note7 = "criterion: the quintic's desired offset peak > the cubic's"
    if None not in (qui["udd_at_return"], cub["udd_at_return"]):
        note7 += (f". Notes sec. 5: the quintic rises higher at first iff its a0 exceeds the cubic's initial "
                  f"acceleration; here a0 = {qui['udd_at_return']:.3f} vs {cub['udd_at_return']:.3f} m/s^2")
    add("The quintic raises the base higher than the cubic",
        "Fig. 7: \"the 5th-order return path ... generates larger z_0,d than 3rd-order case does\"",
        f"desired height offset peak: cubic {_cm(hc)}, quintic {_cm(hq)}; actual rise: cubic {_cm(rc)}, "
        f"quintic {_cm(rq)}",
        None not in (hc, hq) and hq > hc,
        note7)
    return out


def _mm2(x):
    return "n/a" if x is None else f"{1000 * x:.2f} mm"


def _f3(x):
    return "n/a" if x is None else f"{x:.3f}"


# ---------------------------------------------------------------------------------------------------------------
# Output
# ---------------------------------------------------------------------------------------------------------------


def _config_block(res):
    p, cfg = res["params"], res["cfg"]
    r6 = lambda x: float(f"{float(x):.6g}")
    return dict(t_end_s=res["t_end"], dt_s=cfg.dt, record_every=cfg.record_every, dtype=res["dtype"],
                walk_steps=WALK_STEPS, push=dict(force_N=PUSH_FORCE, angle_rad=0.0, start_s=PUSH_START,
                                                  duration_s=PUSH_DURATION, point="base centre"),
                compensator=dict(d0_m=r6(p.comp.d0[2]), ds_m=r6(p.comp.ds[2]), amax=r6(p.comp.amax[2]),
                                 t_return_s=r6(p.comp.t_return[2]), h_max_m=r6(p.comp.h_max[2]),
                                 trigger="ZMP back inside d0 or height offset >= h_max (or the gate closes)",
                                 ref9_boundary_m=r6(p.comp.d_boundary[4])),
                cases={n: dict(push_force_N=CASE_SPEC[n][0], kind=CASE_SPEC[n][1], order=CASE_SPEC[n][2])
                       for n in CASES},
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


def report_text(res, rows, cl):
    L = []
    full = res["t_end"] >= T_END - 1e-9
    L.append("# jaxbiped reproduce: the paper's simulation study (Sec. 5, Figs. 4-8)\n")
    if not full:
        L.append(f"**REDUCED HORIZON: this run ends at t = {res['t_end']:.2f} s, not {T_END} s (a testing "
                 f"option). The numbers below are not the study's.**\n")
    L.append(f"Walk of {WALK_STEPS} steps (ends at t = {T_END} s), simulated to t = {res['t_end']:.2f} s in "
             f"{res['dtype']}, dt = {1000 * res['cfg'].dt:g} ms, recorded every {res['cfg'].record_every} step(s). "
             f"The simulation stops at the end of the 4th step: the stop transition after it is not stable yet "
             f"(not part of the paper's study). Push: {PUSH_FORCE:g} N from behind at the base centre, "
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
    for f, what in FIGURES:
        L.append(f"* `{f}`: {what}")
    L.append("")
    return "\n".join(L)


def _fmt_cm(v):
    return "-" if v is None else f"{100 * v:.2f}"


FIGURES = (("fig4_nominal_zmp.png", "nominal walk: ZMP and the support-foot bounds (Fig. 4)"),
           ("fig5_push_zmp.png", "ZMP during and after the push, with and without compensation (Fig. 5)"),
           ("fig6_desired_accel.png", "desired extra base vertical acceleration, cubic vs quintic (Fig. 6)"),
           ("fig7_base_height.png", "base height, desired and actual: none / cubic / quintic (Fig. 7)"),
           ("fig8_left_foot.png", "left-foot trajectory (Fig. 8)"))


def plot_figures(res, out_dir):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxbiped import metrics

    out_dir = Path(out_dir)
    out, p = res["out"], res["params"]
    t = out.t[0]
    half = 0.5 * float(p.robot.sole_length[0])
    d0 = float(p.comp.d0[0])
    Hz = float(p.gait.Hz[0])
    weight = _weight(res, 0)
    ps, pe = PUSH_START, PUSH_START + PUSH_DURATION
    idx = {n: i for i, n in enumerate(CASES)}
    style = {"nominal": ("0.4", "-"), "push_none": ("C3", "-"), "push_cubic": ("C0", "-"),
             "push_quintic": ("C2", "-"), "push_ref9": ("C4", "--")}
    label = {"nominal": "nominal (no push)", "push_none": "push, no compensation", "push_cubic": "push, cubic return",
             "push_quintic": "push, quintic return", "push_ref9": "push, ref. [9]"}
    files = []

    def ds_spans(ax, i, t0, t1):
        ss = out.cmd.ss[i] > 0.5
        edges = np.flatnonzero(np.diff(ss.astype(int)))
        bounds = np.concatenate([[0], edges + 1, [len(t)]])
        for a, b in zip(bounds[:-1], bounds[1:]):
            if not ss[a] and t[b - 1] >= t0 and t[a] <= t1:
                ax.axvspan(max(t[a], t0), min(t[b - 1], t1), color="0.93", lw=0)

    def push_span(ax):
        ax.axvspan(ps, pe, color="C3", alpha=0.12, lw=0, label=f"push {PUSH_FORCE:g} N")

    def save(fig, name):
        fig.tight_layout()
        path = out_dir / name
        fig.savefig(path, dpi=110)
        plt.close(fig)
        files.append(path)

    # Fig. 4: nominal ZMP with the support-foot bounds
    i = idx["nominal"]
    loaded = out.fz[i] > metrics.LOADED * weight
    heel = np.where(loaded, out.sole_x[i] - half, np.inf).min(1)
    toe = np.where(loaded, out.sole_x[i] + half, -np.inf).max(1)
    ok = np.isfinite(heel) & np.isfinite(toe)
    fig, ax = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
    ax[0].fill_between(t[ok], heel[ok], toe[ok], color="0.85", label="support polygon (loaded soles)")
    ax[0].plot(t[ok], heel[ok], "0.5", lw=0.7)
    ax[0].plot(t[ok], toe[ok], "0.5", lw=0.7)
    ax[0].plot(t, out.zmp[i], "k", lw=1, label="ZMP")
    ax[0].set_ylabel("x [m]")
    ax[0].legend(loc="upper left", fontsize=8)
    ax[0].set_title("Fig. 4: ZMP without disturbance (nominal walk)")
    ds_spans(ax[1], i, t[0], t[-1])
    ax[1].plot(t, 100 * out.cmd.d[i], "k", lw=1, label="d = support-foot ZMP - sole centre")
    for y, s, lab in ((half, "-", "heel / toe"), (-half, "-", None), (d0, ":", "safety region ±d0"), (-d0, ":", None)):
        ax[1].axhline(100 * y, color="C3" if s == "-" else "C0", ls=s, lw=0.8, label=lab)
    ax[1].set_ylabel("d [cm]")
    ax[1].set_xlabel("t [s] (grey: double support / load transfer, d not gated)")
    ax[1].legend(loc="lower left", fontsize=8, ncol=3)
    save(fig, FIGURES[0][0])

    # Fig. 5: ZMP during the push, with and without compensation
    t0, t1 = 1.5, min(3.6, t[-1])
    w = (t >= t0) & (t <= t1)
    fig, ax = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    ds_spans(ax[0], idx["push_none"], t0, t1)
    push_span(ax[0])
    for n in ("nominal", "push_none", "push_cubic", "push_quintic", "push_ref9"):
        c, ls = style[n]
        ax[0].plot(t[w], 100 * out.cmd.d[idx[n]][w], color=c, ls=ls, lw=1, label=label[n])
    ax[0].axhline(100 * half, color="k", lw=1)
    ax[0].text(t0 + 0.01, 100 * half - 0.8, "toe", fontsize=8)
    ax[0].axhline(100 * d0, color="0.5", ls=":", lw=0.8)
    ax[0].text(t0 + 0.01, 100 * d0 + 0.3, "d0", fontsize=8)
    ax[0].axhline(100 * float(p.comp.d_boundary[idx["push_ref9"]]), color="C4", ls=":", lw=0.8)
    ax[0].set_ylabel("d [cm]")
    ax[0].set_ylim(-12, 12)
    ax[0].legend(loc="lower left", fontsize=7, ncol=2)
    ax[0].set_title(f"Fig. 5: ZMP (support foot) when pushed from behind by {PUSH_FORCE:g} N")
    comp0 = out.cmd.ss[0] > 0.5
    for n in ("push_none", "push_cubic", "push_quintic", "push_ref9"):
        j = idx[n]
        c, ls = style[n]
        dev = np.where(comp0 & (out.cmd.ss[j] > 0.5), 1000 * (out.cmd.d[j] - out.cmd.d[0]), np.nan)
        ax[1].plot(t[w], dev[w], color=c, ls=ls, lw=1, label=label[n])
    ax[1].axhspan(-1000 * SETTLE_BAND_M, 1000 * SETTLE_BAND_M, color="C2", alpha=0.1, label="±5 mm settle band")
    for y in (-1000 * SETTLE_BAND_2MM, 1000 * SETTLE_BAND_2MM):
        ax[1].axhline(y, color="C2", ls=":", lw=0.8)
    for n in ("push_cubic", "push_quintic"):
        ts = res["rows"][n]["return_start_s"] if "rows" in res else None
        if ts is not None:
            ax[1].axvline(ts, color=style[n][0], ls="--", lw=0.8)
    ax[1].set_ylim(-15, 15)
    ax[1].set_ylabel("d - d_nominal [mm]")
    ax[1].set_xlabel("t [s] (grey: double support; dashed: return starts; single support only below)")
    ax[1].legend(loc="lower right", fontsize=7, ncol=2)
    save(fig, FIGURES[1][0])

    # Fig. 6: desired base acceleration, cubic vs quintic
    t0, t1 = 1.7, min(2.6, t[-1])
    w = (t >= t0) & (t <= t1)
    fig, ax = plt.subplots(figsize=(9, 3.8))
    push_span(ax)
    for n in ("push_cubic", "push_quintic"):
        c, ls = style[n]
        ax.plot(t[w], out.cmd.comp_udd[idx[n]][w], color=c, ls=ls, lw=1.2, label=label[n])
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("desired extra base zdd [m/s^2]")
    ax.set_title(f"Fig. 6: desired base vertical acceleration (pushed by {PUSH_FORCE:g} N)")
    ax.legend(fontsize=8)
    save(fig, FIGURES[2][0])

    # Fig. 7: base height, desired and actual
    t0, t1 = 1.5, min(3.2, t[-1])
    w = (t >= t0) & (t <= t1)
    fig, ax = plt.subplots(figsize=(9, 4.2))
    push_span(ax)
    for n in ("push_none", "push_cubic", "push_quintic"):
        c, _ = style[n]
        j = idx[n]
        ax.plot(t[w], 100 * (out.cmd.base_ref[j][w, 1] - Hz), color=c, ls="--", lw=1, label=f"{label[n]}: desired")
        ax.plot(t[w], 100 * (out.q[j][w, 1] - Hz), color=c, ls="-", lw=1.2, label=f"{label[n]}: actual")
    ax.axhline(100 * float(p.comp.h_max[idx["push_quintic"]]), color="0.5", ls=":", lw=0.8)
    ax.text(t0 + 0.01, 100 * float(p.comp.h_max[idx["push_quintic"]]) + 0.05, "h_max", fontsize=8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("base height - nominal [cm]")
    ax.set_title("Fig. 7: modification of the base height")
    ax.legend(fontsize=7, ncol=2, loc="upper right")
    save(fig, FIGURES[3][0])

    # Fig. 8: left-foot trajectory
    feet = res["feet"]
    fig, ax = plt.subplots(2, 1, figsize=(9, 6.5))
    for n in ("nominal", "push_none", "push_cubic", "push_quintic"):
        c, ls = style[n]
        j = idx[n]
        ax[0].plot(feet[j][:, 0, 0], 100 * feet[j][:, 0, 1], color=c, ls=ls, lw=1, label=label[n])
        ax[1].plot(t, 100 * feet[j][:, 0, 1], color=c, ls=ls, lw=1, label=f"{label[n]}")
    j = idx["push_quintic"]
    ax[1].plot(t, 100 * (out.q[j][:, 1] - Hz), color="C2", ls=":", lw=1.2, label="push, quintic: base height - nominal")
    push_span(ax[1])
    ax[0].set_xlabel("left foot x [m]")
    ax[0].set_ylabel("left foot z [cm]")
    ax[0].set_title("Fig. 8: trajectory of the left foot (below the ankle)")
    ax[0].legend(fontsize=7)
    ax[1].set_xlabel("t [s]")
    ax[1].set_ylabel("z [cm]")
    ax[1].legend(fontsize=7, loc="upper left")
    save(fig, FIGURES[4][0])
    return files


def reproduce(out_dir, float64=False, t_end=T_END, record_every=1, overrides=None):
    """Run the study and write metrics.json, report.md and the figures into out_dir. Returns (report text,
    list of written paths, the results dict)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    res = run_study(t_end=t_end, float64=float64, record_every=record_every, overrides=overrides)
    rows = summarize(res)
    res["rows"] = rows
    cl = claims(res, rows)
    files = [write_metrics(res, rows, out_dir / "metrics.json", cl)]
    text = report_text(res, rows, cl)
    (out_dir / "report.md").write_text(text)
    files.append(out_dir / "report.md")
    files += plot_figures(res, out_dir)
    return text, files, res
