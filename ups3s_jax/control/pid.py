"""Per-actuator PID on the displacement x1: the paper's "well-tuned PID" baseline
(docs/model.md, controllers).

u_raw = Kp e + z + Kd edot,   e = r - x1_measured,   edot = rdot - v_est
u     = clip(u_raw, -1, 1)                     (the valve's input range, S_m = 1)
z'    = Ki e + (u - u_raw) / T_t               (integral with back-calculation anti-windup)

v_est is the filtered derivative of the measured displacement (``sensors.derivative_filter_step``).
The integral state z is kept in valve-input units, so back-calculation needs no gain division.
How the hand-set gains were found: docs/tuning.md ("Hand-set gains").
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp

from .. import sensors
from .base import Controller, gain_info, Measurement, ReferenceSample

__all__ = ["PIDGains", "PIDState", "PID", "HAND_SET_GAINS"]


class PIDGains(NamedTuple):
    """kp 1/m, ki 1/(m s), kd s/m: valve input per metre of displacement error (and its integral
    and rate). Scalars apply to all three actuators; (3,) arrays set each."""

    kp: jax.Array
    ki: jax.Array
    kd: jax.Array

    fields_info = {
        "kp": gain_info("1/m", low=0.0, description="proportional gain (valve input per m)"),
        "ki": gain_info("1/(m s)", low=0.0, description="integral gain"),
        "kd": gain_info("s/m", low=0.0, description="derivative gain (filtered x1 rate)"),
    }


class PIDState(NamedTuple):
    integral: jax.Array        # (3,) z, valve-input units
    derivative: object         # derivative-filter state of the measured displacement


HAND_SET_GAINS = PIDGains(kp=30.0, ki=400.0, kd=0.0)


@dataclasses.dataclass(frozen=True)
class PID(Controller):
    """The PID controller for control period ``dt`` s.

    velocity_cutoff_hz: cut-off of the filtered derivative of x1;
    antiwindup_time: T_t, s, time constant of the back-calculation.
    """

    dt: float = 1e-3
    velocity_cutoff_hz: float = 50.0
    antiwindup_time: float = 0.05

    family: ClassVar[str] = "pid"
    gains_type: ClassVar[type] = PIDGains

    def default_gains(self) -> PIDGains:
        return HAND_SET_GAINS

    def init(self, measurement: Measurement, ref: ReferenceSample, g: PIDGains) -> PIDState:
        x = measurement.displacement
        return PIDState(jnp.zeros_like(x), sensors.derivative_filter_init(x))

    def step(self, state: PIDState, measurement: Measurement, ref: ReferenceSample,
             g: PIDGains):
        deriv, velocity = sensors.derivative_filter_step(state.derivative,
                                                         measurement.displacement, self.dt,
                                                         self.velocity_cutoff_hz)
        error = ref.displacement - measurement.displacement
        u_raw = g.kp * error + state.integral + g.kd * (ref.velocity - velocity)
        u = jnp.clip(u_raw, -1.0, 1.0)
        integral = state.integral + self.dt * (g.ki * error + (u - u_raw) / self.antiwindup_time)
        return PIDState(integral, deriv), u
