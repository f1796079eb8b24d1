"""Every check of user input before anything is compiled (one-line ``SpecError``s naming the field, the
value and what is allowed): number fields, physical ranges of parameter values, cross-field consistency of the
resolved parameters, the push timing against the walk, and the size of a sweep. numpy only.

``check(params, dt)`` works on single or batched ``Params`` (numpy over any leading batch axes)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from jaxbiped.errors import SpecError

def number(field, v, positive=False, integer=False):
    """``v`` if it is a finite number (> 0, whole, as asked), else SpecError naming ``field``."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise SpecError(f"{field} must be a number, got {v!r}")
    if not math.isfinite(v):
        raise SpecError(f"{field} must be finite, got {v!r}")
    if positive and not v > 0:
        raise SpecError(f"{field} must be > 0, got {v!r}")
    if integer and int(v) != v:
        raise SpecError(f"{field} must be a whole number, got {v!r}")
    return v



# physical ranges checked before anything is compiled: (low, high, low inclusive) per path prefix/field
_POSITIVE = ("robot.m_base", "robot.I_base", "robot.m_seg", "robot.I_seg", "robot.l_thigh", "robot.l_shank",
             "robot.ankle_height", "robot.sole_length", "robot.gravity", "robot.torque_limit", "ground.k_n",
             "ground.k_t", "ground.p", "gait.S", "gait.T", "gait.Ts", "gait.Hz", "gait.M", "gait.g",
             "push.duration", "push.ramp", "comp.ds", "comp.t_return", "comp.h_max", "comp.d_boundary",
             "comp.a_cancel_max", "comp.t_min", "comp.t_rate", "comp.rate_lock", "imp.M0", "imp.Mu")
_NONNEG = ("ground.c_n", "ground.c_t", "ground.mu", "push.force", "comp.d0", "comp.amax", "comp.f_min",
           "comp.t_enable", "comp.k_dcm", "comp.step_back", "comp.step_fwd", "comp.step_dead", "comp.t_lock", "comp.t_shift",
           "comp.knee_min", "gait.m", "gait.hf", "imp.B0", "imp.K0", "imp.Bu", "imp.Ku", "walk_steps",
           "robot.joint_damping")


def validate_values(values, where="params"):
    """One-line SpecError for a value outside its physical range (masses, lengths, stiffness, durations > 0,
    damping, friction >= 0, compensator codes in their sets)."""
    for p, v in values.items():
        if isinstance(v, str):
            continue
        base = p.split("[")[0]
        arr = np.atleast_1d(np.asarray(v, float))
        if not np.all(np.isfinite(arr)):
            raise SpecError(f"{where}: {p} must be finite, got {v!r}")
        if base in _POSITIVE and not np.all(arr > 0):
            raise SpecError(f"{where}: {p} must be > 0, got {v!r}")
        if base in _NONNEG and not np.all(arr >= 0):
            raise SpecError(f"{where}: {p} must be >= 0, got {v!r}")
        if base == "comp.kind" and not np.all(np.isin(arr, (0.0, 1.0, 2.0))):
            raise SpecError(f"{where}: comp.kind must be 0 (none), 1 (paper) or 2 (ref9), got {v!r}")
        if base == "comp.channel" and not np.all(np.isin(arr, (0.0, 1.0, 2.0))):
            raise SpecError(f"{where}: comp.channel must be 0 (base_z), 1 (base_x) or 2 (base_swing_z), got {v!r}")
        if base == "imp.hold_both" and not np.all(np.isin(arr, (0.0, 1.0, 2.0))):
            raise SpecError(f"{where}: imp.hold_both must be 0 (never), 1 (the walk's double supports) or 2 (every "
                            f"double support), got {v!r}")
        if base in ("comp.dcm", "comp.footstep", "comp.timing") and not np.all(np.isin(arr, (0.0, 1.0))):
            raise SpecError(f"{where}: {base} must be 0 (off) or 1 (on), got {v!r}")
        if base == "comp.sign_rule" and not np.all(np.isin(arr, (0.0, 1.0))):
            raise SpecError(f"{where}: comp.sign_rule must be 0 (point_mass) or 1 (whole_body), got {v!r}")
        if base == "comp.trigger" and not np.all(np.isin(arr, (0.0, 1.0, 2.0, 3.0))):
            raise SpecError(f"{where}: comp.trigger must be 0 (zmp), 1 (height), 2 (either) or 3 (brake), "
                            f"got {v!r}")
        if base == "walk_steps" and not np.all(arr == np.round(arr)):
            raise SpecError(f"{where}: walk_steps must be a whole number, got {v!r}")



MAX_RUNS = 5_000_000  # runs of one sweep
MAX_BYTES = 4 << 30  # host memory of a sweep's point table and results [bytes]


