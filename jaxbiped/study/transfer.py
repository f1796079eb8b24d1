"""The same walking controller on two engines: the package's own physics and MuJoCo's (``jaxbiped transfer``,
docs/controller.md section 10).

On MuJoCo, the robot is the package's export (``jaxbiped.mjcf.to_mjcf``, motor actuators, the sole contact
spheres at the package's sole points). Every 1 ms step:

1. MuJoCo's contact forces on the sole spheres (``mj_contactForce``, turned into the world frame) are read at
   the current state with the torques still applied (``mj_forward``): a force sensor, point by point;
2. the package's own controller half of the step (``pipeline.control_from_forces``: the contact readings,
   the gait, the compensator, the impedance controller; one definition) computes the torques from MuJoCo's
   state and those forces;
3. the torques go to the motors, the push to ``xfrc_applied`` of the base (the package's push force, with
   its moment about the base's centre of mass), and MuJoCo steps.

The walk's records are the package's ``StepOut`` in both engines, so the fall (``metrics.fall_test``) and the
contact metrics (``study/contact_quality.py``) are computed by the same code. ``mujoco`` is optional:
``require_mujoco`` gives a one-line error without it.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxbiped import metrics, mjcf, pipeline
from jaxbiped.errors import SpecError
from jaxbiped.physics import algebra as alg
from jaxbiped.study import contact_quality as cq
from jaxbiped.study import paper, paths
from jaxbiped.study.variants import VARIANTS, with_variant

ENGINES = ("jaxbiped", "mujoco")
DEFAULT_SOLREF = (0.02, 1.0)  # MuJoCo's default contact: timeconst [s], dampratio


def require_mujoco():
    """The ``mujoco`` module, or a SpecError with the install line."""
    try:
        import mujoco
    except ImportError:
        raise SpecError("the mujoco engine needs the optional package 'mujoco' (pip install 'jaxbiped[test]' "
                        "or pip install mujoco)") from None
    return mujoco


def case_rows(cases):
    """{name: Params} of the paper's study cases (``paper.case_params``, float64: MuJoCo's precision)."""
    unknown = [c for c in cases if c not in paper.CASE_SPEC]
    if unknown:
        raise SpecError(f"unknown case {unknown[0]!r} (cases: {', '.join(paper.CASES)})")
    stacked = pipeline.canonical(paper.case_params(cases=tuple(cases)), jnp.float64)
    return {c: jax.tree_util.tree_map(lambda x: x[i], stacked) for i, c in enumerate(cases)}


GRID_VARIANTS = ("none", "quintic")  # the grid mode's variants unless --variants names others


def grid_rows(forces, phases, variants=GRID_VARIANTS, cycle_step=2, walk_steps=6):
    """{name: Params} of a small push map: a push from behind of each force [N] at each phase of the gait
    cycle that starts at step ``cycle_step`` (``push.phase``'s definition in the sweeps: start =
    t_hold + t_start + (cycle_step + 2 phase) T), 0.2 s long, for each compensator variant."""
    bad = [ph for ph in phases if not 0.0 <= ph < 1.0]
    if bad:
        raise SpecError(f"--phases must lie in [0, 1) (a fraction of the gait cycle), got {bad[0]:g}")
    base = pipeline.canonical(pipeline.default_params(), jnp.float64)
    gp = base.gait
    rows = {}
    for v in variants:
        if v not in VARIANTS:
            raise SpecError(f"unknown variant {v!r} (variants: {', '.join(VARIANTS)})")
        for f in forces:
            for ph in phases:
                p = dataclasses.replace(
                    base, walk_steps=jnp.asarray(float(walk_steps)),
                    comp=with_variant(base.comp, v),
                    push=dataclasses.replace(base.push, force=jnp.asarray(float(f)), angle=jnp.asarray(0.0),
                                             start=jnp.asarray(paths.phase_start(gp, cycle_step, float(ph))),
                                             duration=jnp.asarray(0.2)))
                rows[f"{v}_F{f:g}_ph{ph:g}"] = pipeline.canonical(p, jnp.float64)
    return rows


@jax.jit
def _falls(params, out):
    return jax.vmap(lambda o: metrics.fall_test(params, o))(out)


def outcome_record(name, engine, params, out, cfg, extra=None):
    """One transfer record from a walk's StepOut (numpy, leading sample axis)."""
    fell, div = (np.asarray(x) for x in _falls(params, out))
    bad = fell | div
    k_end = int(np.argmax(bad)) if bad.any() else len(bad)
    cut = jax.tree_util.tree_map(lambda x: np.asarray(x)[:k_end], out)  # up to the fall
    gp = params.gait
    t_fall = float(np.asarray(out.t)[k_end]) if bad.any() else None
    t_last = t_fall if bad.any() else float(np.asarray(out.t)[-1]) + cfg.step.dt
    t0 = float(gp.t_hold + gp.t_start)
    steps = int(np.clip(np.floor((t_last - t0) / float(gp.T) + 1e-6), 0, float(params.walk_steps)))
    rec = dict(case=name, engine=engine, fell=bool(fell.any()), diverged=bool(div.any()), t_fall_s=t_fall,
               steps_completed=steps, duration_s=float(cfg.n_steps * cfg.step.dt))
    rec.update(cq.summary(cq.from_stepout(cut), params.robot, cfg.step.dt))
    rec.update(extra or {})
    return rec


