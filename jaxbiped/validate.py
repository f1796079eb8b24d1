"""Cross-field checks of resolved parameters, before anything is compiled (one-line errors).

``check(params, dt)`` works on single or batched ``Params`` (numpy over any leading batch axes) and raises
``SpecError`` naming the field, the offending value and what is allowed.
"""
from __future__ import annotations

import numpy as np

from jaxbiped.sweep import SpecError


def contact_dt_bound(params, n_contacts=4):
    """Explicit stability bound of the contact springs [s], per run: 2 / omega with
    omega = sqrt(n k_eff / m_foot), k_eff = p k_n delta^(p-1) the normal spring's tangent stiffness at the
    sinkage delta where n points of one sole carry the robot's weight (k_n delta^p = W / n), and m_foot the
    foot's mass (the lightest body on the ground). The damping is implicit and does not limit dt."""
    r, g = params.robot, params.ground
    m_seg = np.asarray(r.m_seg)
    W = (np.asarray(r.m_base) + 2.0 * m_seg.sum(-1)) * np.asarray(r.gravity)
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
    bound = contact_dt_bound(params, n_contacts)
    _fail_where(dt > bound, "dt", np.broadcast_to(dt, np.shape(bound)),
                f"too large for the contact stiffness: the explicit ground spring needs dt < "
                f"{float(np.min(bound)):.3g} s (2/omega, omega^2 = n k_eff / m_foot)")
    t_walk_end = np.asarray(gp.t_hold) + np.asarray(gp.t_start) + np.asarray(params.walk_steps) * np.asarray(gp.T)
    has_push = np.asarray(push.force) != 0.0
    start = np.asarray(push.start)
    _fail_where(has_push & (start >= t_walk_end), "push.start", start,
                f"a push must start before the walk ends at {float(np.min(t_walk_end)):g} s")
    if duration is not None:
        _fail_where(has_push & (start >= duration), "push.start", start,
                    f"the push starts after the simulation ends ({duration:g} s)")
