"""The physics of one step, pure jnp, one module per concern, in the order the step calls them:

``algebra`` (entry-wise arithmetic and staging for the hot path), ``elementary`` (the step's sines, cosines,
exponentials, logarithms and reciprocal square roots, vectorized on the CPU backend), ``kinematics``,
``dynamics``, ``contact`` (ground forces, foot wrenches, ZMP), ``wrench`` (the contact wrench's cone and its
projection), ``polynomials`` (boundary polynomials shared by the gait and the compensator), ``gait`` (the
modified GCIPM), ``compensator`` (the on-line ZMP compensator), ``recovery`` (the push-recovery baselines),
``controller`` (the impedance controller of the paper's Sec. 3), ``push``, ``integrator``. Derivations: docs/.
"""
