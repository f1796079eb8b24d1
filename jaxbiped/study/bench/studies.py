"""The benchmark's study rows (``--studies``): sweep and boundary files run as the CLI runs them, their
simulation timed apart from their compile (walks per second), in a worker process of their own.
"""
from __future__ import annotations

import os
import time
from pathlib import Path

import jax
import numpy as np

from jaxbiped.study import boundary, runner
from jaxbiped.study.bench.measure import log_stderr, loadavg, peak_rss_mb
from jaxbiped.study.spec import load_spec, point_table

# The study files a full run times for walks/s (in the repository's sweeps/): the README's main job and the
# critical-push search.
STUDIES = ("default.toml", "boundary.toml")


def default_studies():
    """The study files a full run times (``STUDIES`` in the repository's ``sweeps/``), those that exist."""
    root = Path(__file__).resolve().parents[3] / "sweeps"
    return [root / name for name in STUDIES if (root / name).is_file()]


def study_session(spec):
    """(measure(request) -> record, extra() -> {}) of the study worker. A study's throughput (``--studies``;
    request {"study": path}): the sweep or boundary file run as the CLI runs it, its program
    compiled first (``compile_s``) and its simulation timed apart: walks per second, and the lane-steps that
    lane compaction ran (``lane_steps_fraction``: of the steps of full-length walks)."""
    def measure(request):
        path = Path(request["study"])
        study = load_spec(path)
        if study.dtype == "float64":
            jax.config.update("jax_enable_x64", True)
        cols = point_table(study)
        if study.boundary is not None:
            cols[study.boundary.path] = np.full(study.n_runs, study.boundary.lo)
        t0 = time.perf_counter()
        ev = runner.Evaluator(study, cols, runner.check(study, cols), progress=False)
        ev.prepare()  # the compile and the warm start (``warm_start_s``), not in the simulation's time
        setup_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        if study.boundary is None:
            ev.run(cols, [slice(i, min(i + study.chunk_size, study.n_runs))
                          for i in range(0, study.n_runs, study.chunk_size)], lambda k, m: None)
            kind, extra = "sweep", {}
        else:
            res = boundary.search_lanes(study, ev, cols, progress=False)
            kind, extra = "boundary", dict(points=study.n_runs // study.ensemble_n,
                                           iterations=max(len(p) for p in res["probes"]))
        sim_s = time.perf_counter() - t0
        walks = ev.walk_steps // ev.horizon
        rec = dict(engine="jaxbiped", dtype=study.dtype, batch=int(walks), n_steps=int(ev.horizon),
                   env_steps_per_s=ev.lane_steps / sim_s, compile_s=ev.compile_s, peak_rss_mb=peak_rss_mb(),
                   experiment=f"study:{path.stem}", study=str(path), study_kind=kind, walks=int(walks),
                   walks_per_s=walks / sim_s, simulate_s=sim_s, setup_s=setup_s, warm_start_s=ev.warm_s,
                   lane_steps_fraction=ev.lane_steps / max(ev.walk_steps, 1), lanes_per_call=ev.piece,
                   n_devices=ev.n_dev, backend=jax.default_backend(), jax_version=jax.__version__,
                   xla_flags=os.environ.get("XLA_FLAGS", ""), loadavg_1m=loadavg(), **extra)
        log_stderr(f"  study {path.name} ({kind}): {walks} walks in {sim_s:.1f} s = {rec['walks_per_s']:.1f} walks/s "
                   f"(compile {ev.compile_s:.1f} s; lane-steps {rec['lane_steps_fraction']:.0%} of full-length walks)")
        return rec

    return measure, lambda: {}
