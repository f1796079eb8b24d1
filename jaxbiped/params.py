"""Every pytree type of the package, with its defaults, and the static configuration.

Parameters (``Params`` and its groups), the state (``State``) and a step's outputs (``StepOut``) are pytrees
whose every leaf is an array: any of them can be vmapped or differentiated. What changes shapes or Python
control flow is static configuration (``StepConfig``, ``Config``): hashable, passed as a static argument.

Conventions (the one place they are written down)
-------------------------------------------------
World frame W: x forward, z up, the robot moves in the x-z plane. Every angle is a rotation about +y
(right-hand rule, as MuJoCo's hinge with axis (0, 1, 0)): a positive angle turns +x toward -z. The planar
rotation of a body-frame vector r = (r_x, r_z) by angle phi is

    R(phi) r = (cos(phi) r_x + sin(phi) r_z,  -sin(phi) r_x + cos(phi) r_z).

So a positive hip angle swings the leg backward, a positive knee angle is knee flexion (shank backward), and
a positive base pitch tips the base's nose down.

Generalized coordinates (9), in this order everywhere in the package::

    q = [x, z, pitch, hip_L, knee_L, ankle_L, hip_R, knee_R, ankle_R]
         0  1  2      3      4       5        6      7       8

(x, z) is the base frame's origin in W [m] (the hip joint; the base's centre of mass sits at ``c_base`` from it),
pitch is the base's angle [rad], the joint angles are relative angles [rad] (parent to child). With all angles
zero the legs hang straight down and the soles are horizontal.

Bodies (7): base; per leg thigh, shank, foot. Each segment frame has its origin at its proximal joint and the
segment extends along its -z axis: the knee sits at (0, -l_thigh) in the thigh frame, the ankle at
(0, -l_shank) in the shank frame. The sole is the segment z = -ankle_height of the foot frame, from the heel at
x = -sole_length/2 - ankle_x to the toe at x = sole_length/2 - ankle_x (``ankle_x`` is where the ankle sits,
measured forward from the sole's centre).
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

# Index layout of q (see the module docstring).
X, Z, PITCH = 0, 1, 2
LEG_SLICES = (slice(3, 6), slice(6, 9))  # left, right
LEFT, RIGHT = 0, 1
N_Q = 9


def pytree_dataclass(cls):
    """A frozen dataclass registered as a pytree whose every field is a traced leaf (vmappable,
    differentiable); static choices never go in one (see ``Config``)."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    return jax.tree_util.register_dataclass(cls, data_fields=names, meta_fields=[])


def as_float(x):
    """A float array in the default float dtype (float32, or float64 with jax_enable_x64)."""
    return jnp.asarray(x, dtype=jnp.result_type(float))


@pytree_dataclass
class Robot:
    """Physical parameters of the planar biped. Both legs share the segment parameters.

    Fields (shape, unit):
      m_base: () base mass [kg]
      I_base: () base pitch inertia about its centre of mass [kg m^2]
      c_base: (2,) base centre of mass in the base frame [m]
      p_hip: (2,) hip joint (both legs) in the base frame [m]
      m_seg: (3,) masses of thigh, shank, foot [kg]
      I_seg: (3,) inertias about their centres of mass [kg m^2]
      c_seg: (3, 2) centres of mass in the segment frames [m]
      l_thigh, l_shank: () segment lengths, joint to joint [m]
      ankle_height: () height of the ankle above the sole [m]
      sole_length: () length of the sole [m]
      ankle_x: () ankle position along the sole, forward from the sole's centre [m]
      joint_damping: (6,) passive viscous damping of the 6 leg joints [N m s/rad], integrated implicitly
      torque_limit: (6,) actuator torque limits of the leg joints [N m]
      gravity: () [m/s^2]
    """

    m_base: jax.Array
    I_base: jax.Array
    c_base: jax.Array
    p_hip: jax.Array
    m_seg: jax.Array
    I_seg: jax.Array
    c_seg: jax.Array
    l_thigh: jax.Array
    l_shank: jax.Array
    ankle_height: jax.Array
    sole_length: jax.Array
    ankle_x: jax.Array
    joint_damping: jax.Array
    torque_limit: jax.Array
    gravity: jax.Array

    @property
    def total_mass(self):
        # entry by entry over m_seg's first axis (not jnp.sum, which would also sum a batch axis of a
        # batch-last step, see jaxbiped.pipeline)
        return self.m_base + 2.0 * (self.m_seg[0] + self.m_seg[1] + self.m_seg[2])


