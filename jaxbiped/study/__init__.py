"""Studies built on the engine: they compute and save results; figures are drawn from them by
``jaxbiped.plots`` (called by the CLI), never from here.

Inputs: dotted parameter ``paths`` and parameter files, input ``validate``-ion, the sweep file (``spec``: its
kinds, grid and random sweeps, ensembles, the [boundary] table), the named compensator ``variants``.
Sweeps: the ``runner`` and its result ``store`` (Zarr). Reading results (no JAX): the ``stats`` of a study
(Wilson intervals, McNemar, Holm), the paired ``compare``-ison of two values of an axis, the ``summary`` of
one axis. Studies: the critical push by bisection (``boundary``), the mean first-passage time under random
pushes (``mfpt``), the paper's study (``paper``), single runs (``single``), the controller on MuJoCo's physics
(``transfer``) with its contact metrics (``contact_quality``), gradient ``tune``-ing of the compensator's gains
(a package), and the throughput benchmark (``bench``).
"""