def check_size(shape, n_columns=1, what="the sweep"):
    """Refuse a sweep (or one axis) of absurd size before anything is allocated: more than ``MAX_RUNS`` runs,
    or a point table (``n_columns`` float columns) and results (8 per run) above ``MAX_BYTES``."""
    n = math.prod(int(k) for k in shape)
    nbytes = n * 8 * (n_columns + 8)
    if n > MAX_RUNS or nbytes > MAX_BYTES:
        raise SpecError(f"{what} has {n:,} runs (about {nbytes / 2**30:.3g} GiB of point table and results): "
                        f"at most {MAX_RUNS:,} runs fit one sweep; split it into several sweeps")


def contact_dt_bound(params, n_contacts=4):
    """Explicit stability bound of the contact springs [s], per run: 2 / omega with
    omega = sqrt(n k_eff / m_foot), k_eff = p k_n delta^(p-1) the normal spring's tangent stiffness at the
    sinkage delta where n points of one sole carry the robot's weight (k_n delta^p = W / n), and m_foot the
    foot's mass (the lightest body on the ground). The damping is implicit and does not limit dt."""
    r, g = params.robot, params.ground
    m_seg = np.asarray(r.m_seg)
    # Robot.total_mass works entry by entry over the per-run axis of m_seg, which must lead: runs last
    per_run_last = dataclasses.replace(r, m_base=np.asarray(r.m_base), m_seg=np.moveaxis(m_seg, -1, 0))
    W = per_run_last.total_mass * np.asarray(r.gravity)
    k, p = np.asarray(g.k_n), np.asarray(g.p)
    delta = (W / n_contacts / k) ** (1.0 / p)
    k_eff = p * k * delta ** (p - 1.0)
    omega = np.sqrt(n_contacts * k_eff / m_seg[..., 2])
    return 2.0 / omega


def _fail_where(cond, field, values, allowed):
    cond = np.asarray(cond)
    if cond.any():
        v = np.asarray(values)
        bad = v[cond] if v.shape == cond.shape and v.ndim else v
        first = float(np.ravel(bad)[0])
        more = f" (and {int(cond.sum()) - 1} more runs)" if cond.sum() > 1 else ""
        raise SpecError(f"{field} = {first:g}{more}: {allowed}")


def check(params, dt, n_contacts=4, duration=None):
    """Raise SpecError for inconsistent parameters. dt: time step [s]; duration: simulated time [s] or None."""
    r, c, gp, push = params.robot, params.comp, params.gait, params.push
    half = 0.5 * np.asarray(r.sole_length)
    d0, ds = np.asarray(c.d0), np.asarray(c.ds)
    _fail_where(d0 >= half, "comp.d0", d0, f"must be smaller than the half sole {float(np.ravel(half)[0]):g} m")
    _fail_where(ds <= d0, "comp.ds", ds, "must be larger than comp.d0 (the saturation point is beyond the dead zone)")
    _fail_where(np.asarray(c.d_boundary) >= half, "comp.d_boundary", c.d_boundary,
                f"must be smaller than the half sole {float(np.ravel(half)[0]):g} m")
    order = np.asarray(c.order)
    _fail_where(~np.isin(order, (3.0, 5.0)), "comp.order", order, "must be 3 (cubic) or 5 (quintic)")
    _fail_where(~np.isin(np.asarray(c.kind), (0.0, 1.0, 2.0)), "comp.kind", c.kind,
                "must be 0 (none), 1 (paper) or 2 (ref9)")
    _fail_where(np.asarray(gp.Ts) > np.asarray(gp.T), "gait.Ts", gp.Ts, "must not exceed the step period gait.T")
    _fail_where(np.asarray(c.t_lock) >= np.asarray(gp.Ts), "comp.t_lock", c.t_lock,
                "must be shorter than the single support gait.Ts (the footstep is fixed that long before touch-down)")
    _fail_where(np.asarray(c.t_shift) > np.asarray(c.t_lock) + 2.0 * np.asarray(gp.T) - np.asarray(gp.Ts),
                "comp.t_shift", c.t_shift, "must end within the next step (at most comp.t_lock + 2 gait.T - gait.Ts)")
    bound = contact_dt_bound(params, n_contacts)
    _fail_where(dt > bound, "dt", np.broadcast_to(dt, np.shape(bound)),
                f"too large for the contact stiffness: the explicit ground spring needs dt < "
                f"{float(np.min(bound)):.3g} s (2/omega, omega^2 = n k_eff / m_foot)")
    t_walk_end = np.asarray(gp.t_hold) + np.asarray(gp.t_start) + np.asarray(params.walk_steps) * np.asarray(gp.T)
    has_push = np.asarray(push.force) != 0.0
    start = np.asarray(push.start)
    _fail_where(has_push & (start >= t_walk_end), "push.start", start,
                f"a push must start before the walk ends at {float(np.min(t_walk_end)):g} s (walk_steps = "
                f"{float(np.max(params.walk_steps)):g}); raise walk_steps or move the push")
    if duration is not None:
        _fail_where(has_push & (start >= duration), "push.start", start,
                    f"the push starts after the simulation ends ({duration:g} s): raise the duration")