def default_robot() -> Robot:
    """The proposed robot of docs/physics.md section 1 (the paper gives no numbers).

    Base 10 kg; per leg thigh 0.9 kg, shank 0.7 kg, foot 0.4 kg (14 kg in all); thigh and shank 0.30 m, which
    leaves the knee 5.8 cm from full extension at the end of single support, room for the compensator's
    1.5 cm base rise (docs/design-notes.md section 1); ankle 0.06 m above a 0.20 m sole, at its centre. Inertias are those of uniform bars (thigh, shank), a
    0.20 x 0.06 m plate (foot), and a 0.3 x 0.2 m block rounded to 0.1 kg m^2 (base). The base's centre of
    mass is at the hip, so the base height of the gait (Hz = 0.6 m) is the hip height.
    """
    m_seg = jnp.array([0.9, 0.7, 0.4])
    l = 0.30
    return Robot(
        m_base=as_float(10.0),
        I_base=as_float(0.1),
        c_base=as_float([0.0, 0.0]),
        p_hip=as_float([0.0, 0.0]),
        m_seg=as_float(m_seg),
        I_seg=as_float([0.9 * l**2 / 12, 0.7 * l**2 / 12, 0.4 * (0.2**2 + 0.06**2) / 12]),
        c_seg=as_float([[0.0, -0.12], [0.0, -0.12], [0.0, -0.03]]),
        l_thigh=as_float(l),
        l_shank=as_float(l),
        ankle_height=as_float(0.06),
        sole_length=as_float(0.20),
        ankle_x=as_float(0.0),
        joint_damping=as_float([0.0] * 6),
        torque_limit=as_float([60.0, 60.0, 40.0] * 2),
        gravity=as_float(9.81),
    )


@pytree_dataclass
class Ground:
    """Compliant ground: Hunt-Crossley normal force, linear tangential spring-damper with Coulomb friction,
    and a height profile h(x) = tan(slope) x + step_height * s((x - step_x)/step_width)
    + bump_height * b((x - bump_x)/bump_width), s a smooth step from 0 to 1, b a raised-cosine bump.

    Fields (shape, unit):
      k_n: () normal stiffness [N/m^p]
      c_n: () normal damping [N s/m^(p+1)]: F_n = max(0, delta^p (k_n + c_n delta_dot))
      p: () exponent of the penetration (1.5: Hertzian)
      k_t: () tangential stiffness per contact point [N/m]
      c_t: () tangential damping per contact point [N s/m]
      mu: () Coulomb friction coefficient
      slope: () ground slope [rad], positive uphill in +x
      step_height, step_x, step_width: () a smoothed step [m]
      bump_height, bump_x, bump_width: () a raised-cosine bump [m]
    """

    k_n: jax.Array
    c_n: jax.Array
    p: jax.Array
    k_t: jax.Array
    c_t: jax.Array
    mu: jax.Array
    slope: jax.Array
    step_height: jax.Array
    step_x: jax.Array
    step_width: jax.Array
    bump_height: jax.Array
    bump_x: jax.Array
    bump_width: jax.Array


def default_ground() -> Ground:
    """Flat ground. k_n = 2e6 N/m^1.5: sinkage ~0.7 mm per point under the robot's weight on one foot, stable
    at dt = 1 ms with the controller (docs/design-notes.md section 1). Damping is integrated implicitly
    (``jaxbiped.physics.integrator``), so it is chosen for the physics, not for an explicit stability bound:
    c_n = 4e7 N s/m^2.5 gives c_n delta^1.5 ~ 700 N s/m per point at that sinkage, about critical damping of
    the robot bouncing on one foot; c_t = 1e3 N s/m per point (docs/physics.md section 4).
    """
    return Ground(
        k_n=as_float(2e6),
        c_n=as_float(4e7),
        p=as_float(1.5),
        k_t=as_float(1e5),
        c_t=as_float(1000.0),
        mu=as_float(0.8),
        slope=as_float(0.0),
        step_height=as_float(0.0),
        step_x=as_float(10.0),
        step_width=as_float(0.01),
        bump_height=as_float(0.0),
        bump_x=as_float(10.0),
        bump_width=as_float(0.1),
    )


