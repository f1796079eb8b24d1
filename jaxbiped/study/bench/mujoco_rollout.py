"""The benchmark's MuJoCo rows: MuJoCo's multithreaded C rollout (``mujoco.rollout``) of the robot exported by
``jaxbiped.mjcf`` on a joint-PD standing task (``ServoTask``, shared with the MJX rows), in a worker process of
its own (``mujoco_session``). MuJoCo is optional: ``mujoco_available``. What is timed: the package's face
(``jaxbiped.study.bench``).
"""
from __future__ import annotations

import importlib
import os
import time

import numpy as np

from jaxbiped import mjcf, pipeline
from jaxbiped.study.bench.measure import DT, N_CONTACTS, guess, log_stderr, loadavg, peak_rss_mb, steps_for, timed


def import_mujoco():
    """(``mujoco``, ``mujoco.rollout``), the optional MuJoCo package, imported on first use (ImportError
    without it): a jaxbiped worker never loads it, so its peak memory is its own program's."""
    return importlib.import_module("mujoco"), importlib.import_module("mujoco.rollout")


def mujoco_version():
    """The installed MuJoCo's version, or None."""
    try:
        mujoco, _ = import_mujoco()
    except ImportError:
        return None
    return mujoco.__version__


def mujoco_available():
    """Whether MuJoCo and its batch ``rollout`` can be imported."""
    try:
        import_mujoco()
    except ImportError:
        return False
    return True


class ServoTask:
    """The task both MuJoCo rows time (the C rollout and MJX): the robot exported by ``mjcf.load_model`` (the
    bench's contact points and time step, Euler) with MuJoCo's position servos on the 6 leg joints (gains of
    ``Params.pd``) holding the walk's initial pose, from that pose, each env's base starting with its own x speed
    (``base_speeds``); ``compile_s`` is the MJCF -> MjModel compile."""

    def __init__(self):
        mujoco, _ = import_mujoco()
        params = pipeline.default_params()
        tc = time.perf_counter()
        self.m = mjcf.load_model(params.robot, ground=params.ground, n_contacts=N_CONTACTS, dt=DT,
                                 actuators="position", kp=np.asarray(params.pd.kp, float),
                                 kv=np.asarray(params.pd.kd, float))
        self.compile_s = time.perf_counter() - tc
        self.q0 = np.asarray(pipeline.walk_initial_pose(params), float)  # (9,) [m, rad]
        self.d = mujoco.MjData(self.m)
        self.d.qpos[:] = self.q0

    @staticmethod
    def base_speeds(batch):
        """(batch,) the envs' initial base x speeds [m/s], uniform in +-0.3, seeded by the batch size."""
        return np.random.default_rng(batch).uniform(-0.3, 0.3, batch)

    def targets(self, batch):
        """(batch, 6) the servos' targets [rad]: the initial pose's leg joints."""
        return np.tile(self.q0[3:], (batch, 1))


def mujoco_session(spec):
    """(measure(batch) -> record, extra() -> {}) of the MuJoCo worker: ``mujoco.rollout`` of ``ServoTask`` on
    one ``MjData`` per thread, ``nthread`` the CPUs this process may use."""
    mujoco, rollout = import_mujoco()
    task = ServoTask()
    m, d = task.m, task.d
    nthread = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    sspec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    nstate = mujoco.mj_stateSize(m, sspec)
    x = np.empty(nstate)
    mujoco.mj_getState(m, d, x, sspec)
    datas = [mujoco.MjData(m) for _ in range(nthread)]  # one MjData per thread
    qvel_adr = 1 + m.nq  # FULLPHYSICS: time, qpos, qvel, ...
    pool = rollout.Rollout(nthread=nthread)

    def measure(batch):
        x0 = np.tile(x, (batch, 1))
        x0[:, qvel_adr] = task.base_speeds(batch)
        ctrl = task.targets(batch)[:, None, :]  # (batch, 1, 6): the same targets at every step
        fixed = spec.get("n_steps")
        n_steps = fixed or steps_for(guess("mujoco", batch), batch, spec["target_s"])
        cap = max(10, int(512e6 / (8 * nstate * batch)))  # the state output array <= 512 MB
        for attempt in range(2):
            n_steps = min(n_steps, cap)
            out = np.empty((batch, n_steps, nstate))
            tf = time.perf_counter()
            pool.rollout(m, datas, x0, ctrl, nstep=n_steps, state=out)
            first_s = time.perf_counter() - tf
            if fixed or attempt or 0.4 * spec["target_s"] <= first_s <= 2.5 * spec["target_s"]:
                break
            n_steps = steps_for(batch * n_steps / first_s, batch, spec["target_s"])
        timing, _ = timed(lambda: pool.rollout(m, datas, x0, ctrl, nstep=n_steps, state=out), batch, n_steps,
                          spec["repeats"])
        fin = np.isfinite(out[:, -1]).all(axis=1)
        rec = dict(engine="mujoco", dtype="float64", batch=batch, **timing,
                   compile_s=task.compile_s, peak_rss_mb=peak_rss_mb(), n_steps=n_steps, first_call_s=first_s,
                   controller="position servo (PD)", nthread=nthread, mujoco_version=mujoco.__version__,
                   diverged_fraction=float(1.0 - fin.mean()), experiment="main", loadavg_1m=loadavg())
        log_stderr(f"  mujoco   float64 batch {batch:6d}: {rec['env_steps_per_s']:.3e} env-steps/s "
                   f"(n_steps {n_steps}, {nthread} threads, times {', '.join(f'{t:.3f}' for t in rec['times_s'])} s)")
        return rec

    return measure, lambda: {}
