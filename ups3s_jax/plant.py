"""The plant: three valve-controlled asymmetric cylinders on the 3UPS/S mechanism (model.md 3-5).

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
import numpy as np

from . import hydraulics as hyd
from .dynamics import (forward_dynamics_components, inverse_dynamics, mass_matrix_components,
                       mechanism_terms, solve_spd_components)
from .kinematics import attitude_rate_components, leg_geometry_components, min_leg_length
from .linalg import as_vec, broadcast_last, materialize, stack_vec, vdot
from .params import Params, piston_areas

__all__ = ["PlantState", "PlantConfig", "PlantOutputs", "plant_rhs", "plant_outputs",
           "initial_state", "finalize_state", "MODELS", "state_components", "state_arrays",
           "plant_rhs_components", "plant_rhs_and_pressure_diagonal_components",
           "finalize_state_components", "plant_outputs_components",
           "actuator_displacement_components", "friction_switch_error_components",
           "static_force_range", "check_equilibrium"]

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


# ---------------------------------------------------------------------------------------------
# component forms: a PlantState whose q and omega are tuples of three arrays (components) and
# whose per-actuator fields stay (..., 3 legs) arrays, so that the arithmetic is elementwise on
# arrays of the caller's shape (() / (3,) for one state, (B,) / (B, 3) under vmap; see ``linalg``
# and ``dynamics``). The rollout integrates in this form; the public array functions below convert
# at their boundary.


def state_components(state: PlantState) -> PlantState:
    """PlantState of (..., 3) arrays -> q and omega as component tuples."""
    return state._replace(q=as_vec(state.q), omega=as_vec(state.omega))


def state_arrays(state: PlantState) -> PlantState:
    """Inverse of :func:`state_components`."""
    return state._replace(q=stack_vec(state.q), omega=stack_vec(state.omega))


def _spool_c(state: PlantState, valve_input, config: PlantConfig):
    if config.ideal_valve:
        return hyd.saturate_valve_input(valve_input)
    return state.spool_position


def _pressures_c(state: PlantState, velocity, spool, p: Params, config: PlantConfig):
    if config.model == "reduced":
        return hyd.quasi_static_pressures(velocity, spool, p)
    return state.pressure_a, state.pressure_b


def _leg_rates(terms, omega):
    """x2 = J omega per leg, (..., 3 legs)."""
    return vdot(terms.jacobian, tuple(broadcast_last(w) for w in omega))


def plant_rhs_components(state: PlantState, valve_input, p: Params, disturbance=None,
                         config: PlantConfig = PlantConfig()) -> PlantState:
    """:func:`plant_rhs` on components: ``state`` from :func:`state_components`,
    ``valve_input`` (..., 3), ``disturbance`` None or (force, torque) as component tuples.
    Returns the rates in the same form."""
    terms = mechanism_terms(state.q, p)
    displacement = terms.geometry.length - min_leg_length(p)
    velocity = _leg_rates(terms, state.omega)
    spool = _spool_c(state, valve_input, config)
    pressure_a, pressure_b = _pressures_c(state, velocity, spool, p, config)
    force = hyd.actuator_force(displacement, velocity, pressure_a, pressure_b, p)
    omegadot = forward_dynamics_components(terms, state.omega, force, p, disturbance)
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
    # stored once each: without this boundary XLA fuses (and duplicates) the whole right-hand
    # side into every consumer of every rate, across the RK4 stages (see linalg.materialize)
    qdot = attitude_rate_components(state.q, state.omega)
    per_sample = materialize(qdot + omegadot, state.q[0])
    dpa, dpb, dspool_rate = materialize((dpa, dpb, dspool_rate), state.q[0])
    return PlantState(per_sample[:3], per_sample[3:], dpa, dpb, dspool, dspool_rate)


def plant_rhs_and_pressure_diagonal_components(state: PlantState, valve_input, p: Params,
                                                disturbance=None,
                                                config: PlantConfig = PlantConfig()):
    """(rates, D): :func:`plant_rhs_components` and the diagonal of its Jacobian in the chamber
    pressures, d(dP_A/dt)/dP_A and d(dP_B/dt)/dP_B per leg (1/s; plus the leakage coupling
    d(dP_A/dt)/dP_B, which is zero by default: one forward-mode derivative in the direction of
    all six pressures at once, and a chamber's rate depends on the other pressures only through
    the leakage). D is a PlantState whose other fields are the Python float 0.0: the linear part
    of ``integrate.ETDRK4`` (docs/model.md section 6)."""
    def of_pressures(pa, pb):
        return plant_rhs_components(state._replace(pressure_a=pa, pressure_b=pb), valve_input,
                                    p, disturbance, config)

    pa, pb = state.pressure_a, state.pressure_b
    rates, tangent = jax.jvp(of_pressures, (pa, pb), (jnp.ones_like(pa), jnp.ones_like(pb)))
    zero = jax.tree.map(lambda _: 0.0, state)
    return rates, zero._replace(pressure_a=tangent.pressure_a, pressure_b=tangent.pressure_b)


def friction_switch_error_components(start: PlantState, end: PlantState, p: Params, interval,
                                     substeps: int):
    """Estimate of the error in omega (rad/s, components, >= 0) that RK4 with ``substeps`` steps
    over ``interval`` s from ``start`` to ``end`` (component form) makes at a Coulomb friction
    reversal, which its embedded estimate does not see (docs/model.md section 6, "The estimate at
    friction reversals"): each leg's impulse error bound ``hyd.coulomb_quadrature_error`` from its
    velocities x2 = J omega at the two ends, mapped to omega by |H^-1 J^T| (H, J at the start; the
    absolute values, because the bound has no sign). Not differentiable: call it on
    stop_gradient states."""
    # both ends in one evaluation of the mechanism terms (a leading axis of 2: one kernel per
    # operation instead of two at B = 1)
    both = lambda a, b: tuple(jnp.stack([x, y]) for x, y in zip(a, b))  # noqa: E731
    terms = mechanism_terms(both(start.q, end.q), p)
    v = _leg_rates(terms, both(start.omega, end.omega))
    impulse = hyd.coulomb_quadrature_error(v[0], v[1], p, interval, substeps)
    terms0 = jax.tree.map(lambda x: x[0], terms)
    # column j of H^-1 J^T: omega's response to a unit impulse along leg j (jacobian[r][..., j]
    # is J[j, r]); H's entries per sample, broadcast over the legs
    h = tuple(tuple(broadcast_last(x) for x in row) for row in mass_matrix_components(terms0, p))
    cols = solve_spd_components(h, terms0.jacobian)
    return tuple(jnp.sum(jnp.abs(c) * impulse, -1) for c in cols)


def finalize_state_components(state: PlantState, valve_input, p: Params,
                              config: PlantConfig = PlantConfig()) -> PlantState:
    """:func:`finalize_state` on components."""
    if config.ideal_valve:
        spool = hyd.saturate_valve_input(valve_input)
        state = state._replace(spool_position=spool, spool_velocity=jnp.zeros_like(spool))
    if config.model == "reduced":
        velocity = _leg_rates(mechanism_terms(state.q, p), state.omega)
        pa, pb = hyd.quasi_static_pressures(velocity, state.spool_position, p)
        state = state._replace(pressure_a=pa, pressure_b=pb)
    return state


def plant_outputs_components(state: PlantState, valve_input, p: Params,
                             config: PlantConfig = PlantConfig()) -> PlantOutputs:
    """:func:`plant_outputs` on components (q, omega component tuples; per-leg arrays)."""
    terms = mechanism_terms(state.q, p)
    lengths = terms.geometry.length
    displacement = lengths - min_leg_length(p)
    velocity = _leg_rates(terms, state.omega)
    spool = _spool_c(state, valve_input, config)
    pressure_a, pressure_b = _pressures_c(state, velocity, spool, p, config)
    force = hyd.actuator_force(displacement, velocity, pressure_a, pressure_b, p)
    return PlantOutputs(lengths, displacement, velocity, force, pressure_a, pressure_b)


def actuator_displacement_components(q, p: Params):
    """x1 = l(q) - L_min, (..., 3 legs), from q as components."""
    return leg_geometry_components(q, p).length - min_leg_length(p)


# ---------------------------------------------------------------------------------------------
# public array forms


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
    wrench = None if disturbance is None else (as_vec(disturbance[0]), as_vec(disturbance[1]))
    rates = plant_rhs_components(state_components(state), jnp.asarray(valve_input), p, wrench,
                                 config)
    return state_arrays(rates)


def finalize_state(state: PlantState, valve_input, p: Params,
                   config: PlantConfig = PlantConfig()) -> PlantState:
    """Refresh the algebraic fields after a step: the quasi-static pressures of the reduced model
    and the spool of the ideal valve. Identity for the full model with a dynamic valve."""
    if not config.ideal_valve and config.model != "reduced":
        return state
    return state_arrays(finalize_state_components(state_components(state),
                                                  jnp.asarray(valve_input), p, config))


def plant_outputs(state: PlantState, valve_input, p: Params,
                  config: PlantConfig = PlantConfig()) -> PlantOutputs:
    """Leg lengths, x1, x2, actuator forces and pressures of a state (for trajectories).
    The state may carry leading sample axes ((..., 3) fields, e.g. a whole trajectory)."""
    return plant_outputs_components(state_components(state), jnp.asarray(valve_input), p, config)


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


def static_force_range(p: Params):
    """(lowest, highest) force (N) an actuator can hold at rest: A1 P0 - A2 Ps (pulling, chamber A
    at tank and B at supply pressure) .. A1 Ps - A2 P0 (pushing); -7.6 kN .. 12.6 kN with the
    defaults. Outside it there is no hold-still operating point (docs/model.md, section 5)."""
    a1, a2 = piston_areas(p)
    return a1 * p.tank_pressure - a2 * p.supply_pressure, a1 * p.supply_pressure - a2 * p.tank_pressure


def check_equilibrium(q0, p: Params, what: str = "start") -> None:
    """Raise ``ValueError`` if the plant cannot rest at attitude q0 (3,) rad (concrete values):
    the leg forces that hold it against gravity and the constant external load of ``p``
    (``inverse_dynamics(q0, 0, 0, p)``) must lie strictly inside :func:`static_force_range`.
    Otherwise :func:`initial_state` has no solution (its pressures would be NaN and the rollout
    would report "diverged at t = 0"); the message names the legs, the forces and the range."""
    q0 = jnp.asarray(q0)
    zero = jnp.zeros_like(q0)
    force = np.asarray(inverse_dynamics(q0, zero, zero, p), np.float64)
    lo, hi = (float(x) for x in static_force_range(p))
    bad = ~((force > lo) & (force < hi))
    if np.any(bad):
        legs = ", ".join(f"leg {i + 1} {force[i]:.4g} N" for i in np.flatnonzero(bad))
        raise ValueError(
            f"no static equilibrium within the actuators' force at the {what} attitude q = "
            f"{np.array2string(np.asarray(q0), precision=4)} rad: holding it against gravity "
            f"and the external load (external_force = "
            f"{np.array2string(np.asarray(p.external_force), precision=4)} N, external_torque = "
            f"{np.array2string(np.asarray(p.external_torque), precision=4)} N m) needs {legs}, but "
            f"an actuator can hold only {lo:.0f} .. {hi:.0f} N at rest (A1 P0 - A2 Ps .. "
            "A1 Ps - A2 P0). Reduce the load or raise supply_pressure / bore_diameter")
