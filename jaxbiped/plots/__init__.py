"""Figures from saved results (matplotlib, numpy, xarray; no simulation, no JAX): stability ``maps``, the
difference map of a paired comparison (``compare``), the critical push (``boundary``), the survival curves
of an MFPT study (``mfpt``), a ``single`` run and its animation, the ``paper``'s Figs. 4-8, the engines side
by side (``transfer``) and the tuning's figures (``tuning``). The study computes and saves, the CLI calls
these to draw from its results; the study modules read here (``compare``, ``stats``, ``store``) are JAX-free.

The modules load on first use (``jaxbiped.plots.maps`` after ``from jaxbiped import plots``), so that the
CLI can import matplotlib while XLA compiles.
"""
MODULES = ("boundary", "compare", "maps", "mfpt", "paper", "single", "transfer", "tuning")


def __getattr__(name):
    if name in MODULES:
        import importlib

        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
