"""Physical parameters of the 3UPS/S platform (docs/model.md, sections 1-4) as one JAX pytree.

Every number is a leaf of :class:`Params`, so ``jax.vmap`` / ``jax.grad`` / sharding work on any of
them (bulk modulus, payload mass, friction, ...). Units are SI throughout; each field declares its
unit, shape, allowed and plausible range (``ups3s_jax.fields``). Quantities derived from the
leaves (piston areas, home leg length, minimum leg length, ...) are functions of the leaves,
never stored, so a sweep of a leaf carries through.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .fields import NON_NEGATIVE, POSITIVE, Range, check_fields, field_infos, format_value, leaf

__all__ = [
    "Params",
    "default_params",
    "validate_params",
    "piston_areas",
    "home_attitude",
    "lower_joints",
    "upper_joints_platform",
]


# where the defaults come from (docs/model.md sections; the paper gives geometry only)
_MASS = "project's choice: the paper gives no mass properties (section 3)"
_HYDRAULIC = "project's choice: the paper gives no hydraulic data (section 4)"
_SMOOTHING = "project's choice: smoothing of the model (section 4)"


@dataclasses.dataclass(frozen=True)
class Params:
    """All constants of the plant, one leaf per field (scalars unless a shape is given).

    Each field is declared with its :class:`~ups3s_jax.fields.FieldInfo` (unit, shape, allowed
    and plausible range, group, one-line description, the paper's symbol and the default's
    source): ``fields.field_infos(Params)`` reads them, ``ups3s info`` prints them
    (``catalog.parameter_table``), and :func:`validate_params`, the sweep targets, the
    sensitivity groups and ``--set`` are derived from them. Groups: geometry (docs/model.md
    section 2), mass and load (section 3), hydraulics, friction, end stops and the
    regularisation scales of the smooth model (section 4).

    Notes beyond the one-line descriptions:
      - x1 = l - L_min with L_min = l_home - S/2 (home is mid-stroke).
      - ``oil_density`` is kept for reference: K_Q already contains sqrt(2/rho) (the paper's
        erratum, docs/model.md section 4).
      - ``dead_volume_a`` / ``_b`` are the chamber volumes at the stroke end that empties them.
      - ``spool_lap``: each land is open by spool_lap/2 at x_v = 0 (valve centre leakage).
      - ``bulk_modulus`` E' is the liquid's; with ``air_fraction``, ``air_polytropic_index``
        and ``atmospheric_pressure`` it gives the mixture modulus E(P) of
        ``hydraulics.effective_bulk_modulus`` (docs/model.md section 4), which tends to E' at
        high pressure and to the gas law n (P - p_v) near ``cavitation_pressure`` p_v.
    """

    upper_radius: Any = leaf("m", "geometry", "radius R1 of the upper (spherical) joints in {A}",
        allowed=POSITIVE, plausible=(0.05, 5.0), symbol="R1", source="paper, Section 5")
    lower_radius: Any = leaf("m", "geometry", "radius R2 of the lower (universal) joints in {N}",
        allowed=POSITIVE, plausible=(0.05, 5.0), symbol="R2", source="paper, Section 5")
    joint_height: Any = leaf("m", "geometry", "height h of the central spherical joint P above O",
        allowed=POSITIVE, plausible=(0.1, 10.0), symbol="h", source="paper, Section 5")
    joint_angles: Any = leaf("rad", "geometry", "angular positions eta of the three legs",
        shape=(3,), plausible=(-2 * math.pi, 2 * math.pi), symbol="eta",
        source="paper, Section 2 (the printed Eq. 1 is corrected, section 9)")
    home_yaw: Any = leaf("rad", "geometry", "yaw of the home pose q_home = (0, 0, home_yaw)",
        plausible=(-math.pi, math.pi), source="paper, Section 5 (its initial rotation angle pi/6)")
    gravity: Any = leaf("m/s^2", "mass", "magnitude g of gravity, acting along -n3",
        allowed=POSITIVE, plausible=(0.1, 30.0), symbol="g", source="standard gravity")
    platform_mass: Any = leaf("kg", "mass", "mass of the platform with its payload",
        allowed=POSITIVE, plausible=(1.0, 1e5), source=_MASS)
    platform_com: Any = leaf("m", "mass", "platform centre of mass from P, components in {A}",
        shape=(3,), allowed=Range(-1.0, 1.0), plausible=(-0.5, 0.5), source=_MASS)
    platform_inertia: Any = leaf("kg m^2", "mass",
        "principal moments of the platform about its centre of mass in {A}", shape=(3,),
        allowed=POSITIVE, plausible=(0.001, 1e5), source=_MASS)
    barrel_mass: Any = leaf("kg", "mass", "mass of each leg's lower part L_d (barrel)",
        allowed=POSITIVE, plausible=(0.01, 1000.0), source=_MASS)
    barrel_com_offset: Any = leaf("m", "mass", "barrel centre of mass at B_i + offset s_i",
        allowed=NON_NEGATIVE, plausible=(0.0, 3.0), source=_MASS)
    barrel_inertia_transverse: Any = leaf("kg m^2", "mass",
        "barrel moment of inertia about a transverse axis through its centre of mass",
        allowed=POSITIVE, plausible=(1e-6, 1000.0), source=_MASS)
    barrel_inertia_axial: Any = leaf("kg m^2", "mass", "barrel moment of inertia about its axis",
        allowed=POSITIVE, plausible=(1e-7, 100.0), source=_MASS)
    rod_mass: Any = leaf("kg", "mass", "mass of each leg's upper part L_u (rod)", allowed=POSITIVE,
        plausible=(0.01, 1000.0), source=_MASS)
    rod_com_offset: Any = leaf("m", "mass", "rod centre of mass at A_i - offset s_i",
        allowed=NON_NEGATIVE, plausible=(0.0, 3.0), source=_MASS)
    rod_inertia_transverse: Any = leaf("kg m^2", "mass",
        "rod moment of inertia about a transverse axis through its centre of mass",
        allowed=POSITIVE, plausible=(1e-6, 1000.0), source=_MASS)
    rod_inertia_axial: Any = leaf("kg m^2", "mass", "rod moment of inertia about its axis",
        allowed=POSITIVE, plausible=(1e-8, 100.0), source=_MASS)
    external_force: Any = leaf("N", "load", "constant force on the platform centre of mass, in {N}",
        shape=(3,), plausible=(-1e5, 1e5), source="none by default; swept as load uncertainty")
    external_torque: Any = leaf("N m", "load", "constant torque on the platform, in {N}",
        shape=(3,), plausible=(-1e4, 1e4), source="none by default; swept as load uncertainty")
    bore_diameter: Any = leaf("m", "hydraulics", "cylinder bore D; cap-side area A1 = pi D^2/4",
        allowed=POSITIVE, plausible=(0.005, 0.5), symbol="D", source=_HYDRAULIC)
    rod_diameter: Any = leaf("m", "hydraulics", "piston rod d; annulus area A2 = pi (D^2 - d^2)/4",
        allowed=POSITIVE, plausible=(0.002, 0.5), symbol="d", source=_HYDRAULIC)
    stroke: Any = leaf("m", "geometry", "actuator stroke S; x1 = l - L_min, L_min = l_home - S/2",
        allowed=POSITIVE, plausible=(0.01, 5.0), symbol="S", source=_HYDRAULIC)
    supply_pressure: Any = leaf("Pa", "hydraulics", "supply pressure Ps (absolute)",
        allowed=POSITIVE, plausible=(1e6, 5e7), symbol="Ps", source=_HYDRAULIC)
    tank_pressure: Any = leaf("Pa", "hydraulics", "tank (return) pressure P0 (absolute)",
        allowed=POSITIVE, plausible=(1e4, 2e6), symbol="P0", source=_HYDRAULIC)
    oil_density: Any = leaf("kg/m^3", "hydraulics",
        "oil density rho (kept for reference: K_Q holds sqrt(2/rho))", allowed=POSITIVE,
        plausible=(600.0, 1200.0), symbol="rho", source="mineral hydraulic oil")
    bulk_modulus: Any = leaf("Pa", "hydraulics",
        "bulk modulus E' of the oil without entrained air, both chambers", allowed=POSITIVE,
        plausible=(1e7, 3e9), symbol="E'",
        source=_HYDRAULIC)
    dead_volume_a: Any = leaf("m^3", "hydraulics",
        "chamber A volume at the stroke end that empties it", allowed=POSITIVE,
        plausible=(1e-8, 0.01), symbol="V_A0", source=_HYDRAULIC)
    dead_volume_b: Any = leaf("m^3", "hydraulics",
        "chamber B volume at the stroke end that empties it", allowed=POSITIVE,
        plausible=(1e-8, 0.01), symbol="V_B0", source=_HYDRAULIC)
    valve_flow_gain: Any = leaf("m^3/(s sqrt(Pa))", "hydraulics",
        "flow gain K_Q: each land passes K_Q |x_v| sqrt(dp)", allowed=POSITIVE,
        plausible=(1e-10, 1e-4), symbol="K_Q",
        source="project's choice: rated 20 L/min at 3.5 MPa per land (section 4)")
    spool_natural_frequency: Any = leaf("Hz", "hydraulics",
        "natural frequency of the second-order spool dynamics", allowed=POSITIVE,
        plausible=(1.0, 1000.0), source=_HYDRAULIC)
    spool_damping: Any = leaf("-", "hydraulics", "damping ratio of the spool dynamics",
        allowed=Range(0.0, 10.0, low_open=True), plausible=(0.05, 5.0), source=_HYDRAULIC)
    laminar_pressure: Any = leaf("Pa", "regularisation",
        "transition pressure p_cr of the regularised orifice law", allowed=POSITIVE,
        plausible=(100.0, 2e6), symbol="p_cr", source=_SMOOTHING)
    spool_lap: Any = leaf("-", "regularisation",
        "opening scale of the smooth positive part of x_v (centre leakage)", allowed=POSITIVE,
        plausible=(1e-6, 0.1), source=_SMOOTHING)
    internal_leakage: Any = leaf("m^3/(s Pa)", "hydraulics",
        "laminar cross-piston leakage coefficient A -> B (0: none)", allowed=NON_NEGATIVE,
        plausible=(0.0, 1e-9), symbol="C_L", source="none, as the paper's Eq. 13 assumes")
    viscous_friction: Any = leaf("N s/m", "friction",
        "viscous friction coefficient C_v of each actuator", allowed=NON_NEGATIVE,
        plausible=(0.0, 1e6), symbol="C_v", source=_HYDRAULIC)
    coulomb_friction: Any = leaf("N", "friction", "Coulomb friction force F_c of each actuator",
        allowed=NON_NEGATIVE, plausible=(0.0, 1e5), symbol="F_c", source=_HYDRAULIC)
    coulomb_velocity: Any = leaf("m/s", "regularisation",
        "velocity scale of the tanh-smoothed Coulomb friction", allowed=POSITIVE,
        plausible=(1e-6, 0.1), source=_SMOOTHING)
    end_stop_stiffness: Any = leaf("N/m", "end stops", "stiffness of the end stops outside [0, S]",
        allowed=POSITIVE, plausible=(1e4, 1e10), source=_HYDRAULIC)
    end_stop_damping: Any = leaf("N s/m", "end stops", "damping of the end stops while in contact",
        allowed=NON_NEGATIVE, plausible=(0.0, 1e8), source=_HYDRAULIC)
    end_stop_smoothing: Any = leaf("m", "regularisation",
        "length scale of the smooth end-stop contact onset", allowed=POSITIVE,
        plausible=(1e-7, 0.01), source=_SMOOTHING)
    cavitation_pressure: Any = leaf("Pa", "hydraulics",
        "vapour / air-release pressure p_v (absolute): the chamber pressure stays above it",
        allowed=POSITIVE, plausible=(100.0, 5e4), symbol="p_v",
        source="chosen (2 kPa; docs/model.md, section 4)")
    air_fraction: Any = leaf("-", "hydraulics",
        "entrained (undissolved) air per volume of liquid at atmospheric pressure",
        allowed=Range(0.0, 0.5), plausible=(0.0, 0.05), symbol="alpha",
        source="chosen (0.1 %; docs/model.md, section 4)")
    air_polytropic_index: Any = leaf("-", "hydraulics",
        "polytropic index n of the entrained air (1 isothermal .. 1.4 adiabatic)",
        allowed=Range(1.0, 1.4), plausible=(1.0, 1.4), symbol="n",
        source="isothermal (docs/model.md, section 4)")
    atmospheric_pressure: Any = leaf("Pa", "hydraulics",
        "pressure at which air_fraction is given (absolute)", allowed=POSITIVE,
        plausible=(5e4, 1.2e5), symbol="p_atm", source="standard atmosphere")

    def replace(self, **changes) -> "Params":
        """A copy with some leaves replaced (unknown names raise ``TypeError``)."""
        return dataclasses.replace(self, **changes)


jax.tree_util.register_dataclass(
    Params, data_fields=[f.name for f in dataclasses.fields(Params)], meta_fields=[]
)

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
    cavitation_pressure=2.0e3,
    air_fraction=1.0e-3,
    air_polytropic_index=1.0,
    atmospheric_pressure=1.01325e5,
)


def default_params(dtype=None) -> Params:
    """The default parameters (docs/model.md, section 1) as a :class:`Params` pytree.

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
    """B_i = (R2 cos eta_i, R2 sin eta_i, 0) in {N}, shape (3 legs, 3) m (Eq. 1)."""
    c, s = jnp.cos(p.joint_angles), jnp.sin(p.joint_angles)
    return jnp.stack([p.lower_radius * c, p.lower_radius * s, jnp.zeros_like(c)], axis=-1)


