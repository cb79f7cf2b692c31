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

__all__ = ["Measurement", "ReferenceSample", "Controller"]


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
