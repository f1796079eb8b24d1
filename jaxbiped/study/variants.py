"""The compensator variants a sweep or study names (``comp.variant = "quintic"``, the paper's cases, the
transfer walks): each name stands for a setting of the compensator's selector fields (``kind``, ``order``,
``channel``, ``dcm``, ``footstep``, ``timing``; their codes: ``jaxbiped.params`` KINDS, ORDERS, CHANNELS).

dcm and footstep select the push-recovery baselines (docs/compensator.md sections 9 and 10): DCM feedback on
the ZMP, and the footstep moved to the predicted capture point (with x_step, whose horizontal offset moves
the base, the capture point includes the offset); timing adds the step timing (sections 12-13): the step's
touch-down time chosen with its landing point, ``step_timing``.
"""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp

_PLAIN = dict(dcm=0.0, footstep=0.0, timing=0.0)
# {variant name: {Compensator field: value}}; every variant sets the same fields (those of "none")
VARIANTS = {"none": dict(kind=0.0, order=5.0, channel=0.0, **_PLAIN),
            "cubic": dict(kind=1.0, order=3.0, channel=0.0, **_PLAIN),
            "quintic": dict(kind=1.0, order=5.0, channel=0.0, **_PLAIN),
            "ref9": dict(kind=2.0, order=3.0, channel=0.0, **_PLAIN),
            "x_base": dict(kind=1.0, order=5.0, channel=1.0, **_PLAIN),
            "z_swing": dict(kind=1.0, order=5.0, channel=2.0, **_PLAIN),
            "x_step": dict(kind=1.0, order=5.0, channel=1.0, dcm=0.0, footstep=1.0, timing=0.0),
            "dcm": dict(kind=0.0, order=5.0, channel=0.0, dcm=1.0, footstep=0.0, timing=0.0),
            "step": dict(kind=0.0, order=5.0, channel=0.0, dcm=0.0, footstep=1.0, timing=0.0),
            "dcm_step": dict(kind=0.0, order=5.0, channel=0.0, dcm=1.0, footstep=1.0, timing=0.0),
            "step_timing": dict(kind=0.0, order=5.0, channel=0.0, dcm=0.0, footstep=1.0, timing=1.0)}


def with_variant(comp, name):
    """The compensator ``comp`` (a ``params.Compensator``, unbatched or batched) with the fields of variant
    ``name`` (``VARIANTS``) set, as () arrays of comp's dtype (the rest of comp kept)."""
    return dataclasses.replace(comp, **{k: jnp.asarray(v, jnp.result_type(comp.kind))
                                        for k, v in VARIANTS[name].items()})