def run_jaxbiped(rows, t_end, dt=1e-3):
    """Every row on the package's own physics from the walk's initial pose, recorded every step: {name: (cfg,
    StepOut numpy)}. One compiled program for all rows (vmapped)."""
    cfg = pipeline.Config(pipeline.StepConfig(dt=dt), n_steps=int(round(t_end / dt)), record_every=1)
    names = list(rows)
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[rows[n] for n in names])
    out = jax.tree_util.tree_map(np.asarray, _rollouts(cfg, stacked))
    return {n: (cfg, jax.tree_util.tree_map(lambda x: x[i], out)) for i, n in enumerate(names)}


@functools.partial(jax.jit, static_argnums=0)
def _rollouts(cfg, stacked):
    def one(p):
        return pipeline.simulate(cfg, p, pipeline.initial_state(cfg, p), record=lambda s, o: o)[2]

    return jax.vmap(one)(stacked)


@functools.partial(jax.jit, static_argnums=0)
def _tick(cfg, params, state, f):
    """``pipeline.control_from_forces`` with its StepOut flattened into one vector (one transfer per step)."""
    state, out = pipeline.control_from_forces(cfg, params, state, f)
    return state, jnp.concatenate([jnp.ravel(x).astype(state.q.dtype) for x in jax.tree_util.tree_leaves(out)])