@pytree_dataclass
class GaitParams:
    """Gait parameters, all jnp scalar arrays (a pytree: vmap over any leaf).

    S step length [m] (footprints are S apart, docs/gait.md section 1); T step period [s]; Ts single-support time [s]
    (0 < Ts <= T; Ts = T is the original single-support GCIPM); Hz base CoM height [m]; hf swing height [m];
    M base mass [kg]; m swing-leg mass [kg] (m = 0 is the LIPM); g gravity [m/s^2];
    exact_forcing: 1.0 = exact F of docs/gait.md section 3, 0.0 = paper's approximation; values in between blend F
      linearly (Eq. 8 is linear, so the closed forms stay exact for the blend);
    t_hold: duration [s] (>= 0) of the initial standing hold (the robot stands still at initial_base_x and
      settles into the compliant ground);
    t_start, t_stop: durations [s] (> 0) of the start / stop double-support transitions (walking begins at
      t_hold + t_start).
    """
    S: jax.Array
    T: jax.Array
    Ts: jax.Array
    Hz: jax.Array
    hf: jax.Array
    M: jax.Array
    m: jax.Array
    g: jax.Array
    exact_forcing: jax.Array
    t_hold: jax.Array
    t_start: jax.Array
    t_stop: jax.Array



def default_gait(**overrides) -> GaitParams:
    """Nominal gait of docs/gait.md section 2 (exact forcing), in the default float dtype; keyword overrides allowed.

    t_hold + t_start = 0.8 + 0.4 = 1.2 s: step 0 (left leg swings, right foot supports) has single support on
    [1.2, 2.0) s, so the paper's push at t = 1.8-2.0 s happens "while the left leg swings".
    t_start = t_stop = 0.4 s: the start / stop quintics are monotone (the base never moves backward) only for
    t_start <= 2 V0*/|Xdd*(0)| ~ 0.431 s and t_stop <= 2 V0*/Xdd*(T) ~ 0.483 s. At 0.4 s the base's point-mass
    ZMP x - xdd/w^2 keeps >= 1.9 cm (start, rear heel) and >= 2.7 cm (stop, front toe) inside the
    double-support polygon [rear foot - 0.10, front foot + 0.10] (docs/gait.md, tests/physics/test_gait.py).
    """
    vals = dict(S=0.1, T=1.0, Ts=0.8, Hz=0.6, hf=0.05, M=10.0, m=2.0, g=9.81, exact_forcing=1.0,
                t_hold=0.8, t_start=0.4, t_stop=0.4)
    vals.update(overrides)
    return GaitParams(**{f.name: as_float(vals[f.name]) for f in dataclasses.fields(GaitParams)})

@pytree_dataclass
class Impedance:
    """Impedance-controller gains (all traced: sweepable and differentiable).

    M0, B0, K0: (3,) base impedance over (x, z, pitch) [kg, N s/m, N/m; kg m^2, N m s/rad, N m/rad];
    Mu, Bu, Ku: (3,) unconstrained-foot impedance over (x, z, angle), same units;
    w_t: () target weight taken by the landing foot [N]; f_confirm: () vertical force that confirms a new
    support foot [N]; f_pressed: () vertical force scale over which the foot counts as pressed [N];
    tau_filter: () time constant of a first-order low-pass filter on the measured foot wrenches [s]; 0 (the
    default) passes them through (docs/controller.md section 4).
    foot_damping: (3,) [1/s] the support foot's commanded task acceleration is -foot_damping * its velocity.
    f_transfer, transfer_window, t_release: the walk's load transfer (docs/controller.md section 5).
    mu_c: () friction the controller may use (below the ground's mu); f_min: () least normal force it asks of
    the support foot [N]; cop_margin: () how far inside each sole end the support foot's centre of pressure
    must stay [m]; give_way: (3,) weights of the base's x, z, pitch accelerations when they give way to keep
    the support wrench feasible [kg, kg, kg m^2] (docs/controller.md section 9).
    hold_both: () 2.0 (> 1.5): in every double support (the standing hold, the start and stop transitions,
    the walk's, the last one's included, once its landing foot is confirmed) both feet are held and share the
    wrench the base needs (docs/controller.md section 11); 1.0: only in the walk's double supports before the
    last; 0.0: the unconstrained foot presses with the force of section 5 everywhere.
    """

    M0: jax.Array
    B0: jax.Array
    K0: jax.Array
    Mu: jax.Array
    Bu: jax.Array
    Ku: jax.Array
    w_t: jax.Array
    f_confirm: jax.Array
    f_pressed: jax.Array
    tau_filter: jax.Array
    foot_damping: jax.Array
    f_transfer: jax.Array
    transfer_window: jax.Array
    t_release: jax.Array
    mu_c: jax.Array
    f_min: jax.Array
    cop_margin: jax.Array
    give_way: jax.Array
    hold_both: jax.Array