def upper_joints_platform(p: Params):
    """a_i = (R1 cos eta_i, R1 sin eta_i, 0) in {A}, shape (3 legs, 3) m (Eq. 2)."""
    c, s = jnp.cos(p.joint_angles), jnp.sin(p.joint_angles)
    return jnp.stack([p.upper_radius * c, p.upper_radius * s, jnp.zeros_like(c)], axis=-1)


# ---------------------------------------------------------------------------------------------
# Validation

def _fail(field: str, value, allowed: str):
    unit = field_infos(Params)[field].unit
    raise ValueError(f"Params.{field} = {format_value(value, unit)} is not allowed: must be "
                     f"{allowed}")


def validate_params(p: Params, plausibility: str = "warn") -> Params:
    """Reject impossible parameters with a ``ValueError`` naming field, value, unit and range.

    Per field (from its :class:`~ups3s_jax.fields.FieldInfo`): a real number (not a string,
    None, bool or complex value), the declared trailing shape, finite, inside the allowed range;
    then the rules that couple fields (rod narrower than the bore, supply above tank pressure,
    inertia triangle inequalities, a stroke shorter than twice the home leg, centre-of-mass
    offsets shorter than the leg). Last, a value outside its field's plausible range gives an
    :class:`~ups3s_jax.fields.ImplausibleValueWarning` (``plausibility="error"``: a
    ``ValueError``; ``"ignore"``: nothing).

    Works on concrete values; batched leaves (a sweep, any leading shape) are checked
    element-wise; traced leaves (under jit / grad / vmap) are skipped. Returns ``p`` unchanged so
    it can be chained: ``p = validate_params(p)``.
    """
    if not isinstance(p, Params):
        raise TypeError(f"expected ups3s_jax.Params, got {type(p).__name__}")
    infos = field_infos(Params)
    v = check_fields("Params", p, infos, plausibility="ignore")
    if len(v) == len(infos):
        _check_coupled(v)
    if plausibility != "ignore":
        check_fields("Params", p, infos, plausibility=plausibility)
    return p


