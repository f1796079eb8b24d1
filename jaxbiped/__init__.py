"""jaxbiped: a JAX-vectorized batch simulator for robustness studies of planar biped walking.

The package's layout follows the data flow: ``params`` (every pytree type) -> ``physics`` (one module per
concern of the step) -> ``pipeline`` (the step and its one loop) -> ``metrics`` (fell, margin, the metrics
observer) -> ``engine`` (compilation, blocks, sharding) -> ``study`` (sweeps, tuning, the paper's study,
the benchmark) -> ``plots`` (figures from saved results) -> ``cli``.

The names below are loaded on first use, so that the plotting and result-reading modules can be used
without starting JAX.
"""
__version__ = "0.1.0"

_EXPORTS = {
    "Robot": "jaxbiped.params", "Ground": "jaxbiped.params", "Params": "jaxbiped.params",
    "State": "jaxbiped.params", "Config": "jaxbiped.params", "StepConfig": "jaxbiped.params",
    "default_robot": "jaxbiped.params", "default_ground": "jaxbiped.params",
    "default_params": "jaxbiped.pipeline", "initial_state": "jaxbiped.pipeline", "step": "jaxbiped.pipeline",
    "simulate": "jaxbiped.pipeline", "rollout": "jaxbiped.pipeline",
    "evaluate": "jaxbiped.metrics",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'jaxbiped' has no attribute {name!r}")