def default_impedance() -> Impedance:
    """docs/physics.md section 1: base M0 = 14 kg (x, z) and 0.5 kg m^2 (pitch), K0 = 5e3 N/m, B0 = 5e2 N s/m
    (omega = 19 rad/s, zeta = 0.94; pitch gains at the same omega and zeta); swing foot M_u = 2 kg,
    K_u = 2e3 N/m, B_u = 1.3e2 N s/m (omega = 32 rad/s, zeta = 1.0; angle at the same omega and zeta for a
    0.02 kg m^2 apparent inertia); w_t = 30 N (20-40 N, docs/controller.md section 5)."""
    return Impedance(
        M0=as_float([14.0, 14.0, 0.5]),
        B0=as_float([500.0, 500.0, 18.0]),
        K0=as_float([5000.0, 5000.0, 180.0]),
        Mu=as_float([2.0, 2.0, 0.02]),
        Bu=as_float([130.0, 130.0, 1.3]),
        Ku=as_float([2000.0, 2000.0, 20.0]),
        w_t=as_float(30.0),
        f_confirm=as_float(20.0),
        f_pressed=as_float(0.5),
        tau_filter=as_float(0.0),
        foot_damping=as_float([100.0, 100.0, 100.0]),
        f_transfer=as_float(0.9),
        transfer_window=as_float(0.3),
        t_release=as_float(0.001),
        mu_c=as_float(0.6),
        f_min=as_float(10.0),
        cop_margin=as_float(0.01),
        give_way=as_float([14.0, 14.0, 0.5]),
        hold_both=as_float(2.0),
    )


KINDS = {"none": 0.0, "paper": 1.0, "ref9": 2.0}
TRIGGERS = {"zmp": 0.0, "height": 1.0, "either": 2.0, "brake": 3.0}
ORDERS = {"cubic": 3.0, "quintic": 5.0}
SIGN_RULES = {"point_mass": 0.0, "whole_body": 1.0}
# What the compensator's acceleration moves (comp.channel; docs/compensator.md section 8)
CHANNELS = {"base_z": 0.0, "base_x": 1.0, "base_swing_z": 2.0}
# The named compensator variants (comp.variant) and their fields: jaxbiped.study.variants.


