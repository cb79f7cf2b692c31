"""The controller interface of the rollout.

A controller is a pair of pure functions bundled in :class:`Controller`:

  init(measurement, reference_sample, gains) -> ctrl_state
  step(ctrl_state, measurement, reference_sample, gains) -> (ctrl_state, valve_input (3,))

called once per control sample (1 kHz by default) with a zero-order hold on the valve input.
The controller sees only :class:`Measurement` (what the sensors give) and the reference; the true
plant parameters of a sweep sample never reach it: whatever it knows of the plant (nominal
pressures, areas, ...) is fixed when the controller is built.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax

__all__ = ["Measurement", "ReferenceSample", "Controller", "gains_to_dict", "gains_from_dict"]


class Measurement(NamedTuple):
    """Sensor readings at one control sample.

    t: () s; displacement: (3,) m, measured actuator displacements x1 (quantised, noisy);
    attitude: (3,) rad, inclinometer reading (the paper's controllers do not use it).
    """

    t: jax.Array
    displacement: jax.Array
    attitude: jax.Array


class ReferenceSample(NamedTuple):
    """The reference at one control sample: attitude q (3,) rad and rate qdot (3,) rad/s, and the
    actuator displacement reference r = l(q_ref) - L_min (3,) m with its rate rdot (3,) m/s."""

    t: jax.Array
    q: jax.Array
    qdot: jax.Array
    displacement: jax.Array
    velocity: jax.Array


class Controller(NamedTuple):
    """A pluggable controller: ``name``, ``init``, ``step`` (see module docstring) and
    ``default_gains()``, the hand-set gains as a pytree whose leaves may be tuned."""

    name: str
    init: Callable[[Measurement, ReferenceSample, Any], Any]
    step: Callable[[Any, Measurement, ReferenceSample, Any], tuple[Any, jax.Array]]
    default_gains: Callable[[], Any]


def gains_to_dict(gains) -> dict:
    """A gains NamedTuple -> {name: float or list} (for JSON files)."""
    import numpy as np

    return {k: np.asarray(v).tolist() for k, v in gains._asdict().items()}


def gains_from_dict(controller: Controller, values: dict):
    """{name: value} -> the controller's gains NamedTuple; names not given keep their hand-set
    values, an unknown name raises ``ValueError`` naming it and the allowed names."""
    import jax.numpy as jnp

    default = controller.default_gains()
    unknown = sorted(set(values) - set(default._fields))
    if unknown:
        raise ValueError(f"gains for controller {controller.name!r}: unknown name(s) {unknown}; "
                         f"allowed: {list(default._fields)}")
    return default._replace(**{k: jnp.asarray(v) for k, v in values.items()})
