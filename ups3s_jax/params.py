"""Physical parameters of the 3UPS/S platform (SPEC sections 1-4) as one JAX pytree.

Every number is a leaf of :class:`Params`, so ``jax.vmap`` / ``jax.grad`` / sharding work on any of
them (bulk modulus, payload mass, friction, ...). Units are SI throughout; each field's docstring
line gives its unit. Quantities derived from the leaves (piston areas, home leg length, minimum leg
length, ...) are functions of the leaves, never stored, so a sweep of a leaf carries through.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "Params",
    "default_params",
    "validate_params",
    "piston_areas",
    "home_attitude",
    "lower_joints",
    "upper_joints_platform",
]


@dataclasses.dataclass(frozen=True)
class Params:
    """All constants of the plant. Leaves are scalars unless a shape is given.

    Geometry (SPEC 1)
      upper_radius            R1, m, radius of the upper (spherical) joints in {A}
      lower_radius            R2, m, radius of the lower (universal) joints in {N}
      joint_height            h, m, height of the central spherical joint P above O
      joint_angles            eta, (3,) rad, angular positions of the three legs
      home_yaw                rad, yaw of the home pose q_home = (0, 0, home_yaw)
      gravity                 g, m/s^2, magnitude; gravity acts along -n3

    Mass properties (SPEC 2)
      platform_mass           kg, platform with payload
      platform_com            (3,) m, centre of mass from P, components in {A}
      platform_inertia        (3,) kg m^2, principal moments about the centre of mass in {A}
      barrel_mass             kg, lower leg part L_d (each)
      barrel_com_offset       m, barrel centre of mass at B_i + offset * s_i
      barrel_inertia_transverse / barrel_inertia_axial   kg m^2, about its centre of mass
      rod_mass                kg, upper leg part L_u (each)
      rod_com_offset          m, rod centre of mass at A_i - offset * s_i
      rod_inertia_transverse / rod_inertia_axial         kg m^2, about its centre of mass
      external_force          (3,) N, constant force on the platform centre of mass, in {N}
      external_torque         (3,) N m, constant torque on the platform, in {N}

    Hydraulics (SPEC 3)
      bore_diameter / rod_diameter   m; A1 = pi D^2/4 (cap side A), A2 = pi (D^2 - d^2)/4
      stroke                  S, m; x1 = l - L_min, L_min = l_home - S/2
      supply_pressure / tank_pressure   Pa absolute
      oil_density             kg/m^3 (kept for reference: K_Q already contains sqrt(2/rho))
      bulk_modulus            E', Pa, effective bulk modulus of oil, both chambers
      dead_volume_a / dead_volume_b     m^3, chamber volumes at the stroke end that empties them
      valve_flow_gain         K_Q, m^3/(s sqrt(Pa)), each land passes K_Q |x_v| sqrt(dp)
      spool_natural_frequency Hz, second-order spool dynamics
      spool_damping           -, damping ratio of the spool
      laminar_pressure        p_cr, Pa, transition pressure of the regularised orifice law
      spool_lap               -, spool opening scale of the smooth positive part of x_v (valve
                              centre leakage: each land is open by spool_lap/2 at x_v = 0)
      internal_leakage        m^3/(s Pa), laminar cross-piston leakage A -> B (0: none)
      viscous_friction        C_v, N s/m
      coulomb_friction        F_c, N
      coulomb_velocity        m/s, velocity scale of the tanh-smoothed Coulomb friction
      end_stop_stiffness      N/m, stiffness outside [0, S]
      end_stop_damping        N s/m, damping while in contact
      end_stop_smoothing      m, length scale of the smooth contact onset
      cavitation_pressure     Pa, scale below which the effective bulk modulus falls to zero
                              (E(P) = E' tanh(w softplus(P/w) / cavitation_pressure), w = it/100)
    """

    upper_radius: Any
    lower_radius: Any
    joint_height: Any
    joint_angles: Any
    home_yaw: Any
    gravity: Any
    platform_mass: Any
    platform_com: Any
    platform_inertia: Any
    barrel_mass: Any
    barrel_com_offset: Any
    barrel_inertia_transverse: Any
    barrel_inertia_axial: Any
    rod_mass: Any
    rod_com_offset: Any
    rod_inertia_transverse: Any
    rod_inertia_axial: Any
    external_force: Any
    external_torque: Any
    bore_diameter: Any
    rod_diameter: Any
    stroke: Any
    supply_pressure: Any
    tank_pressure: Any
    oil_density: Any
    bulk_modulus: Any
    dead_volume_a: Any
    dead_volume_b: Any
    valve_flow_gain: Any
    spool_natural_frequency: Any
    spool_damping: Any
    laminar_pressure: Any
    spool_lap: Any
    internal_leakage: Any
    viscous_friction: Any
    coulomb_friction: Any
    coulomb_velocity: Any
    end_stop_stiffness: Any
    end_stop_damping: Any
    end_stop_smoothing: Any
    cavitation_pressure: Any

    def replace(self, **changes) -> "Params":
        """A copy with some leaves replaced (unknown names raise ``TypeError``)."""
        return dataclasses.replace(self, **changes)


jax.tree_util.register_dataclass(
    Params, data_fields=[f.name for f in dataclasses.fields(Params)], meta_fields=[]
)

# Field -> shape of the leaf (scalars are ()).
_VECTOR_FIELDS = {
    "joint_angles": (3,),
    "platform_com": (3,),
    "platform_inertia": (3,),
    "external_force": (3,),
    "external_torque": (3,),
}

_DEFAULTS: dict[str, Any] = dict(
    upper_radius=0.38,
    lower_radius=0.51,
    joint_height=1.15,
    joint_angles=(math.pi, math.pi / 3, -math.pi / 3),
    home_yaw=math.pi / 6,
    gravity=9.81,
    platform_mass=200.0,
    platform_com=(0.0, 0.0, 0.10),
    platform_inertia=(12.5, 12.5, 25.0),
    barrel_mass=8.0,
    barrel_com_offset=0.30,
    barrel_inertia_transverse=0.24,
    barrel_inertia_axial=0.01,
    rod_mass=3.0,
    rod_com_offset=0.30,
    rod_inertia_transverse=0.09,
    rod_inertia_axial=0.002,
    external_force=(0.0, 0.0, 0.0),
    external_torque=(0.0, 0.0, 0.0),
    bore_diameter=0.040,
    rod_diameter=0.025,
    stroke=0.45,
    supply_pressure=10.1e6,
    tank_pressure=0.1e6,
    oil_density=850.0,
    bulk_modulus=7.0e8,
    dead_volume_a=4.0e-5,
    dead_volume_b=4.0e-5,
    # 20 L/min at 3.5 MPa per land: (20e-3 / 60) / sqrt(3.5e6)
    valve_flow_gain=(20e-3 / 60.0) / math.sqrt(3.5e6),
    spool_natural_frequency=60.0,
    spool_damping=0.7,
    laminar_pressure=2.0e5,
    spool_lap=1.0e-3,
    internal_leakage=0.0,
    viscous_friction=1500.0,
    coulomb_friction=150.0,
    coulomb_velocity=2.0e-3,
    end_stop_stiffness=1.0e7,
    end_stop_damping=2.0e4,
    end_stop_smoothing=1.0e-4,
    cavitation_pressure=2.0e5,
)


def default_params(dtype=None) -> Params:
    """The SPEC defaults (sections 1-4) as a :class:`Params` pytree.

    Args:
      dtype: floating dtype of every leaf; default float64 when ``jax_enable_x64`` is on,
        float32 otherwise.
    """
    if dtype is None:
        dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    return Params(**{k: jnp.asarray(v, dtype=dtype) for k, v in _DEFAULTS.items()})


# ---------------------------------------------------------------------------------------------
# Derived quantities (pure functions of the leaves)


def piston_areas(p: Params):
    """(A1, A2) in m^2: cap-side area pi D^2/4 and annulus area pi (D^2 - d^2)/4."""
    a1 = jnp.pi * p.bore_diameter**2 / 4.0
    a2 = jnp.pi * (p.bore_diameter**2 - p.rod_diameter**2) / 4.0
    return a1, a2


def home_attitude(p: Params):
    """q_home = (0, 0, home_yaw), (3,) rad."""
    zero = jnp.zeros_like(p.home_yaw)
    return jnp.stack([zero, zero, p.home_yaw])


def lower_joints(p: Params):
    """B_i = (R2 cos eta_i, R2 sin eta_i, 0) in {N}, shape (3 legs, 3) m (SPEC 1, Eq. 1)."""
    c, s = jnp.cos(p.joint_angles), jnp.sin(p.joint_angles)
    return jnp.stack([p.lower_radius * c, p.lower_radius * s, jnp.zeros_like(c)], axis=-1)


def upper_joints_platform(p: Params):
    """a_i = (R1 cos eta_i, R1 sin eta_i, 0) in {A}, shape (3 legs, 3) m (SPEC 1, Eq. 2)."""
    c, s = jnp.cos(p.joint_angles), jnp.sin(p.joint_angles)
    return jnp.stack([p.upper_radius * c, p.upper_radius * s, jnp.zeros_like(c)], axis=-1)


# ---------------------------------------------------------------------------------------------
# Validation

_POSITIVE = [
    "upper_radius", "lower_radius", "joint_height", "gravity", "platform_mass",
    "platform_inertia", "barrel_mass", "barrel_inertia_transverse", "barrel_inertia_axial",
    "rod_mass", "rod_inertia_transverse", "rod_inertia_axial", "bore_diameter", "rod_diameter",
    "stroke", "supply_pressure", "tank_pressure", "oil_density", "bulk_modulus",
    "dead_volume_a", "dead_volume_b", "valve_flow_gain", "spool_natural_frequency",
    "spool_damping", "laminar_pressure", "spool_lap", "coulomb_velocity",
    "end_stop_stiffness", "end_stop_smoothing", "cavitation_pressure",
]
_NON_NEGATIVE = [
    "barrel_com_offset", "rod_com_offset", "internal_leakage", "viscous_friction",
    "coulomb_friction", "end_stop_damping",
]


def _fail(field: str, value, allowed: str):
    raise ValueError(f"Params.{field} = {np.array2string(np.asarray(value), precision=6)} "
                     f"is not allowed: must be {allowed}")


def validate_params(p: Params) -> Params:
    """Reject physically impossible parameters with a ``ValueError`` naming field, value, range.

    Works on concrete (non-traced) values; batched leaves (a sweep) are checked element-wise.
    Returns ``p`` unchanged so it can be chained: ``p = validate_params(p)``.
    """
    if not isinstance(p, Params):
        raise TypeError(f"expected ups3s_jax.Params, got {type(p).__name__}")
    v = {f.name: np.asarray(getattr(p, f.name)) for f in dataclasses.fields(Params)}
    for name, arr in v.items():
        want = _VECTOR_FIELDS.get(name, ())
        if arr.shape[arr.ndim - len(want):] != want:
            _fail(name, arr, f"an array whose trailing shape is {want}")
        if not np.all(np.isfinite(arr)):
            _fail(name, arr, "finite")
    for name in _POSITIVE:
        if np.any(v[name] <= 0):
            _fail(name, v[name], "> 0")
    for name in _NON_NEGATIVE:
        if np.any(v[name] < 0):
            _fail(name, v[name], ">= 0")
    if np.any(v["rod_diameter"] >= v["bore_diameter"]):
        _fail("rod_diameter", v["rod_diameter"],
              f"< bore_diameter = {np.asarray(v['bore_diameter'])} m (rod wider than bore)")
    if np.any(v["supply_pressure"] <= v["tank_pressure"]):
        _fail("supply_pressure", v["supply_pressure"],
              f"> tank_pressure = {np.asarray(v['tank_pressure'])} Pa")
    if np.any(v["spool_damping"] > 10):
        _fail("spool_damping", v["spool_damping"], "in (0, 10]")
    if np.any(np.abs(v["platform_com"]) > 1.0):
        _fail("platform_com", v["platform_com"], "within 1 m of the central joint per axis")
    inertia = v["platform_inertia"]
    i1, i2, i3 = inertia[..., 0], inertia[..., 1], inertia[..., 2]
    if np.any(i1 + i2 < i3) or np.any(i2 + i3 < i1) or np.any(i3 + i1 < i2):
        _fail("platform_inertia", inertia,
              "principal moments obeying the triangle inequality (I1 + I2 >= I3, ...)")
    for part in ("barrel", "rod"):
        ax, tr = v[f"{part}_inertia_axial"], v[f"{part}_inertia_transverse"]
        if np.any(ax > 2 * tr):
            _fail(f"{part}_inertia_axial", ax,
                  f"<= 2 * {part}_inertia_transverse = {2 * tr} kg m^2 (triangle inequality)")
    # the leg must be longer than its stroke allows it to shrink: L_min = l_home - S/2 > 0
    b = np.stack([v["lower_radius"] * np.cos(v["joint_angles"]),
                  v["lower_radius"] * np.sin(v["joint_angles"])], -1)
    a = np.stack([v["upper_radius"] * np.cos(v["joint_angles"] + v["home_yaw"][..., None]),
                  v["upper_radius"] * np.sin(v["joint_angles"] + v["home_yaw"][..., None])], -1)
    l_home = np.sqrt(np.sum((a - b) ** 2, -1) + v["joint_height"][..., None] ** 2)
    if np.any(v["stroke"] / 2 >= np.min(l_home, -1)):
        _fail("stroke", v["stroke"], f"< 2 * home leg length = {2 * np.min(l_home)} m")
    for part, cap in (("barrel_com_offset", "barrel"), ("rod_com_offset", "rod")):
        if np.any(v[part] >= np.min(l_home, -1)):
            _fail(part, v[part], f"< home leg length = {np.min(l_home)} m (on the {cap})")
    return p
