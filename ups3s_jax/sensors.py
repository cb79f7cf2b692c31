"""Sensor models (model.md 8): actuator displacement transducers, inclinometer, velocity estimate.

The controller sees only what sensors give (model.md 7): the displacement x1 of each actuator
(velocity by a filtered derivative) and, for the outer loop, an attitude. The prototype's sensors
(paper Sec. 5): displacement accuracy 0.02 % of stroke, inclinometer +-1.67e-3 rad.

Choices (defaults of :class:`SensorConfig`, stroke S = 0.45 m):
- displacement_resolution = 0.02 % S = 9e-5 m: the quantisation step of the transducer.
- displacement_noise_std = 0.02 % S / 3 = 3e-5 m: the +-0.02 % accuracy read as a 3-sigma bound
  of white Gaussian noise per sample.
- inclinometer_noise_std = 1.67e-3 / 3 = 5.567e-4 rad: the +-1.67e-3 rad read the same way.
- inclinometer_resolution = 0 (no quantisation; its resolution is not stated).
- velocity_filter_cutoff_hz = 50 Hz: above the paper motion (<= 0.4 Hz) and the hydraulic modes
  the loop must damp (~10 Hz yaw, ~43 Hz roll/pitch, model.md 8) yet low enough that the
  quantisation step differentiated at 1 kHz (9e-5 m / 1 ms = 0.09 m/s spikes) is attenuated
  (the filter's first-sample gain is 1 - exp(-2 pi 50 / 1000) = 0.27).

Randomness only through explicit PRNG keys (``key=None`` means "no noise"). Quantisation
round(x / step) * step has zero derivative almost everywhere; it is implemented straight-through,
x + stop_gradient(round(x/step) step - x), so its value is quantised and its gradient is the
identity (the usual surrogate: gradients see the sensor as ideal). Noise is additive, so its
gradient w.r.t. x is also the identity.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .fields import NON_NEGATIVE, FieldInfo, Range, check_fields, field_infos

__all__ = [
    "SensorConfig",
    "validate_sensors",
    "quantize",
    "measure_displacement",
    "measure_attitude",
    "DerivativeFilterState",
    "derivative_filter_init",
    "derivative_filter_step",
    "derivative_filter",
    "derivative_filter_gain",
]

_STROKE = 0.45  # m, default stroke (model.md 1) (the defaults below are fractions of it)


class SensorConfig(NamedTuple):
    """Sensor parameters; a NamedTuple, hence a JAX pytree (every field is a leaf).

    displacement_resolution:   m, quantisation step of x1 (0 = none); default 0.02 % of 0.45 m
    displacement_noise_std:    m, std of additive Gaussian noise on x1; default 0.02 % S / 3
    inclinometer_noise_std:    rad, std of additive Gaussian noise on roll and pitch;
                               default 1.67e-3 / 3
    inclinometer_resolution:   rad, quantisation step of roll and pitch (0 = none); default 0
    velocity_filter_cutoff_hz: Hz, cutoff of the filtered derivative (inf = raw backward
                               difference); default 50
    """

    displacement_resolution: float = 2e-4 * _STROKE
    displacement_noise_std: float = 2e-4 * _STROKE / 3
    inclinometer_noise_std: float = 1.67e-3 / 3
    inclinometer_resolution: float = 0.0
    velocity_filter_cutoff_hz: float = 50.0

    # unit, group, one-line description, allowed and plausible range of each field (the table
    # that ``fields.field_infos(SensorConfig)`` reads; see ``ups3s_jax.fields``)
    FIELD_INFO = {
        "displacement_resolution": FieldInfo(
            "m", "sensors", "quantisation step of the displacement transducer (0: none)",
            allowed=NON_NEGATIVE, plausible=(0.0, 1e-2), source="0.02 % of the 0.45 m stroke"),
        "displacement_noise_std": FieldInfo(
            "m", "sensors", "std of the additive Gaussian noise on the displacement x1",
            allowed=NON_NEGATIVE, plausible=(0.0, 1e-2),
            source="0.02 % of the stroke read as 3 sigma"),
        "inclinometer_noise_std": FieldInfo(
            "rad", "sensors", "std of the additive Gaussian noise on roll and pitch",
            allowed=NON_NEGATIVE, plausible=(0.0, 0.05), source="1.67e-3 rad read as 3 sigma"),
        "inclinometer_resolution": FieldInfo(
            "rad", "sensors", "quantisation step of roll and pitch (0: none)",
            allowed=NON_NEGATIVE, plausible=(0.0, 0.05), source="not stated: none"),
        "velocity_filter_cutoff_hz": FieldInfo(
            "Hz", "sensors", "cut-off of the filtered-derivative velocity estimate (inf: raw "
            "backward difference)", allowed=Range(0.0, math.inf, low_open=True, allow_inf=True),
            plausible=(1.0, 1e4), source="chosen (50 Hz, see above)"),
    }

    @classmethod
    def ideal(cls, velocity_filter_cutoff_hz: float = 50.0) -> "SensorConfig":
        """No noise and no quantisation: measurements equal the true values exactly.

        The velocity estimator is signal processing, not a sensor error, so it keeps its filter
        (default 50 Hz); pass ``math.inf`` for the raw backward difference.
        """
        return cls(0.0, 0.0, 0.0, 0.0, velocity_filter_cutoff_hz)

    @classmethod
    def prototype(cls) -> "SensorConfig":
        """The defaults (the prototype's accuracies, paper Sec. 5), spelled out."""
        return cls()


def validate_sensors(cfg: SensorConfig, plausibility: str = "warn") -> SensorConfig:
    """Reject impossible sensor settings with a ``ValueError`` naming field, value and range
    (a real number, finite or for the cut-off +inf, >= 0 / > 0); an implausible one warns
    (``plausibility`` as in :func:`~ups3s_jax.params.validate_params`). Batched leaves are
    checked element-wise, traced ones skipped. Returns ``cfg``."""
    if not isinstance(cfg, SensorConfig):
        raise TypeError(f"expected ups3s_jax.SensorConfig, got {type(cfg).__name__}")
    check_fields("SensorConfig", cfg, field_infos(SensorConfig), plausibility)
    return cfg


def quantize(x, step):
    """Round x to the nearest multiple of ``step`` (step <= 0: identity), straight-through.

    Value: round(x / step) * step, error |.| <= step / 2. Gradient w.r.t. x: identity (the
    rounding is inside ``stop_gradient``). Shapes broadcast; units those of x.
    """
    x = jnp.asarray(x)
    step = jnp.asarray(step, x.dtype)
    on = step > 0
    safe = jnp.where(on, step, jnp.ones_like(step))
    xq = x + jax.lax.stop_gradient(jnp.round(x / safe) * safe - x)
    return jnp.where(on, xq, x)


def _noise(key, shape, dtype, std):
    # no draw at all for key=None or a concrete zero std (the ideal config): exact and cheap
    if key is None or (isinstance(std, (int, float)) and std == 0):
        return jnp.zeros(shape, dtype)
    return jnp.asarray(std, dtype) * jax.random.normal(key, shape, dtype)


def measure_displacement(x1, key, cfg: SensorConfig = SensorConfig()):
    """Measured actuator displacement: quantize(x1 + noise, resolution).

    Args:
      x1: (..., 3) m (any shape), true displacement.
      key: jax PRNG key for the noise, or None (no noise).
      cfg: SensorConfig (displacement_noise_std, displacement_resolution).
    Returns: same shape and dtype as x1, m. Noise first, then quantisation (an ADC digitises the
    noisy analogue signal), so the output is always on the quantisation grid. Gradient: identity.
    """
    x1 = jnp.asarray(x1)
    if not jnp.issubdtype(x1.dtype, jnp.floating):
        x1 = x1.astype(jnp.result_type(float))
    noisy = x1 + _noise(key, x1.shape, x1.dtype, cfg.displacement_noise_std)
    return quantize(noisy, cfg.displacement_resolution)


def measure_attitude(q, key, cfg: SensorConfig = SensorConfig()):
    """Inclinometer reading of the attitude: noise (and optional quantisation) on roll and pitch.

    Args:
      q: (..., 3) rad, true (roll, pitch, yaw).
      key: jax PRNG key, or None (no noise).
      cfg: SensorConfig (inclinometer_noise_std, inclinometer_resolution).
    Returns: (..., 3) rad. An inclinometer senses gravity, so it cannot see yaw: component 2 is
    returned unchanged (the controller gets yaw from forward kinematics of the measured leg
    lengths, model.md 8). Gradient: identity.
    """
    q = jnp.asarray(q)
    if not jnp.issubdtype(q.dtype, jnp.floating):
        q = q.astype(jnp.result_type(float))
    # noise drawn for the full (..., 3) shape (same PRNG kernel as measure_displacement) and
    # applied to roll and pitch only
    rp = q[..., :2] + _noise(key, q.shape, q.dtype, cfg.inclinometer_noise_std)[..., :2]
    rp = quantize(rp, cfg.inclinometer_resolution)
    return jnp.concatenate([rp, q[..., 2:]], axis=-1)


# ---------------------------------------------------------------------------------------------
# filtered-derivative velocity estimator


class DerivativeFilterState(NamedTuple):
    """State of the filtered derivative: last measurement x_prev (..., 3) m and the current
    velocity estimate v (..., 3) m/s."""

    x_prev: jax.Array
    velocity: jax.Array


def derivative_filter_init(x0) -> DerivativeFilterState:
    """Initial state: x_prev = x0 (first measurement, (..., 3) m), velocity 0 (plant at rest)."""
    x0 = jnp.asarray(x0)
    if not jnp.issubdtype(x0.dtype, jnp.floating):
        x0 = x0.astype(jnp.result_type(float))
    return DerivativeFilterState(x0, jnp.zeros_like(x0))


def derivative_filter_step(state: DerivativeFilterState, x_measured, dt, cutoff_hz):
    """One step of the velocity estimator: a first-order low-pass on the backward difference.

    v_k = a v_{k-1} + (1 - a) (x_k - x_{k-1}) / dt,   a = exp(-2 pi f_c dt),

    i.e. the backward difference (1 - z^-1)/dt followed by the pole-matched (exact ZOH)
    discretisation of 1 / (tau s + 1), tau = 1 / (2 pi f_c). Unity DC gain: a ramp x = c t gives
    v -> c exactly (error c a^k after k steps). At the cutoff the gain relative to the true
    derivative is |H(e^{j w dt})| / w -> 1/sqrt(2) as dt -> 0 (0.7071 at f_c = 50 Hz,
    dt = 1 ms; :func:`derivative_filter_gain` gives the exact discrete value). Delay at low
    frequency: dt (a/(1-a) + 1/2), about tau (3.2 ms at 50 Hz, 1 kHz). ``cutoff_hz = inf``
    gives the raw backward difference (a = 0).

    Args: state; x_measured (..., 3) m; dt s (> 0); cutoff_hz Hz (> 0).
    Returns: (new state, velocity estimate (..., 3) m/s).
    """
    x = jnp.asarray(x_measured, state.x_prev.dtype)
    a = jnp.exp(-2 * jnp.pi * jnp.asarray(cutoff_hz, x.dtype) * jnp.asarray(dt, x.dtype))
    v = a * state.velocity + (1 - a) * (x - state.x_prev) / dt
    return DerivativeFilterState(x, v), v


def derivative_filter(xs, dt, cutoff_hz, x0=None):
    """Run the estimator over a sequence ``xs`` (N, ...) with ``lax.scan``; returns (N, ...) m/s.

    The state starts at ``derivative_filter_init(x0)``, x0 default xs[0] (so v_0 = 0).
    """
    xs = jnp.asarray(xs)
    state = derivative_filter_init(xs[0] if x0 is None else x0)

    def body(s, x):
        return derivative_filter_step(s, x, dt, cutoff_hz)

    return jax.lax.scan(body, state, xs)[1]


def derivative_filter_gain(frequency_hz, dt, cutoff_hz):
    """Exact steady-state gain of the estimator for x = sin(2 pi f t), relative to the true
    derivative amplitude 2 pi f:  |(1 - e^{-j th}) / dt * (1 - a) / (1 - a e^{-j th})| / (2 pi f),
    th = 2 pi f dt, a = exp(-2 pi f_c dt). Plain float math (concrete inputs)."""
    th = 2 * math.pi * frequency_hz * dt
    a = math.exp(-2 * math.pi * cutoff_hz * dt)
    diff = 2 * math.sin(th / 2) / dt
    lp = (1 - a) / math.sqrt(1 - 2 * a * math.cos(th) + a * a)
    return diff * lp / (2 * math.pi * frequency_hz)