class MujocoWalk:
    """The package's controller closing the loop on MuJoCo's physics (module docstring).

    robot, ground: the package's (ground.mu is the friction; ``friction`` overrides it); solref: (timeconst
    [s], dampratio) of the contact; n_contacts: spheres per sole; dt: MuJoCo's and the controller's step."""

    def __init__(self, params, solref=DEFAULT_SOLREF, friction=None, n_contacts=4, dt=1e-3):
        self.mj = require_mujoco()
        ground = params.ground if friction is None else dataclasses.replace(params.ground,
                                                                             mu=jnp.asarray(float(friction)))
        self.model = mjcf.load_model(params.robot, ground=ground, n_contacts=n_contacts, dt=dt,
                                     actuators="motor", solref=solref)
        self.data = self.mj.MjData(self.model)
        self.n = n_contacts
        self.cfg = pipeline.Config(pipeline.StepConfig(dt=dt, n_contacts=n_contacts))
        self.sole = {}  # geom id -> (leg, point)
        for leg, s in enumerate(mjcf.LEG_NAMES):
            for k in range(n_contacts):
                self.sole[self.mj.mj_name2id(self.model, self.mj.mjtObj.mjOBJ_GEOM, f"sole_{s}_{k}")] = (leg, k)
        self.base = self.mj.mj_name2id(self.model, self.mj.mjtObj.mjOBJ_BODY, "base")

    def point_forces(self):
        """(2, n, 2) the ground's force (f_x, f_z) on each sole sphere, world frame [N]."""
        mj, m, d = self.mj, self.model, self.data
        f = np.zeros((2, self.n, 2))
        c6 = np.zeros(6)
        for i in range(d.ncon):
            con = d.contact[i]
            g1, g2 = int(con.geom1), int(con.geom2)
            if g1 in self.sole:
                key, sign = self.sole[g1], -1.0  # the force on geom2 is +f: geom1 gets -f
            elif g2 in self.sole:
                key, sign = self.sole[g2], 1.0
            else:
                continue
            mj.mj_contactForce(m, d, i, c6)
            fw = sign * (np.asarray(con.frame).reshape(3, 3).T @ c6[:3])
            f[key[0], key[1]] += (fw[0], fw[2])
        return f

    def walk(self, params, t_end):
        """Simulate from the walk's initial pose until t_end [s]: (cfg, StepOut numpy with a leading sample
        axis). The state between steps is MuJoCo's; the controller's own state (support, filter, compensator,
        t) is the package's."""
        mj, m, d = self.mj, self.model, self.data
        n_steps = int(round(t_end / self.cfg.step.dt))
        cfg = dataclasses.replace(self.cfg, n_steps=n_steps)
        params = pipeline.canonical(params, jnp.float64)
        state = pipeline.initial_state(cfg, params)
        mj.mj_resetData(m, d)
        d.qpos[:] = np.asarray(state.q)
        d.qvel[:] = 0.0
        c_base = np.asarray(params.robot.c_base)
        point = np.asarray(params.push.point)
        shapes = jax.eval_shape(pipeline.control_from_forces, cfg.step, params, state, jnp.zeros((2, self.n, 2)))[1]
        leaves, treedef = jax.tree_util.tree_flatten(shapes)
        sizes = [int(np.prod(x.shape)) for x in leaves]
        ends = np.cumsum(sizes)
        where = jax.tree_util.tree_unflatten(treedef, [slice(e - n, e) for e, n in zip(ends, sizes)])
        limit = np.asarray(params.robot.torque_limit)
        recs = []
        for _ in range(n_steps):
            mj.mj_forward(m, d)  # contact forces at this state under the torques still applied
            f = self.point_forces()
            state = dataclasses.replace(state, q=jnp.asarray(d.qpos), qd=jnp.asarray(d.qvel))
            state, packed = _tick(cfg.step, params, state, jnp.asarray(f))
            packed = np.asarray(packed)  # one transfer per step: the whole StepOut, flattened
            recs.append(packed)
            tau, f_push = packed[where.tau], packed[where.f_push]
            d.ctrl[:] = np.clip(tau, -limit, limit)
            th = float(d.qpos[2])
            # the push point relative to the base's centre of mass, in W (the package's rotation)
            rx, rz = alg.rot(np.cos(th), np.sin(th), *(point - c_base))
            fx, fz = float(f_push[0]), float(f_push[1])
            d.xfrc_applied[self.base] = (fx, 0.0, fz, 0.0, rz * fx - rx * fz, 0.0)
            mj.mj_step(m, d)
            if not np.all(np.isfinite(d.qpos)) or abs(d.qpos[1] - float(params.gait.Hz)) > 0.3:
                break  # fallen far beyond any fall threshold: the rest of the walk tells nothing
        flat = np.stack(recs)
        cols = np.split(flat, np.cumsum(sizes)[:-1], axis=1)
        out = jax.tree_util.tree_unflatten(treedef, [c.reshape((len(flat),) + tuple(x.shape))
                                                     for c, x in zip(cols, leaves)])
        return cfg, out


