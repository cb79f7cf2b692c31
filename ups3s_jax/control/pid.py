"""Per-actuator PID on the displacement x1: the paper's "well-tuned PID" baseline (SPEC 4).

u_raw = Kp e + z + Kd edot,   e = r - x1_measured,   edot = rdot - v_est
u     = clip(u_raw, -1, 1)                     (the valve's input range, S_m = 1)
z'    = Ki e + (u - u_raw) / T_t               (integral with back-calculation anti-windup)

v_est is the filtered derivative of the measured displacement (``sensors.derivative_filter_step``).
The integral state z is kept in valve-input units, so back-calculation needs no gain division.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .. import sensors
from .base import Controller, Measurement, ReferenceSample

__all__ = ["PIDGains", "PIDState", "make_pid"]


class PIDGains(NamedTuple):
    """kp 1/m, ki 1/(m s), kd s/m: valve input per metre of displacement error (and its integral
    and rate). Scalars apply to all three actuators; (3,) arrays set each."""

    kp: jax.Array
    ki: jax.Array
    kd: jax.Array


class PIDState(NamedTuple):
    integral: jax.Array        # (3,) z, valve-input units
    derivative: object         # derivative-filter state of the measured displacement


# Hand-set by a scan of 6 s paper-motion runs on the nominal plant (prototype sensors): kp = 60
# and above drive the soft yaw mode into a ~10 Hz limit cycle with ~10 kN leg forces (SPEC 5);
# kp = 30 keeps yaw quiet (peak leg force < 0.5 kN) and ki = 400 removes most of the lag
# (mean z_c 1.2e-3 rad after 1 s, peak 2.1e-3 rad). kd > 0 only fed sensor noise to the valve.
HAND_SET_GAINS = PIDGains(kp=30.0, ki=400.0, kd=0.0)


def make_pid(dt: float = 1e-3, velocity_cutoff_hz: float = 50.0,
             antiwindup_time: float = 0.05, gains: PIDGains | None = None) -> Controller:
    """Build the PID controller for control period ``dt`` s.

    Args:
      velocity_cutoff_hz: cut-off of the filtered derivative of x1.
      antiwindup_time: T_t, s, time constant of the back-calculation.
      gains: default gains returned by ``default_gains()`` (hand-set values if None).
    """
    hand_set = gains if gains is not None else HAND_SET_GAINS

    def init(measurement: Measurement, ref: ReferenceSample, g: PIDGains):
        x = measurement.displacement
        return PIDState(jnp.zeros_like(x), sensors.derivative_filter_init(x))

    def step(state: PIDState, measurement: Measurement, ref: ReferenceSample, g: PIDGains):
        deriv, velocity = sensors.derivative_filter_step(state.derivative,
                                                         measurement.displacement, dt,
                                                         velocity_cutoff_hz)
        error = ref.displacement - measurement.displacement
        u_raw = g.kp * error + state.integral + g.kd * (ref.velocity - velocity)
        u = jnp.clip(u_raw, -1.0, 1.0)
        integral = state.integral + dt * (g.ki * error + (u - u_raw) / antiwindup_time)
        return PIDState(integral, deriv), u

    return Controller("pid", init, step, lambda: hand_set)