def _check_coupled(v: dict) -> None:
    """The rules between fields (concrete float64 arrays, any leading batch shape)."""
    if np.any(v["rod_diameter"] >= v["bore_diameter"]):
        _fail("rod_diameter", v["rod_diameter"],
              f"< bore_diameter = {format_value(v['bore_diameter'], 'm')} (rod wider than bore)")
    if np.any(v["cavitation_pressure"] >= v["tank_pressure"]):
        _fail("cavitation_pressure", v["cavitation_pressure"],
              f"< tank_pressure = {format_value(v['tank_pressure'], 'Pa')} (absolute)")
    if np.any(v["supply_pressure"] <= v["tank_pressure"]):
        _fail("supply_pressure", v["supply_pressure"],
              f"> tank_pressure = {format_value(v['tank_pressure'], 'Pa')}")
    inertia = v["platform_inertia"]
    i1, i2, i3 = inertia[..., 0], inertia[..., 1], inertia[..., 2]
    if np.any(i1 + i2 < i3) or np.any(i2 + i3 < i1) or np.any(i3 + i1 < i2):
        _fail("platform_inertia", inertia,
              "principal moments obeying the triangle inequality (I1 + I2 >= I3, ...)")
    for part in ("barrel", "rod"):
        ax, tr = v[f"{part}_inertia_axial"], v[f"{part}_inertia_transverse"]
        if np.any(ax > 2 * tr):
            _fail(f"{part}_inertia_axial", ax,
                  f"<= 2 * {part}_inertia_transverse = {format_value(2 * tr, 'kg m^2')} "
                  "(triangle inequality)")
    # the leg must be longer than its stroke allows it to shrink: L_min = l_home - S/2 > 0.
    # Scalars get a trailing leg axis, so batched scalars broadcast against the (..., 3) angles.
    eta = v["joint_angles"]
    b = np.stack([v["lower_radius"][..., None] * np.cos(eta),
                  v["lower_radius"][..., None] * np.sin(eta)], -1)
    eta_a = eta + v["home_yaw"][..., None]
    a = np.stack([v["upper_radius"][..., None] * np.cos(eta_a),
                  v["upper_radius"][..., None] * np.sin(eta_a)], -1)
    l_home = np.sqrt(np.sum((a - b) ** 2, -1) + v["joint_height"][..., None] ** 2)
    l_min = np.min(l_home, -1)
    if np.any(v["stroke"] / 2 >= l_min):
        _fail("stroke", v["stroke"],
              f"< 2 * home leg length = {format_value(2 * np.min(l_min), 'm')}")
    for part, cap in (("barrel_com_offset", "barrel"), ("rod_com_offset", "rod")):
        if np.any(v[part] >= l_min):
            _fail(part, v[part], f"< home leg length = {format_value(np.min(l_min), 'm')} "
                                 f"(on the {cap})")
