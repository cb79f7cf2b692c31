"""The standard robustness study: the plant-uncertainty table of ``sweeps.uncertainty`` (every
row) as Monte-Carlo distributions, and a bulk modulus x payload grid.

Grid: effective bulk modulus 2e8 .. 1.4e9 Pa (docs/model.md, section 1) x payload scale
0.5x .. 2x on the platform mass (200 kg nominal), equally spaced (heat-map axes).
"""

from __future__ import annotations

from .spec import SweepSpec, linspace
from .uncertainty import BULK_MODULUS_RANGE, MASS_SCALE_RANGE, distributions

__all__ = ["standard_distributions", "standard_grid", "BULK_RANGE", "PAYLOAD_RANGE"]

BULK_RANGE = BULK_MODULUS_RANGE     # Pa
PAYLOAD_RANGE = MASS_SCALE_RANGE    # x nominal platform mass


def standard_distributions() -> dict:
    """The Monte-Carlo distributions of the plant-uncertainty table ({target: Distribution})."""
    return distributions()


def standard_grid(n_bulk: int = 7, n_payload: int = 7) -> dict:
    """Bulk modulus x payload scale grid axes."""
    return {"bulk_modulus": linspace(*BULK_RANGE, n_bulk),
            "platform_mass": linspace(*PAYLOAD_RANGE, n_payload, relative=True)}


def standard_monte_carlo(n_samples: int, seed: int = 0) -> SweepSpec:
    return SweepSpec(distributions=standard_distributions(), n_samples=n_samples, seed=seed)


def standard_grid_spec(n_bulk: int = 7, n_payload: int = 7, n_samples: int = 1,
                       seed: int = 0) -> SweepSpec:
    return SweepSpec(grid=standard_grid(n_bulk, n_payload), n_samples=n_samples, seed=seed)
