"""How physically clean a walk's contact is, from its recorded time series (numpy, output side only): the
metrics of ``jaxbiped transfer`` for either engine (docs/controller.md section 10).

Every function takes a ``Series``: per-sample arrays that both engines record in the package's conventions
(the package's own ``StepOut``, or MuJoCo's state and contact forces converted by ``study/transfer.py``).

* ``max_sole_tilt_rad``: the largest |sole angle| of a loaded foot (``metrics.loaded``).
* ``max_slide_m``: the largest x travel of the support foot's sole centre within one stance (a stance: the
  samples between two changes of the constrained leg).
* ``zmp_on_edge_s``: the longest unbroken time the support foot's ZMP stays within ``EDGE_BAND_M`` of a sole
  end, over the stances (a switch and the stance it starts).
* ``peak_normal_force_N``: the largest normal force on one foot.
* ``infeasible_share``: the share of samples whose requested support wrench leaves the ground's cone
  (F_z <= 0, or the centre of pressure off the sole), when the controller's requests are recorded.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from jaxbiped import metrics
from jaxbiped.physics import wrench

EDGE_BAND_M = 0.002


class Series(NamedTuple):
    """One walk, n samples: t (n,) [s]; support (n,) constrained leg (0 left, 1 right); fz (n, 2) normal force
    per foot [N]; zmp_feet (n, 2) each foot's ZMP x [m]; sole_x (n, 2) each sole centre's x [m]; sole_angle
    (n, 2) [rad]; h_req (n, 3) or None: the wrench asked of the support foot about its reference point."""

    t: np.ndarray
    support: np.ndarray
    fz: np.ndarray
    zmp_feet: np.ndarray
    sole_x: np.ndarray
    sole_angle: np.ndarray
    h_req: np.ndarray | None = None


def from_stepout(out) -> Series:
    """A ``Series`` from one run's recorded ``StepOut`` (arrays with a leading sample axis)."""
    return Series(np.asarray(out.t), np.asarray(out.cmd.support), np.asarray(out.fz), np.asarray(out.zmp_feet),
                  np.asarray(out.sole_x), np.asarray(out.sole_angle), np.asarray(out.cmd.h_req))


def _stances(support):
    """(start, stop) sample ranges of constant support."""
    s = np.asarray(support) > 0.5
    cut = np.flatnonzero(s[1:] != s[:-1]) + 1
    edges = np.concatenate([[0], cut, [len(s)]])
    return list(zip(edges[:-1], edges[1:]))


def _longest_run(mask):
    best = run = 0
    for m in mask:
        run = run + 1 if m else 0
        best = max(best, run)
    return best


def summary(series: Series, robot, dt=None) -> dict:
    """The contact metrics of one walk (module docstring). robot: the package's ``Robot`` (its sole length,
    ankle position and weight)."""
    t = np.asarray(series.t)
    dt = float(np.median(np.diff(t))) if dt is None else dt
    legs = (np.asarray(series.support) > 0.5).astype(int)
    idx = np.arange(len(t))
    fz = np.asarray(series.fz)
    on = np.asarray(metrics.loaded(fz, robot))
    tilt = np.where(on, np.abs(series.sole_angle), 0.0)
    half = 0.5 * float(robot.sole_length)
    sole_c = np.asarray(series.sole_x)[idx, legs]
    zmp_c = np.asarray(series.zmp_feet)[idx, legs]
    on_c = on[idx, legs]
    edge = on_c & (np.abs(zmp_c - sole_c) >= half - EDGE_BAND_M)
    slide, edge_s = 0.0, 0.0
    for a, b in _stances(series.support):
        seg = sole_c[a:b][on_c[a:b]]
        if len(seg):
            slide = max(slide, float(seg.max() - seg.min()))
        edge_s = max(edge_s, _longest_run(edge[a:b]) * dt)
    out = dict(max_sole_tilt_rad=float(tilt.max()), max_slide_m=slide, zmp_on_edge_s=edge_s,
               peak_normal_force_N=float(fz.max()), body_weight_N=float(metrics.weight(robot)))
    if series.h_req is not None:
        out["infeasible_share"] = float(np.mean(infeasible(series.h_req, robot)))
    return out


def infeasible(h, robot, tol=1e-6):
    """Which wrenches (..., 3) = (F_x, F_z, M_y) about the foot's reference point a flat sole cannot get
    from a unilateral ground (F_z <= 0, or the centre of pressure x_ref - M_y / F_z off the sole)."""
    h = np.asarray(h)
    l_heel, l_toe = (float(x) for x in wrench.sole_extent(robot))
    fz, my = h[..., 1], h[..., 2]
    return (fz <= 0.0) | (my > l_heel * fz + tol) | (-my > l_toe * fz + tol)
