"""The physics of one step, pure jnp, one module per concern, in the order the step calls them:

``algebra`` (entry-wise arithmetic and staging for the hot path), ``kinematics``, ``dynamics``, ``contact``
(ground forces, foot wrenches, ZMP), ``polynomials`` (boundary polynomials shared by the gait and the
compensator), ``gait`` (the modified GCIPM), ``compensator`` (the on-line ZMP compensator), ``controller``
(the impedance controller of the paper's Sec. 3), ``push``, ``integrator``. Derivations: docs/.
"""
