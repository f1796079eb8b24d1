"""Figures from saved results (matplotlib, numpy, xarray; no simulation): stability ``maps``, a ``single``
run and its animation, the ``paper``'s Figs. 4-8, ``tuning``."""
