"""The plant: three valve-controlled asymmetric cylinders on the 3UPS/S mechanism (SPEC 2-3).

State (a pytree, :class:`PlantState`), per actuator quantities have shape (3,):
  q (3,) rad attitude, omega (3,) rad/s angular velocity in {N},
  pressure_a / pressure_b (3,) Pa absolute chamber pressures (cap side A, rod side B),
  spool_position (3,) and spool_velocity (3,) 1/s, valve spool in valve-input units (S_m = 1).

Two plant models, selected by name in :class:`PlantConfig`:
  "full"     the pressures are states (Eq. 13 with the regularised valve of ``hydraulics``);
  "reduced"  the singular-perturbation model (Eq. 16-18): the pressures are algebraic, the
             quasi-static values at which the valve flows balance the piston flows. The pressure
             fields of the state then hold those values (refreshed after every step) and their
             rates are zero.
The valve is either second-order (60 Hz, damping 0.7) or ideal (x_v = saturated u).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import hydraulics as hyd
from .dynamics import bias_forces, body_jacobians, generalized_active_force, inverse_dynamics, \
    mass_matrix
from .kinematics import attitude_rate, min_leg_length
from .linalg import matvec, solve3, vecmat
from .params import Params

__all__ = ["PlantState", "PlantConfig", "PlantOutputs", "plant_rhs", "plant_outputs",
           "initial_state", "finalize_state", "MODELS"]

MODELS = ("full", "reduced")


class PlantState(NamedTuple):
    """Plant state; every field (3,). See the module docstring for units."""

    q: jax.Array
    omega: jax.Array
    pressure_a: jax.Array
    pressure_b: jax.Array
    spool_position: jax.Array
    spool_velocity: jax.Array


class PlantConfig(NamedTuple):
    """Static choices of the plant model (hashable; not differentiated).

    model: "full" (pressure states) or "reduced" (Eq. 16-18).
    ideal_valve: True -> spool follows the saturated input instantly.
    """

    model: str = "full"
    ideal_valve: bool = False

    def check(self) -> "PlantConfig":
        if self.model not in MODELS:
            raise ValueError(f"PlantConfig.model = {self.model!r} is not allowed: must be one of "
                             f"{MODELS}")
        return self


class PlantOutputs(NamedTuple):
    """Quantities derived from a state, (3,) each: leg lengths (m), actuator displacement x1 (m),
    velocity x2 (m/s), actuator force Q (N, positive extends), chamber pressures (Pa)."""

    leg_lengths: jax.Array
    displacement: jax.Array
    velocity: jax.Array
    actuator_force: jax.Array
    pressure_a: jax.Array
    pressure_b: jax.Array


def _spool(state: PlantState, valve_input, config: PlantConfig):
    if config.ideal_valve:
        return hyd.saturate_valve_input(valve_input)
    return state.spool_position


def _pressures(state: PlantState, velocity, spool, p: Params, config: PlantConfig):
    if config.model == "reduced":
        return hyd.quasi_static_pressures(velocity, spool, p)
    return state.pressure_a, state.pressure_b


def plant_rhs(state: PlantState, valve_input, p: Params, disturbance=None,
              config: PlantConfig = PlantConfig()) -> PlantState:
    """Time derivative of the plant state, f(state, u, params, disturbance).

    Args:
      state: PlantState.
      valve_input: (3,) valve commands u (saturated to [-1, 1] by the valve).
      p: plant parameters (the true plant of a sweep sample).
      disturbance: optional wrench on the platform, (force (3,) N, torque (3,) N m) in {N}.
      config: static PlantConfig.
    Returns: a PlantState of rates (rad/s, rad/s^2, Pa/s, 1/s, 1/s^2).
    """
    bodies = body_jacobians(state.q, p)
    displacement = bodies.geometry.length - min_leg_length(p)
    velocity = matvec(bodies.leg_jacobian, state.omega)
    spool = _spool(state, valve_input, config)
    pressure_a, pressure_b = _pressures(state, velocity, spool, p, config)
    force = hyd.actuator_force(displacement, velocity, pressure_a, pressure_b, p)
    rhs = (vecmat(force, bodies.leg_jacobian) + generalized_active_force(state.q, p, disturbance, bodies)
           - bias_forces(state.q, state.omega, p, bodies))
    omegadot = solve3(mass_matrix(state.q, p, bodies), rhs)
    if config.model == "reduced":
        dpa = dpb = jnp.zeros_like(pressure_a)
    else:
        dpa, dpb = hyd.pressure_rates(displacement, velocity, pressure_a, pressure_b, spool, p)
    if config.ideal_valve:
        dspool = dspool_rate = jnp.zeros_like(spool)
    else:
        dspool = state.spool_velocity
        dspool_rate = hyd.spool_acceleration(state.spool_position, state.spool_velocity,
                                             valve_input, p)
    return PlantState(attitude_rate(state.q, state.omega), omegadot, dpa, dpb, dspool,
                      dspool_rate)


def finalize_state(state: PlantState, valve_input, p: Params,
                   config: PlantConfig = PlantConfig()) -> PlantState:
    """Refresh the algebraic fields after a step: the quasi-static pressures of the reduced model
    and the spool of the ideal valve. Identity for the full model with a dynamic valve."""
    if config.ideal_valve:
        spool = hyd.saturate_valve_input(valve_input)
        state = state._replace(spool_position=spool, spool_velocity=jnp.zeros_like(spool))
    if config.model == "reduced":
        velocity = matvec(body_jacobians(state.q, p).leg_jacobian, state.omega)
        pa, pb = hyd.quasi_static_pressures(velocity, state.spool_position, p)
        state = state._replace(pressure_a=pa, pressure_b=pb)
    return state


def plant_outputs(state: PlantState, valve_input, p: Params,
                  config: PlantConfig = PlantConfig()) -> PlantOutputs:
    """Leg lengths, x1, x2, actuator forces and pressures of a state (for trajectories)."""
    bodies = body_jacobians(state.q, p)
    lengths = bodies.geometry.length
    displacement = lengths - min_leg_length(p)
    velocity = matvec(bodies.leg_jacobian, state.omega)
    spool = _spool(state, valve_input, config)
    pressure_a, pressure_b = _pressures(state, velocity, spool, p, config)
    force = hyd.actuator_force(displacement, velocity, pressure_a, pressure_b, p)
    return PlantOutputs(lengths, displacement, velocity, force, pressure_a, pressure_b)


def initial_state(q0, p: Params, config: PlantConfig = PlantConfig()) -> PlantState:
    """The plant at rest at attitude q0 (3,) rad, in static equilibrium against gravity.

    The actuator forces that hold the mechanism still, Q0 = inverse_dynamics(q0, 0, 0), are
    produced by chamber pressures and a spool offset solved from the valve's flow balance
    (``hydraulics.equilibrium_pressures_and_spool``): zero net flow into both chambers and
    A1 P_A - A2 P_B = Q0. The valve input that keeps this state at rest is ``state.spool_position``.
    """
    q0 = jnp.asarray(q0)
    zero = jnp.zeros_like(q0)
    static_force = inverse_dynamics(q0, zero, zero, p)
    spool, pressure_a, pressure_b = hyd.equilibrium_pressures_and_spool(static_force, p)
    state = PlantState(q0, zero, pressure_a, pressure_b, spool, jnp.zeros_like(spool))
    return finalize_state(state, spool, p, config)
