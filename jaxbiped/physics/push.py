"""The external push on the base link: a force of C1-ramped time profile at a point of the base (the
disturbance of the robustness studies; the controller does not measure it)."""
from __future__ import annotations

from jaxbiped.params import Push
from jaxbiped.physics import algebra as alg
from jaxbiped.physics import elementary as el
from jaxbiped.physics.polynomials import smoothstep


def push_profile(push: Push, t):
    """Time profile in [0, 1] of the push at t [s]: C1 ramps of length ``ramp`` centred on start and
    start + duration."""
    up, _ = smoothstep((t - push.start) / push.ramp + 0.5)
    down, _ = smoothstep((t - push.start - push.duration) / push.ramp + 0.5)
    return up - down


def push_force(push: Push, q, t, cs_pitch=None):
    """The push at t [s] on the base at pose q: (generalized force J_point^T F as 9 entries, the joint entries
    the structural 0.0; the force (F_x, F_z) in W [N]). cs_pitch: (cos, sin) of the base pitch q[2] if
    already computed. Entry by entry (``jaxbiped.physics.algebra``): any batch layout."""
    mag = push.force * push_profile(push, t)
    sa, ca = el.sin_cos(push.angle)
    F = [mag * ca, mag * sa]
    c, s = el.sin_cos(q[2])[::-1] if cs_pitch is None else cs_pitch
    rx, rz = alg.rot(c, s, push.point[0], push.point[1])  # the push point relative to the base origin
    tau_pitch = F[0] * rz - F[1] * rx  # F . perp(r)
    return [F[0], F[1], tau_pitch] + [0.0] * 6, F