@pytree_dataclass
class Compensator:
    """On-line ZMP compensator parameters (every field traced: sweepable, differentiable where continuous).

    channel: () what the acceleration moves (``CHANNELS``): 0 the base's height (the paper's), 1 the base's
      horizontal position, 2 the base's height with the swing foot's (docs/compensator.md section 8);
    kind: () 0 none, 1 the paper's f(d) with a polynomial return, 2 ref. [9]'s method (the base acceleration
      that puts the ZMP back on a boundary near the sole's ends, docs/compensator.md section 6);
    d0: () dead zone [m]; ds: () saturation distance [m]; amax: () saturation acceleration [m/s^2];
    order: () 3 cubic or 5 quintic return (one batch can mix both); t_return: () return time Tr [s];
    trigger: () when the return starts: 0 the ZMP back inside the dead zone (or ref [9]'s boundary), 1 the offset
      at h_max, 2 either, 3 the ZMP or a return started now peaking at h_max (docs/compensator.md section 5);
    h_max: () height limit of the offset [m]; d_boundary: () ref. [9]'s boundary from the sole centre [m];
    a_cancel_max: () bound on ref. [9]'s cancelling acceleration [m/s^2] (singular over the boundary point);
    f_min: () the support foot's vertical force below which its ZMP is not trusted, nothing acts [N];
    t_enable: () the compensator acts in single support from this time after the step's start on [s].
    dcm: () 1: the base's horizontal acceleration from DCM feedback on the ZMP, not Eq. (6)'s x row
      (docs/compensator.md section 9); k_dcm: () its gain [1/s] (the DCM error decays as exp(-k t)).
    footstep: () 1: the next footstep moves to the base's predicted capture point (``step``,
      docs/compensator.md section 10); step_back, step_fwd: () how far it may move back and forward [m];
      step_dead: () dead zone of the footstep change [m]; t_lock: () the footstep is fixed this long before
      touch-down [s]; t_shift: () how long the base's path takes to follow it (docs/gait.md section 6) [s].
    sign_rule: () the base height command's sign (``SIGN_RULES``): 0 Eq. (12)'s point-mass sensitivity, 1 the
      controller's whole-body sensitivity at the previous step (docs/compensator.md section 2).
    timing: () 1: the step's touch-down time and landing point chosen together from the DCM (``step_timing``,
      docs/compensator.md section 13); t_min: () its shortest swing [s]; knee_min: () the knee's margin to
      full extension that bounds the reach [rad]; t_rate: () the clock rate's time constant [s]; rate_lock: ()
      the clock's largest rate from the lock to touch-down.
    """

    kind: jax.Array
    d0: jax.Array
    ds: jax.Array
    amax: jax.Array
    order: jax.Array
    t_return: jax.Array
    trigger: jax.Array
    h_max: jax.Array
    d_boundary: jax.Array
    a_cancel_max: jax.Array
    f_min: jax.Array
    t_enable: jax.Array
    channel: jax.Array
    dcm: jax.Array
    k_dcm: jax.Array
    footstep: jax.Array
    step_back: jax.Array
    step_fwd: jax.Array
    step_dead: jax.Array
    t_lock: jax.Array
    t_shift: jax.Array
    sign_rule: jax.Array
    timing: jax.Array
    t_min: jax.Array
    knee_min: jax.Array
    t_rate: jax.Array
    rate_lock: jax.Array


def default_compensator(kind="none") -> Compensator:
    """d0 = 4 cm, ds = 9 cm for a 20 cm sole (docs/compensator.md section 3); amax = 1 m/s^2, the paper's ~1.5
    cm rise (docs/design-notes.md section 3); a quintic return over 0.4 s at d0 or h_max = 1.5 cm (section 5);
    ref. [9]'s boundary 8 cm, its acceleration within 10 m/s^2; the step timing's gains, section 13."""
    return Compensator(kind=as_float(KINDS[kind]), d0=as_float(0.04), ds=as_float(0.09), amax=as_float(1.0), order=as_float(5.0),
                       t_return=as_float(0.4), trigger=as_float(2.0), h_max=as_float(0.015), d_boundary=as_float(0.08),
                       a_cancel_max=as_float(10.0), f_min=as_float(20.0), t_enable=as_float(0.05),
                       channel=as_float(0.0), dcm=as_float(0.0), k_dcm=as_float(160.0), footstep=as_float(0.0),
                       step_back=as_float(0.05), step_fwd=as_float(0.15), step_dead=as_float(0.01),
                       t_lock=as_float(0.08), t_shift=as_float(0.5), sign_rule=as_float(0.0), timing=as_float(0.0),
                       t_min=as_float(0.2), knee_min=as_float(0.7), t_rate=as_float(0.02), rate_lock=as_float(2.0))


@pytree_dataclass
class Stride:
    """The footsteps' adjustment (the gait regenerated, docs/gait.md section 6), all () [m] but k.

    shift: how far the current support foot, and every later footstep and the base's path with them, lie ahead
    of the planned ones; delta: how far the current step's landing foot moves beyond that (0 while the
    footsteps are fixed); prev: the previous step's delta (where the swing foot lifted off, relative to its
    plan); k: () the step index delta belongs to (-1 before the walk); the step timing's clock (docs/compensator.md
    section 13): clock, the gait's time less the real time [s]; rate, its rate (1 nominally) and rate_d, the
    rate's [1/s]; extra: () steps added to ``walk_steps`` while the last one cannot capture the DCM."""

    shift: jax.Array
    delta: jax.Array
    prev: jax.Array
    k: jax.Array
    clock: jax.Array
    rate: jax.Array
    rate_d: jax.Array
    extra: jax.Array


