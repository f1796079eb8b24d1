"""jaxbiped: a JAX-vectorized batch simulator for robustness studies of planar biped walking."""
from jaxbiped.model import Robot, Ground, default_robot, default_ground

__version__ = "0.1.0"

