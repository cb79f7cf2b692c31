"""The plant uncertainty of this project, in one table: robust tuning and the standard sweep draw
from it (``tuning.robust`` the load rows, ``sweeps.standard`` every row).

The paper states no spreads; these are this project's choice, meant to be wide. "relative" means
a factor on the nominal value (docs/model.md, section 1 for the nominal values).

| target | distribution | rows | why |
|---|---|---|---|
| bulk_modulus | log-uniform 2e8 .. 1.4e9 Pa | load | entrained air, hoses; the studied range |
| platform_mass | log-uniform 0.5 .. 2 x nominal (200 kg) | load | payload scale |
| platform_com | uniform x, y in [-0.05, 0.05] m, z in [0.05, 0.15] m | load | payload's centre of mass: lateral offset and height |
| external_torque | uniform [-50, 50] N m per axis | load | constant disturbance torque (roll, pitch, yaw) |
| viscous_friction | uniform 0.5 .. 2 x nominal (1500 N s/m) | component | seal friction |
| coulomb_friction | uniform 0.5 .. 2 x nominal (150 N) | component | seal friction |
| valve_flow_gain | truncated normal 1 +- 0.1 in [0.7, 1.3] x nominal | component | valve-to-valve spread |
| supply_pressure | uniform 0.85 .. 1.05 x nominal (10.1 MPa) | component | pump / accumulator droop |
| sensors.displacement_noise_std | uniform 0.5 .. 2 x nominal (3e-5 m) | component | transducer noise |
| sensors.inclinometer_noise_std | uniform 0.5 .. 2 x nominal (5.6e-4 rad) | component | inclinometer noise |

Why log-uniform for the bulk modulus and the payload scale: both are positive scale factors over
a factor of 7 and 4, and what they change goes with their logarithm (the hydraulic natural
frequency with sqrt(E'), the payload's inertia with its mass), so every factor of the range gets
the same share of samples. A uniform bulk modulus puts only 1/6 of the samples below 4e8 Pa,
where the soft oil makes the plant hardest to control (docs/model.md, section 6); log-uniform
puts 36 % there. Until this table, ``sweeps.standard`` drew both uniformly (and the centre of
mass and the torque from normals) while ``tuning.robust`` drew them as here: sweep results from
before it (``benchmarks/results/sweep_1024*.json``, docs/sweeps.md) come from that other
distribution.

Robust tuning also scales the platform's inertia with the payload factor (the payload grows as a
whole: ``PlantSampler.scale_inertia``); a sweep target is drawn independently of the others, so
the standard sweep does not.
"""

from __future__ import annotations

import dataclasses

from .spec import Distribution, log_uniform, truncated_normal, uniform

__all__ = ["UncertainLeaf", "PLANT_UNCERTAINTY", "LOAD_TARGETS", "distributions",
           "BULK_MODULUS_RANGE", "MASS_SCALE_RANGE", "COM_LATERAL", "COM_HEIGHT_RANGE",
           "TORQUE_HALF_WIDTH"]

BULK_MODULUS_RANGE = (2.0e8, 1.4e9)   # Pa
MASS_SCALE_RANGE = (0.5, 2.0)         # x nominal platform mass
COM_LATERAL = 0.05                    # m, half-width of the x and y offsets in {A}
COM_HEIGHT_RANGE = (0.05, 0.15)       # m, z of the centre of mass above P in {A}
TORQUE_HALF_WIDTH = 50.0              # N m per axis, in {N}


@dataclasses.dataclass(frozen=True)
class UncertainLeaf:
    """One row: ``target`` (a sweep target name), its ``distribution``, ``rows`` ("load": robust
    tuning draws it too; "component": the sweep only) and ``why``."""

    target: str
    distribution: Distribution
    rows: str
    why: str


PLANT_UNCERTAINTY: tuple[UncertainLeaf, ...] = (
    UncertainLeaf("bulk_modulus", log_uniform(*BULK_MODULUS_RANGE), "load",
                  "entrained air, hoses; the studied range"),
    UncertainLeaf("platform_mass", log_uniform(*MASS_SCALE_RANGE, relative=True), "load",
                  "payload scale"),
    UncertainLeaf("platform_com",
                  uniform([-COM_LATERAL, -COM_LATERAL, COM_HEIGHT_RANGE[0]],
                          [COM_LATERAL, COM_LATERAL, COM_HEIGHT_RANGE[1]]), "load",
                  "payload's centre of mass: lateral offset and height"),
    UncertainLeaf("external_torque", uniform([-TORQUE_HALF_WIDTH] * 3, [TORQUE_HALF_WIDTH] * 3),
                  "load", "constant disturbance torque (roll, pitch, yaw)"),
    UncertainLeaf("viscous_friction", uniform(0.5, 2.0, relative=True), "component",
                  "seal friction"),
    UncertainLeaf("coulomb_friction", uniform(0.5, 2.0, relative=True), "component",
                  "seal friction"),
    UncertainLeaf("valve_flow_gain", truncated_normal(1.0, 0.1, 0.7, 1.3, relative=True),
                  "component", "valve-to-valve spread"),
    UncertainLeaf("supply_pressure", uniform(0.85, 1.05, relative=True), "component",
                  "pump / accumulator droop"),
    UncertainLeaf("sensors.displacement_noise_std", uniform(0.5, 2.0, relative=True),
                  "component", "transducer noise"),
    UncertainLeaf("sensors.inclinometer_noise_std", uniform(0.5, 2.0, relative=True),
                  "component", "inclinometer noise"),
)
LOAD_TARGETS = tuple(u.target for u in PLANT_UNCERTAINTY if u.rows == "load")


def distributions(rows: str | None = None) -> dict:
    """{target: Distribution} of the table (``rows``: "load", "component" or None for all)."""
    return {u.target: u.distribution for u in PLANT_UNCERTAINTY if rows in (None, u.rows)}
