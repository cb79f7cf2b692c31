"""The standard robustness study (SPEC 2 "load uncertainty", SPEC 3 ranges, SPEC 5 sensors).

Grid: effective bulk modulus 2e8 .. 1.4e9 Pa (SPEC 3) x payload scale 0.5x .. 2x on the
platform mass (200 kg nominal).

Monte-Carlo distributions (independent; "relative" = factor on the nominal value):

| target | distribution | why |
|---|---|---|
| bulk_modulus | uniform 2e8 .. 1.4e9 Pa | SPEC 3 sweep range (entrained air, hoses) |
| platform_mass | uniform 0.5 .. 2 x 200 kg | payload scale (SPEC 2 load uncertainty) |
| platform_com | normal, mean (0, 0, 0.10) m, std (0.03, 0.03, 0.03) m | lateral offset and height of the payload's centre of mass |
| external_torque | normal, mean 0, std (50, 50, 10) N m | disturbance torque (roll, pitch, yaw) |
| viscous_friction | uniform 0.5 .. 2 x 1500 N s/m | seal friction |
| coulomb_friction | uniform 0.5 .. 2 x 150 N | seal friction |
| valve_flow_gain | truncated normal 1 +- 0.1, in [0.7, 1.3] x nominal | valve-to-valve spread |
| supply_pressure | uniform 0.85 .. 1.05 x 10.1 MPa | pump / accumulator droop |
| sensors.displacement_noise_std | uniform 0.5 .. 2 x 3e-5 m | transducer noise |
| sensors.inclinometer_noise_std | uniform 0.5 .. 2 x 5.6e-4 rad | inclinometer noise |
"""

from __future__ import annotations

from .spec import SweepSpec, linspace, normal, truncated_normal, uniform

__all__ = ["standard_distributions", "standard_grid", "BULK_RANGE", "PAYLOAD_RANGE"]

BULK_RANGE = (2.0e8, 1.4e9)     # Pa
PAYLOAD_RANGE = (0.5, 2.0)      # x nominal platform mass


def standard_distributions() -> dict:
    """The Monte-Carlo distributions of the table above ({target: Distribution})."""
    return {
        "bulk_modulus": uniform(*BULK_RANGE),
        "platform_mass": uniform(*PAYLOAD_RANGE, relative=True),
        "platform_com": normal([0.0, 0.0, 0.10], [0.03, 0.03, 0.03]),
        "external_torque": normal([0.0, 0.0, 0.0], [50.0, 50.0, 10.0]),
        "viscous_friction": uniform(0.5, 2.0, relative=True),
        "coulomb_friction": uniform(0.5, 2.0, relative=True),
        "valve_flow_gain": truncated_normal(1.0, 0.1, 0.7, 1.3, relative=True),
        "supply_pressure": uniform(0.85, 1.05, relative=True),
        "sensors.displacement_noise_std": uniform(0.5, 2.0, relative=True),
        "sensors.inclinometer_noise_std": uniform(0.5, 2.0, relative=True),
    }


def standard_grid(n_bulk: int = 7, n_payload: int = 7) -> dict:
    """Bulk modulus x payload scale grid axes."""
    return {"bulk_modulus": linspace(*BULK_RANGE, n_bulk),
            "platform_mass": linspace(*PAYLOAD_RANGE, n_payload, relative=True)}


def standard_monte_carlo(n_samples: int, seed: int = 0) -> SweepSpec:
    return SweepSpec(distributions=standard_distributions(), n_samples=n_samples, seed=seed)


def standard_grid_spec(n_bulk: int = 7, n_payload: int = 7, n_samples: int = 1,
                       seed: int = 0) -> SweepSpec:
    return SweepSpec(grid=standard_grid(n_bulk, n_payload), n_samples=n_samples, seed=seed)
