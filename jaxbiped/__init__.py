"""jaxbiped: a JAX-vectorized batch simulator for robustness studies of planar biped walking.

The package's layout follows the data flow, bottom up:

* ``params``: every pytree type (robot, ground, gait, gains, compensator, state, step outputs) with its
  defaults and conventions, and the static ``StepConfig``/``Config``; ``errors``: the errors of bad input;
* ``physics``: one module per concern of the step (algebra, elementary, kinematics, dynamics, contact, wrench,
  polynomials, gait, compensator, recovery, controller, push, integrator);
* ``pipeline``: the step, one call per concern in the paper's order, and ``simulate``, the one loop around it;
* ``metrics``: the one definition of a fall, a divergence and the support margin, and the metrics observer;
* ``mjcf``: the robot and ground exported as a MuJoCo model;
* ``engine``: how programs are compiled and fed (options, batching, devices, lanes, runtime);
* ``study``: sweeps, the critical push, MFPT, the MuJoCo transfer, tuning, the paper's study, the benchmark;
* ``plots``: figures from saved results (no JAX);
* ``cli``: the ``jaxbiped`` command line.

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
