"""Joint-space and compound (joint + task-space) impedance control (paper Eq. 36-51; docs/model.md, controllers).

Inner loop: joint-space impedance, per actuator i
-------------------------------------------------
    e      = r - x1                       (displacement error, m; x1 measured)
    F_v    = F_s(e) + K2 (rdot - x2_est)  (desired force, N; Eq. 36 / 41)
             F_s = K1 e (spring="linear", Eq. 36) or F_m tanh(k e) (spring="tanh", Eq. 41)
    F      = F_v + dQ_i                   (dQ_i: extra force from the outer loop, 0 joint-only)
    D+     = A1 Ps - F - F_Lmax,   D- = A2 Ps + F - F_Lmax                       (Eq. 51)
    u+     = v sqrt(K_A / D+),     u- = -v sqrt(K_A / D-)
    w      = (1 + tanh(k (e + h_v))) / 2                                        (Eq. 50)
    u      = sat(w u+ + (1 - w) u-)                                             (Eq. 43)

with the errata of docs/model.md: K_A = A1^3 / K_Q^2 + A2^3 / K_Q^2 (Eq. 38; K_Q the valve flow gain of one
land) and the second weight (1 - w) (the paper's (tanh - 1)/2 drives the valve the wrong way on
retraction). x2_est is the filtered derivative of the measured displacement
(:func:`ups3s_jax.sensors.derivative_filter_step`, cut-off ``velocity_cutoff_hz``).

What the law is (useful for tuning): F_D = A1 Ps - K_A x2^2 / u^2 (Eq. 37) inverted for u at the
"command speed" v gives u+ = v sqrt(K_A / (A1 Ps - F_D)), i.e. the opening that moves the piston at
speed v while it pushes with F_D. So u+ and u- are velocity commands of size ~v, the tanh blend
picks the direction from the sign of the error (a smoothed relay of width ~1/k), and F_v only
modulates their size (du/dF ~ 1e-5 per N at home). The small-signal position gain is therefore
dominated by k: du/de ~ k (u+ - u-) / 2 ~ 0.28 k (1/m) at v = 0.1 m/s, plus the spring's
~1.5e-5 K1. Because A1 != A2, u+ != |u-| at zero error, so the law has a small built-in bias that
h_v (shifting the blend) can cancel.

Smoothing (gradients pass through every step; all choices are factory arguments):
- v = min(v_max, max(|rdot|, v_min)): |rdot| -> sqrt(rdot^2 + s_v^2), then
  smooth max(a, b) = b + s_v softplus((a - b)/s_v) (>= max, excess <= s_v ln 2) and
  smooth min(a, b) = a - s_v softplus((a - b)/s_v) (<= min), width s_v = ``speed_smoothing``
  (default 2e-3 m/s, well below v_min = 0.1 m/s). Note: the paper motion asks for at most
  ~0.075 m/s of leg speed, so with v_min = 0.1 m/s the speed-dependent part of the law is idle (v is
  constant ~ v_min) at the paper's values.
- Eq. 42 (denominators > 0): D -> D_min + D_min softplus((D - D_min)/D_min), a smooth max with the
  floor D_min = ``denominator_floor`` * A Ps (default 5 %, per side: 635 N for A1 Ps = 12.7 kN),
  so D_safe > D_min > 0 always; it equals D to 1e-4 D_min once D > 0.5 A Ps.
- Eq. 43 (|u| <= S_m = 1): u -> u - s softplus((u - 1)/s) + s softplus((-u - 1)/s), s =
  ``saturation_smoothing`` (default 0.02): identity to < 1e-12 for |u| < 0.5, strictly inside
  (-1, 1) mathematically; a final hard clip to [-1, 1] only removes floating-point round-off.

Outer loop: task-space impedance (Eq. 49), compound controller only
------------------------------------------------------------------
    l_meas = x1_meas + L_min (nominal L_min)
    q_est  = forward kinematics of l_meas: Newton (``kinematics.forward_kinematics``, nominal
             geometry) warm-started from the previous estimate kept in ctrl_state
             (``fk_iterations`` steps, default 3: from a 1 ms old guess Newton is at machine
             precision after 2), or the MLP of :mod:`.attitude_estimation` (estimator="mlp")
    qdot_est = filtered derivative of q_est (same first-order filter and cut-off as x2_est; the
             alternative J^-1 x2_est has the same small-signal noise, so the simpler one was taken)
    e      = q_est - q_ref       roll/pitch/yaw *difference* (not a rotation vector)
    edot   = qdot_est - qdot_ref
    dQ     = -J(q_est)^{-T} (K e + C edot),   K, C diagonal (3,) gains, J = ``leg_jacobian``.
J maps omega to leg rates, so J^T dQ is a torque in {N} components; K e is read as such a torque.
The roll/pitch/yaw difference and omega components in {N} agree to first order near home
(W(q) = I at zero roll and pitch; |W - I| ~ 0.2 at the extremes of the paper motion), so the
generalised force opposes the error: e . (J^T dQ) = -e . K e < 0 for edot = 0.
dQ enters the inner law as the extra load dQ_i (so the actuators are asked for F_v + dQ).
Joint-only impedance is the same law with dQ = 0 (it equals compound with K = C = 0 up to
floating-point round-off).

Nominal model
-------------
The controller knows only nominal values fixed when it is built, from ``nominal`` (a Params,
default ``default_params()``): Ps, A1, A2, K_A, L_min and the geometry for FK and J. The true plant
parameters of a sweep never reach it (``step`` has no params argument).

Default gains and how they were found
-------------------------------------
Hand-set on 10 s runs of the paper motion (nominal plant, prototype sensors):
joint-only K1 = 3e5 N/m, K2 = 1e3 N s/m, k = 70 1/m, h_v = 1.77e-3 m, F_Lmax = 0, v_min = 0.1,
v_max = 0.5 m/s; compound the same with k = 50 1/m, h_v = 2.48e-3 m, and K = (5e5, 5e5, 0)
N m/rad, C = (30, 30, 0) N m s/rad; tanh spring F_m = 3e3 N. h_v is not tuned but derived
(:func:`balanced_blend_offset`). The search, the numbers and the limits (the ~10 Hz yaw mode caps
k and K_yaw; the 37-43 Hz roll/pitch modes cap K) are in docs/tuning.md ("Hand-set gains").

Gains: one type per family, :class:`JointImpedanceGains` and :class:`CompoundImpedanceGains`
(inner gains + K, C). Both carry the two spring parameters, K1 (used by spring="linear") and F_m
(used by spring="tanh"); the controller's ``spring`` picks the law, the other one is unused.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import sensors
from ..kinematics import forward_kinematics, leg_jacobian, min_leg_length
from ..linalg import solve3
from ..params import Params, default_params, home_attitude, piston_areas
from .base import Controller, FrozenTree, gain_info, Measurement, ReferenceSample, validate_gains

__all__ = [
    "JointImpedanceGains",
    "CompoundImpedanceGains",
    "NominalModel",
    "nominal_model",
    "valve_coefficient",
    "ImpedanceTerms",
    "joint_impedance_terms",
    "joint_impedance_law",
    "task_space_force",
    "JointImpedanceState",
    "CompoundImpedanceState",
    "JointImpedance",
    "CompoundImpedance",
    "default_joint_gains",
    "default_compound_gains",
    "balanced_blend_offset",
    "SPRINGS",
]

SPRINGS = ("linear", "tanh")

# ---------------------------------------------------------------------------------------------
# gains

_INNER_INFO = {
    "K1": gain_info("N/m", low=0.0, low_open=True,
                    description="spring stiffness, F_s = K1 e (spring='linear', Eq. 36)"),
    "F_m": gain_info("N", low=0.0, low_open=True,
                     description="spring force scale, F_s = F_m tanh(k e) (spring='tanh', Eq. 41)"),
    "K2": gain_info("N s/m", low=0.0, low_open=True, description="damping (Eq. 36 / 41)"),
    "k": gain_info("1/m", low=0.0, low_open=True, description="tanh steepness of the blend "
                   "(Eq. 50)"),
    "h_v": gain_info("m", description="blend offset (Eq. 50; balanced_blend_offset)"),
    "F_Lmax": gain_info("N", low=0.0, description="assumed maximum load (Eq. 51)"),
    "v_min": gain_info("m/s", low=0.0, low_open=True, description="lower bound of the command "
                       "speed v"),
    "v_max": gain_info("m/s", low=0.0, low_open=True, description="upper bound of the command "
                       "speed v"),
}
_OUTER_INFO = {
    "K": gain_info("N m/rad", shapes=((3,),), low=0.0,
                   description="task-space stiffness per (roll, pitch, yaw) (Eq. 49)"),
    "C": gain_info("N m s/rad", shapes=((3,),), low=0.0,
                   description="task-space damping per (roll, pitch, yaw) (Eq. 49)"),
}


class JointImpedanceGains(NamedTuple):
    """Gains of the joint-space impedance (Eq. 36-43, 50-51); ``fields_info`` gives each field's
    unit and allowed range. Scalars apply to all three actuators; (3,) arrays set each. K1 is the
    linear spring's stiffness, F_m the tanh spring's force scale: the controller's ``spring``
    uses one of them."""

    K1: Any
    F_m: Any
    K2: Any
    k: Any
    h_v: Any
    F_Lmax: Any
    v_min: Any
    v_max: Any

    fields_info = _INNER_INFO


class CompoundImpedanceGains(NamedTuple):
    """Inner gains as :class:`JointImpedanceGains` plus the outer task-space impedance (Eq. 49):
    K (3,) N m/rad (>= 0) and C (3,) N m s/rad (>= 0), diagonal, per (roll, pitch, yaw)."""

    K1: Any
    F_m: Any
    K2: Any
    k: Any
    h_v: Any
    F_Lmax: Any
    v_min: Any
    v_max: Any
    K: Any
    C: Any

    fields_info = {**_INNER_INFO, **_OUTER_INFO}


# Hand-set defaults (docs/tuning.md, "Hand-set gains", for how they were found). h_v is not
# listed: it is derived from k and the nominal areas by balanced_blend_offset.
# k differs: joint-only takes the highest k with margin to the yaw oscillation (k = 100 starts it);
# the compound loop's outer forces use up part of that margin, so its inner k is lower.
_INNER_DEFAULTS = dict(K1=3.0e5, F_m=3.0e3, K2=1.0e3, F_Lmax=0.0, v_min=0.1, v_max=0.5)
_JOINT_K = 70.0
_COMPOUND_K = 50.0
_OUTER_DEFAULTS = dict(K=(5.0e5, 5.0e5, 0.0), C=(30.0, 30.0, 0.0))


def _as(x):
    return jnp.asarray(x, dtype=jnp.result_type(float))


def balanced_blend_offset(k, nominal: "NominalModel | None" = None):
    """h_v (m) that makes the inner law output u = 0 at zero error, zero force and F_Lmax = 0.

    At F = 0, u+ = v sqrt(K_A / (A1 Ps)) and u- = -v sqrt(K_A / (A2 Ps)), so u = 0 needs
    w = |u-| / (u+ + |u-|), i.e. tanh(k h_v) = (sqrt(A1) - sqrt(A2)) / (sqrt(A1) + sqrt(A2))
    (independent of v, Ps and K_A): h_v = 0.1238 / k with the default areas. Without it the
    asymmetric cylinder (A1 != A2) leaves a steady common-mode displacement error of ~0.124 / k,
    which shows up as a yaw bias (yaw = 12.2 rad/m x the common-mode leg error at home).
    """
    nominal = nominal_model() if nominal is None else nominal
    r1, r2 = math.sqrt(nominal.A1), math.sqrt(nominal.A2)
    return math.atanh((r1 - r2) / (r1 + r2)) / k


def default_joint_gains(nominal: "NominalModel | None" = None,
                        k: float = _JOINT_K) -> JointImpedanceGains:
    """The hand-set gains of the joint-only controller; h_v from :func:`balanced_blend_offset`
    for the nominal model (default ``default_params()``)."""
    d = {name: _as(v) for name, v in _INNER_DEFAULTS.items()}
    d["k"] = _as(k)
    d["h_v"] = _as(balanced_blend_offset(k, nominal))
    return JointImpedanceGains(**{f: d[f] for f in JointImpedanceGains._fields})


def default_compound_gains(nominal: "NominalModel | None" = None) -> CompoundImpedanceGains:
    """The hand-set compound gains (inner gains + K, C)."""
    inner = default_joint_gains(nominal, k=_COMPOUND_K)._asdict()
    outer = {k: _as(v) for k, v in _OUTER_DEFAULTS.items()}
    return CompoundImpedanceGains(**inner, **outer)


# ---------------------------------------------------------------------------------------------
# nominal model


class NominalModel(NamedTuple):
    """What the controller knows of the plant, fixed at build time (Python floats, SI):
    A1, A2 m^2; Ps Pa; K_Q m^3/(s sqrt(Pa)); K_A N s^2/m^2 (Eq. 38 erratum); L_min m; and the
    nominal Params (geometry for FK and J)."""

    A1: float
    A2: float
    Ps: float
    K_Q: float
    K_A: float
    L_min: float
    params: Params


def valve_coefficient(p: Params):
    """K_A = A1^3 / K_Q^2 + A2^3 / K_Q^2, N s^2/m^2 (Eq. 38 with the erratum of docs/model.md; both lands
    have the same flow gain K_Q = ``valve_flow_gain``). About 7.67e4 with the defaults."""
    a1, a2 = piston_areas(p)
    return (a1**3 + a2**3) / p.valve_flow_gain**2


def nominal_model(p: Params | None = None) -> NominalModel:
    """Freeze the nominal values the controller may know (default: ``default_params()``)."""
    p = default_params() if p is None else p
    a1, a2 = (float(np.asarray(a)) for a in piston_areas(p))
    return NominalModel(a1, a2, float(np.asarray(p.supply_pressure)),
                        float(np.asarray(p.valve_flow_gain)),
                        float(np.asarray(valve_coefficient(p))),
                        tuple(float(v) for v in np.asarray(min_leg_length(p))), p)


def _cast_params(p: Params, dtype) -> Params:
    return jax.tree.map(lambda a: jnp.asarray(a, dtype), p)


# ---------------------------------------------------------------------------------------------
# smooth helpers


def _smax(a, b, s):
    """Smooth max(a, b) >= max(a, b), excess <= s ln 2."""
    return b + s * jax.nn.softplus((a - b) / s)


def _smin(a, b, s):
    """Smooth min(a, b) <= min(a, b), deficit <= s ln 2."""
    return a - s * jax.nn.softplus((a - b) / s)


def _soft_clip(u, limit, s):
    """Smooth saturation to (-limit, limit): identity in the middle, width s at the knees."""
    out = (u - s * jax.nn.softplus((u - limit) / s) + s * jax.nn.softplus((-u - limit) / s))
    return jnp.clip(out, -limit, limit)   # value-only guard against round-off at |u| >> 1


# ---------------------------------------------------------------------------------------------
# the inner law


class ImpedanceTerms(NamedTuple):
    """Intermediate values of the inner law, (3,) each: F_v N, v m/s, w (blend weight),
    D_plus, D_minus N (raw denominators of Eq. 51), D_plus_safe, D_minus_safe N (after the
    smooth Eq. 42 floor), u_plus, u_minus, u_raw (before Eq. 43), u (valve input)."""

    F_v: Any
    v: Any
    w: Any
    D_plus: Any
    D_minus: Any
    D_plus_safe: Any
    D_minus_safe: Any
    u_plus: Any
    u_minus: Any
    u_raw: Any
    u: Any


def _spring_force(g, error, spring: str):
    if spring == "linear":
        return g.K1 * error
    return g.F_m * jnp.tanh(g.k * error)


def joint_impedance_terms(error, rdot, x2_est, dQ, g, nominal: NominalModel,
                          spring: str = "linear", speed_smoothing: float = 2e-3, denominator_floor: float = 0.05,
                          saturation_smoothing: float = 0.02) -> ImpedanceTerms:
    """The inner impedance law (module docstring), all terms.

    Args:
      error: (3,) m, r - x1 (measured x1); rdot (3,) m/s; x2_est (3,) m/s; dQ (3,) N extra load.
      g: JointImpedanceGains or CompoundImpedanceGains (K, C unused here).
      nominal: :class:`NominalModel`.
      spring: "linear" (K1 e, Eq. 36) or "tanh" (F_m tanh(k e), Eq. 41).
      speed_smoothing: m/s, width of the smooth |.|, max and min in v.
      denominator_floor: fraction of A Ps below which the denominators are smoothly held (Eq. 42).
      saturation_smoothing: width of the smooth valve saturation (Eq. 43), valve-input units.
    """
    error = jnp.asarray(error)
    if not jnp.issubdtype(error.dtype, jnp.floating):
        error = error.astype(jnp.result_type(float))
    dtype = error.dtype
    a1, a2, ps, k_a = (jnp.asarray(c, dtype) for c in (nominal.A1, nominal.A2, nominal.Ps,
                                                         nominal.K_A))
    s_v = jnp.asarray(speed_smoothing, dtype)
    f_v = _spring_force(g, error, spring) + g.K2 * (rdot - x2_est)
    force = f_v + dQ
    speed = jnp.sqrt(rdot**2 + s_v**2)
    v = _smin(_smax(speed, g.v_min, s_v), g.v_max, s_v)
    d_plus = a1 * ps - force - g.F_Lmax
    d_minus = a2 * ps + force - g.F_Lmax
    floor_p = denominator_floor * a1 * ps
    floor_m = denominator_floor * a2 * ps
    d_plus_safe = _smax(d_plus, floor_p, floor_p)
    d_minus_safe = _smax(d_minus, floor_m, floor_m)
    u_plus = v * jnp.sqrt(k_a / d_plus_safe)
    u_minus = -v * jnp.sqrt(k_a / d_minus_safe)
    w = 0.5 * (1.0 + jnp.tanh(g.k * (error + g.h_v)))
    u_raw = w * u_plus + (1.0 - w) * u_minus
    u = _soft_clip(u_raw, jnp.asarray(1.0, dtype), jnp.asarray(saturation_smoothing, dtype))
    return ImpedanceTerms(f_v, v, w, d_plus, d_minus, d_plus_safe, d_minus_safe, u_plus, u_minus,
                          u_raw, u)


def joint_impedance_law(error, rdot, x2_est, dQ, g, nominal: NominalModel,
                        spring: str = "linear", **smoothing):
    """The valve input u (3,) of the inner law; see :func:`joint_impedance_terms`."""
    return joint_impedance_terms(error, rdot, x2_est, dQ, g, nominal, spring, **smoothing).u


def task_space_force(q_est, qdot_est, q_ref, qdot_ref, K, C, nominal_params: Params):
    """Outer loop (Eq. 49): dQ = -J(q_est)^{-T} (K e + C edot), e = q_est - q_ref (roll, pitch,
    yaw difference), edot = qdot_est - qdot_ref; K, C (3,) diagonal. Returns dQ (3,) N."""
    e = q_est - q_ref
    edot = qdot_est - qdot_ref
    torque = K * e + C * edot
    jac = leg_jacobian(q_est, nominal_params)
    # Cramer's rule, not jnp.linalg.solve: on CPU the latter is a LAPACK call per tick that XLA
    # cannot fuse (J is well conditioned over the workspace: |det J| >= ~0.1 of its home value)
    return -solve3(jnp.swapaxes(jac, -1, -2), torque)


# ---------------------------------------------------------------------------------------------
# controllers


class JointImpedanceState(NamedTuple):
    derivative: Any        # derivative-filter state of the measured displacement


class CompoundImpedanceState(NamedTuple):
    derivative: Any        # derivative-filter state of the measured displacement
    q_est: Any             # (3,) rad, last attitude estimate (warm start of Newton FK)
    attitude_derivative: Any   # derivative-filter state of q_est


def _check_choice(name, value, allowed):
    if value not in allowed:
        raise ValueError(f"{name} = {value!r} is not allowed: must be one of {list(allowed)}")


@dataclasses.dataclass(frozen=True)
class JointImpedance(Controller):
    """Joint-space impedance control (inner loop only, dQ = 0), Eq. 36-43 and 50-51.

    dt: s, control period; nominal: the nominal Params the controller knows (None:
    ``default_params()``; a Params given is frozen into a hashable :class:`FrozenTree`);
    spring: "linear" (K1 e) or "tanh" (F_m tanh(k e)); velocity_cutoff_hz: cut-off of the
    filtered derivative giving x2_est; speed_smoothing, denominator_floor, saturation_smoothing:
    see the module docstring. Named "joint" (or "joint_tanh").
    """

    dt: float = 1e-3
    nominal: Any = None
    spring: str = "linear"
    velocity_cutoff_hz: float = 50.0
    speed_smoothing: float = 2e-3
    denominator_floor: float = 0.05
    saturation_smoothing: float = 0.02

    family: ClassVar[str] = "joint"
    gains_type: ClassVar[type] = JointImpedanceGains

    def __post_init__(self):
        _check_choice("spring", self.spring, SPRINGS)
        if self.nominal is not None and not isinstance(self.nominal, FrozenTree):
            object.__setattr__(self, "nominal", FrozenTree(self.nominal))

    @property
    def name(self) -> str:
        return self.family + ("_tanh" if self.spring == "tanh" else "")

    @functools.cached_property
    def nominal_model(self) -> NominalModel:
        """What the controller knows of the plant (:class:`NominalModel`); concrete values even
        when first asked for inside a jit trace."""
        with jax.ensure_compile_time_eval():
            return nominal_model(None if self.nominal is None else self.nominal.value)

    @property
    def _smoothing(self) -> dict:
        return dict(speed_smoothing=self.speed_smoothing,
                    denominator_floor=self.denominator_floor,
                    saturation_smoothing=self.saturation_smoothing)

    def default_gains(self) -> JointImpedanceGains:
        return validate_gains(default_joint_gains(self.nominal_model),
                              f"hand-set gains of {self.name!r}")

    def init(self, measurement: Measurement, ref: ReferenceSample, g):
        return JointImpedanceState(sensors.derivative_filter_init(measurement.displacement))

    def step(self, state: JointImpedanceState, measurement: Measurement, ref: ReferenceSample,
             g):
        x1 = measurement.displacement
        deriv, x2_est = sensors.derivative_filter_step(state.derivative, x1, self.dt,
                                                       self.velocity_cutoff_hz)
        u = joint_impedance_law(ref.displacement - x1, ref.velocity, x2_est,
                                jnp.zeros_like(x1), g, self.nominal_model, self.spring,
                                **self._smoothing)
        return JointImpedanceState(deriv), u


@dataclasses.dataclass(frozen=True)
class CompoundImpedance(JointImpedance):
    """Compound impedance control: the inner law with dQ from the task-space loop (Eq. 49-51).

    Fields as :class:`JointImpedance`, and: attitude_rate_cutoff_hz: cut-off of the filtered
    derivative of q_est (None: ``velocity_cutoff_hz``); estimator: "newton" (FK by Newton on the
    nominal IK, warm-started from the previous estimate, ``fk_iterations`` steps; 12 at init
    from home) or "mlp" (the network of :mod:`.attitude_estimation`; ``mlp_params`` from
    ``train_attitude_mlp``, frozen into a :class:`FrozenTree`, or None for the default network,
    trained once per session on first use, which takes some seconds).
    Named "compound" (suffixes "_tanh", "_mlp" for the options).
    """

    estimator: str = "newton"
    fk_iterations: int = 3
    mlp_params: Any = None
    attitude_rate_cutoff_hz: float | None = None

    family: ClassVar[str] = "compound"
    gains_type: ClassVar[type] = CompoundImpedanceGains

    def __post_init__(self):
        super().__post_init__()
        _check_choice("estimator", self.estimator, ("newton", "mlp"))
        if self.mlp_params is not None and not isinstance(self.mlp_params, FrozenTree):
            object.__setattr__(self, "mlp_params", FrozenTree(self.mlp_params))

    @property
    def name(self) -> str:
        return (self.family + ("_tanh" if self.spring == "tanh" else "")
                + ("_mlp" if self.estimator == "mlp" else ""))

    def default_gains(self) -> CompoundImpedanceGains:
        return validate_gains(default_compound_gains(self.nominal_model),
                              f"hand-set gains of {self.name!r}")

    def _mlp(self):
        from . import attitude_estimation as att

        if self.mlp_params is not None:
            return self.mlp_params.value
        return jax.tree.map(np.asarray, att.default_attitude_mlp(self.nominal_model.params))

    def _estimate(self, lengths, q_guess, iterations):
        if self.estimator == "newton":
            p = _cast_params(self.nominal_model.params, lengths.dtype)
            return forward_kinematics(lengths, p, q_guess=q_guess, iterations=iterations)
        from . import attitude_estimation as att

        params = jax.tree.map(lambda a: jnp.asarray(a, lengths.dtype), self._mlp())
        return att.mlp_forward_kinematics(params, lengths)

    def init(self, measurement: Measurement, ref: ReferenceSample, g):
        nom = self.nominal_model
        x1 = measurement.displacement
        lengths = x1 + jnp.asarray(nom.L_min, x1.dtype)
        q0 = home_attitude(_cast_params(nom.params, x1.dtype))
        q_est = self._estimate(lengths, q0, 12)
        return CompoundImpedanceState(sensors.derivative_filter_init(x1), q_est,
                                      sensors.derivative_filter_init(q_est))

    def law_terms(self, state: CompoundImpedanceState, measurement: Measurement,
                  ref: ReferenceSample, g) -> tuple[CompoundImpedanceState, ImpedanceTerms]:
        """(new state, all terms of the inner law with the outer loop's dQ) for one sample;
        ``step`` returns the terms' u (a subclass may add to u_raw before the saturation)."""
        nom = self.nominal_model
        rate_cutoff = (self.velocity_cutoff_hz if self.attitude_rate_cutoff_hz is None
                       else self.attitude_rate_cutoff_hz)
        x1 = measurement.displacement
        deriv, x2_est = sensors.derivative_filter_step(state.derivative, x1, self.dt,
                                                       self.velocity_cutoff_hz)
        lengths = x1 + jnp.asarray(nom.L_min, x1.dtype)
        q_est = self._estimate(lengths, state.q_est, self.fk_iterations)
        att_deriv, qdot_est = sensors.derivative_filter_step(state.attitude_derivative, q_est,
                                                             self.dt, rate_cutoff)
        dQ = task_space_force(q_est, qdot_est, ref.q, ref.qdot, g.K, g.C,
                              _cast_params(nom.params, x1.dtype))
        terms = joint_impedance_terms(ref.displacement - x1, ref.velocity, x2_est, dQ, g, nom,
                                      self.spring, **self._smoothing)
        return CompoundImpedanceState(deriv, q_est, att_deriv), terms

    def step(self, state: CompoundImpedanceState, measurement: Measurement,
             ref: ReferenceSample, g):
        new, terms = self.law_terms(state, measurement, ref, g)
        return new, terms.u
