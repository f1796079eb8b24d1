"""A sweep's maps drawn beside the simulation: matplotlib and the maps module imported while XLA compiles
(not before the compile starts), and a worker process that draws half of the maps (``maps.plot_maps(pool=)``).
Light on purpose: the worker process imports this module (and ``jaxbiped.cli``), not the simulation."""
from __future__ import annotations

import concurrent.futures
import contextlib
import multiprocessing
import os
import signal

from jaxbiped import plots


@contextlib.contextmanager
def plot_pool(wanted):
    """A process that draws half of a sweep's maps beside this one (``maps.plot_maps(pool=)``), started now so
    that its imports happen while the sweep compiles; None where no map is wanted or only one core exists."""
    if not wanted or (os.cpu_count() or 1) < 2:
        yield None
        return
    pool = concurrent.futures.ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"),
                                                  initializer=ignore_interrupt)
    pool.submit(import_maps)
    try:
        yield pool
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def import_maps():
    """``jaxbiped.plots.maps`` (matplotlib and the maps, 1.3 s), loaded on first use (``jaxbiped.plots``): in the
    map worker, and in this process while XLA compiles."""
    return plots.maps


def ignore_interrupt():
    """The map worker leaves Ctrl-C to this process (which then shuts it down): no traceback of its own."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