def run_transfer(out_dir, engines=ENGINES, cases=None, forces=None, phases=None, variants=None,
                 solref=DEFAULT_SOLREF, friction=None, t_end=None, progress=True):
    """Walk the paper's study cases (or, with ``forces`` and ``phases``, a small push map of each of
    ``variants``, default ``GRID_VARIANTS``: any name of ``study.variants.VARIANTS``) on each engine; write
    DIR/transfer.json (meta and one record per walk and engine, ``outcome_record``) and return (doc, series),
    series {(engine, name): (cfg, StepOut)} for the figure."""
    if (forces is None) != (phases is None):
        raise SpecError("the grid mode needs both --forces and --phases")
    if variants is not None and forces is None:
        raise SpecError("--variants needs the grid mode (--forces and --phases); the study cases set their own")
    for e in engines:
        if e not in ENGINES:
            raise SpecError(f"unknown engine {e!r} (engines: {', '.join(ENGINES)})")
    if "mujoco" in engines:
        mj = require_mujoco()
    if forces is None:
        cases = list(paper.CASES if cases is None else cases)
        rows = case_rows(cases)
        t_end = paper.T_END if t_end is None else t_end
    else:
        rows = grid_rows(forces, phases, GRID_VARIANTS if variants is None else tuple(variants))
        last = max(float(p.push.start + p.push.duration) for p in rows.values())
        t_end = last + float(metrics.WINDOW_AFTER) if t_end is None else t_end
    if not t_end > 0:
        raise SpecError(f"--t-end must be > 0, got {t_end}")
    records, series = [], {}
    t0 = time.time()
    if "jaxbiped" in engines:
        for name, (cfg, out) in run_jaxbiped(rows, t_end).items():
            records.append(outcome_record(name, "jaxbiped", rows[name], out, cfg))
            series[("jaxbiped", name)] = (cfg, out)
        if progress:
            print(f"jaxbiped: {len(rows)} walks in {time.time() - t0:.1f} s", flush=True)
    if "mujoco" in engines:
        for name, p in rows.items():
            t1 = time.time()
            walker = MujocoWalk(p, solref=solref, friction=friction)
            cfg, out = walker.walk(p, t_end)
            records.append(outcome_record(name, "mujoco", p, out, cfg))
            series[("mujoco", name)] = (cfg, out)
            if progress:
                r = records[-1]
                print(f"mujoco {name}: {'fell at %.2f s' % r['t_fall_s'] if r['fell'] else 'walked'} "
                      f"({time.time() - t1:.1f} s)", flush=True)
    meta = dict(engines=list(engines), mode="cases" if forces is None else "grid", t_end_s=t_end,
                variants=None if forces is None else list(GRID_VARIANTS if variants is None else variants),
                solref_timeconst_s=float(solref[0]), solref_dampratio=float(solref[1]),
                friction=float(friction) if friction is not None else float(next(iter(rows.values())).ground.mu),
                dtype="float64", wall_s=time.time() - t0,
                mujoco_version=mj.__version__ if "mujoco" in engines else None)
    doc = dict(meta=meta, records=records)
    out_dir = Path(out_dir)
    (out_dir / "transfer.json").write_text(json.dumps(doc, indent=1) + "\n")
    return doc, series


def table(doc):
    """The records as text: one line per walk and engine."""
    lines = [f"{'case':24s} {'engine':8s} {'fell':5s} {'steps':>5s} {'tilt rad':>8s} {'slide mm':>8s} "
             f"{'edge ms':>7s} {'peak N':>7s}"]
    for r in doc["records"]:
        lines.append(f"{r['case']:24s} {r['engine']:8s} {str(r['fell']):5s} {r['steps_completed']:5d} "
                     f"{r['max_sole_tilt_rad']:8.4f} {1e3 * r['max_slide_m']:8.2f} {1e3 * r['zmp_on_edge_s']:7.0f} "
                     f"{r['peak_normal_force_N']:7.0f}")
    return "\n".join(lines)


def agreement(doc):
    """Where the engines' outcomes differ: (n walks on both engines, list of (case, {engine: t_fall_s}))."""
    by = {}
    for r in doc["records"]:
        by.setdefault(r["case"], {})[r["engine"]] = r
    both = {c: v for c, v in by.items() if len(v) == 2}
    diff = [(c, {e: v[e]["t_fall_s"] for e in v}) for c, v in both.items()
            if v["jaxbiped"]["fell"] != v["mujoco"]["fell"]]
    return len(both), diff