@pytree_dataclass
class CompState:
    """u, ud, udd: () the compensator's offset from the nominal path along its channel [m], its rate [m/s] and
    acceleration [m/s^2]; mode: () 0 idle, 1 acting (integrating f(d)), 2 returning along the polynomial;
    t_trig: () return start [s]; coeffs: (6,) return polynomial in the time since t_trig; stride: ``Stride``,
    the footsteps' adjustment; dh_dz: (2,) how the support foot's required (F_z [N], M_y [N m]) change with the
    base's vertical acceleration [kg, kg m], from the controller's model at the previous step (0 before the
    first; ``Support.dh_dz``)."""

    u: jax.Array
    ud: jax.Array
    udd: jax.Array
    mode: jax.Array
    t_trig: jax.Array
    coeffs: jax.Array
    stride: Stride
    dh_dz: jax.Array


def initial_stride(dtype) -> Stride:
    z = jnp.zeros((), dtype)
    return Stride(z, z, z, z - 1.0, z, z + 1.0, z, z)  # before the walk, on the nominal timing, no step added


def initial_comp_state(dtype) -> CompState:
    z = jnp.zeros((), dtype)
    return CompState(z, z, z, z, z, jnp.zeros(6, dtype), initial_stride(dtype), jnp.zeros(2, dtype))


CONTROLLERS = ("walk", "pd")


@dataclasses.dataclass(frozen=True)
class StepConfig:
    """What the step's program depends on (static: hashable, a new value retraces and recompiles).

    dt: time step [s]; n_contacts: contact points per sole (heel to toe); controller: "walk" (the paper's
    impedance controller following the GCIPM walk) or "pd" (joint PD servo about q_ref, for standing and
    benchmarks); recovery: the step carries the push-recovery baselines' code (the DCM law and the footstep
    adjustment, ``comp.dcm`` and ``comp.footstep``); False leaves it out, for batches in which no run uses
    them (less work per step; a run with either on would run without them: the sweep sets it from its runs,
    ``study.runner.config``); refinements: the step carries the compensator's optional refinements (the
    braking-aware return trigger, ``comp.trigger`` 3, and the whole-body sign rule, ``comp.sign_rule`` 1);
    False leaves them out the same way (a run with trigger 3 then triggers on the ZMP alone, as with 0, and
    one with sign_rule 1 as with 0); terrain: the contact evaluates the ground's shape (``Ground``'s slope, step
    and bump) under every sole point; False takes the ground as flat, h = 0 (for batches in which every run's
    ground is flat: the same forces, without the shape's work per point)."""

    dt: float = 1e-3
    n_contacts: int = 4
    controller: str = "walk"
    recovery: bool = True
    refinements: bool = True
    terrain: bool = True

    def __post_init__(self):
        if self.controller not in CONTROLLERS:
            raise ValueError(f"controller must be 'walk' or 'pd', got {self.controller!r}")


@dataclasses.dataclass(frozen=True)
class Config:
    """Static configuration of a run (hashable; a new value recompiles): the step's, ``step`` (a
    ``StepConfig``), and the run's own: n_steps (steps per run) and record_every (one recorded sample every
    this many steps; n_steps must be a multiple). ``Config(n_steps=3000)`` runs the default step."""

    step: StepConfig = StepConfig()
    n_steps: int = 1000
    record_every: int = 10

    def __post_init__(self):
        if not isinstance(self.step, StepConfig):
            raise TypeError(f"Config.step must be a StepConfig, got {type(self.step).__name__}")
        if self.n_steps % self.record_every:
            raise ValueError(f"n_steps={self.n_steps} must be a multiple of record_every={self.record_every}")


@pytree_dataclass
class Push:
    """External push on a point of the base link.

    force: () magnitude [N]; angle: () direction in the x-z plane [rad], 0 = along +x (a push from behind),
    pi/2 = upward; start: () [s]; duration: () [s]; ramp: () rise/fall time of the C1 edges [s] (small: a
    near-rectangular pulse whose timing stays differentiable); point: (2,) application point in the base frame [m].
    """

    force: jax.Array
    angle: jax.Array
    start: jax.Array
    duration: jax.Array
    ramp: jax.Array
    point: jax.Array


def no_push() -> Push:
    return Push(as_float(0.0), as_float(0.0), as_float(1.8), as_float(0.2), as_float(0.005), as_float([0.0, 0.0]))


@pytree_dataclass
class PDGains:
    """Joint PD servo on the 6 leg joints: tau = kp (q_ref - q) + kd (0 - qd), kd integrated implicitly.

    kp: (6,) [N m/rad]; kd: (6,) [N m s/rad]; q_ref: (6,) [rad]."""

    kp: jax.Array
    kd: jax.Array
    q_ref: jax.Array


@pytree_dataclass
class Params:
    """Everything traced: robot, ground, push, gait, controller gains, ZMP compensator.

    walk_steps: () number of walking steps (integer-valued float, traced: a sweep may vary it)."""

    robot: Robot
    ground: Ground
    push: Push
    pd: PDGains
    gait: GaitParams
    imp: Impedance
    walk_steps: jax.Array
    comp: Compensator


@pytree_dataclass
class State:
    """Simulation state.

    t: () time [s]; q: (9,) generalized coordinates, layout in this module's docstring; qd: (9,);
    anchor: (2, n_contacts, 2) tangential-spring anchors of the sole points in W [m];
    support: () constrained leg of the walking controller (0.0 left, 1.0 right);
    h_filt: (2, 3) low-pass filtered foot wrenches the controller reads (its force sensors) [N, N, N m];
    comp: the ZMP compensator's state (base-height offset and its return path).
    """

    t: jax.Array
    q: jax.Array
    qd: jax.Array
    anchor: jax.Array
    support: jax.Array
    h_filt: jax.Array
    comp: CompState


class WalkCommand(NamedTuple):
    """Reference and command of the walking controller at one step (for recording)."""

    base_ref: jax.Array  # (3,) x, z, pitch reference of the base (z includes the compensator's offset)
    a0: jax.Array  # (3,) commanded base acceleration
    support: jax.Array  # () constrained leg
    comp_u: jax.Array  # () compensator's base-height offset [m]
    comp_udd: jax.Array  # () compensator's desired extra base vertical acceleration [m/s^2]
    comp_mode: jax.Array  # () 0 idle, 1 acting, 2 returning
    d: jax.Array  # () ZMP of the support foot minus its sole centre [m] (what the compensator reads)
    ss: jax.Array  # () 1.0 in single support after the load transfer (where the compensator may act), else 0
    h_free: jax.Array  # (3,) wrench (F_x, F_z, M_y) the rigid-foot law asks of the support foot [N, N m]
    #   (with both feet held: of both feet together, about the support foot's reference point)
    h_req: jax.Array  # (3,) wrench the controller asks of the support foot, within its contact wrench cone
    h_u_req: jax.Array  # (3,) wrench it asks of the other foot (its measured wrench unless both are held)
    n_active: jax.Array  # () cone constraints active at the projection (0: h_free was feasible, the base kept its command)
    both: jax.Array  # () 1.0 where both feet are held (docs/controller.md section 11), else 0
    footstep: jax.Array  # () the current step's footstep change: how far its landing foot moves beyond the
    #   (shifted) plan, the change of this step's length [m] (docs/gait.md section 6)
    dh_dz: jax.Array  # (2,) how the support foot's required (F_z, M_y) change with the base's vertical
    #   acceleration in the controller's model [kg, kg m] (``controller.Support``)


class StepOut(NamedTuple):
    """What one step reports (recorded every ``record_every`` steps).

    t: (); q, qd: (9,); tau: (6,) [N m]; wrench: (2, 3) per-foot (F_x, F_z, M_y) about the foot reference
    point; zmp: () ZMP x of both feet [m]; zmp_feet: (2,); fz: (2,) vertical force per foot [N];
    f_push: (2,) [N]; sole_x: (2,) x of each sole's centre [m]; sole_angle: (2,) each sole's angle to the
    horizontal, toe up positive [rad]; sole_cos: (2,) its cosine (what ``metrics.fall_test`` compares);
    cmd: the walking controller's reference and command.
    """

    t: jax.Array
    q: jax.Array
    qd: jax.Array
    tau: jax.Array
    wrench: jax.Array
    zmp: jax.Array
    zmp_feet: jax.Array
    fz: jax.Array
    f_push: jax.Array
    sole_x: jax.Array
    sole_angle: jax.Array
    sole_cos: jax.Array
    cmd: WalkCommand

