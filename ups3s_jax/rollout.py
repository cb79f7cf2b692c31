"""The closed-loop rollout engine: controller at 1 kHz, zero-order hold, plant integrated between
samples with fixed-step RK4, all inside one ``jax.lax.scan`` (compiled once per shape).

Per control tick k (t_k = k dt):
  1. the sensors read the plant state (explicit PRNG key per tick),
  2. the controller maps (ctrl_state, measurement, reference sample k, gains) -> (ctrl_state, u_k),
  3. the plant is integrated over [t_k, t_k + dt] with u_k held, in ``substeps`` RK4 steps.
The trajectory records the state at t_k and the input u_k applied from t_k on.
Step 3 is wrapped in ``jax.checkpoint``, so a reverse-mode gradient stores only the per-tick
carry and recomputes the substeps: memory grows with the horizon by the carry alone.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from . import sensors as sens
from .control.base import Controller, Measurement, ReferenceSample
from .integrate import integrate_fixed
from .params import Params
from .plant import PlantConfig, PlantState, finalize_state, plant_outputs, plant_rhs
from .references import Reference, leg_reference

__all__ = ["RolloutConfig", "Trajectory", "reference_samples", "run_closed_loop", "divergence"]


class RolloutConfig(NamedTuple):
    """Static settings of a rollout (hashable).

    dt: s, control period (1 kHz); substeps: RK4 steps per control period (plant step dt/substeps,
    see docs/model.md for the measured choice); plant: PlantConfig; checkpoint: rematerialise the
    substeps in reverse mode; unroll: scan unroll factor.
    """

    dt: float = 1e-3
    substeps: int = 2
    plant: PlantConfig = PlantConfig()
    checkpoint: bool = True
    unroll: int = 1


class Trajectory(NamedTuple):
    """A rollout, sampled at the control rate; N samples, (N, 3) per-axis / per-actuator arrays.

    t (N,) s; q, omega (N,3) rad, rad/s; q_ref, qdot_ref (N,3) rad, rad/s;
    leg_lengths, displacement, displacement_ref (N,3) m; velocity (N,3) m/s;
    pressure_a, pressure_b (N,3) Pa; spool_position (N,3); valve_input (N,3) (the controller's
    command as it left the controller; the valve saturates it to [-1, 1]); actuator_force (N,3) N;
    diverged () bool: a state became non-finite or left the physical envelope (|roll|, |pitch|
    > 1 rad, a pressure below -0.1 MPa absolute or above 3 Ps); first_bad_time () s, inf when
    not diverged.
    """

    t: jax.Array
    q: jax.Array
    omega: jax.Array
    q_ref: jax.Array
    qdot_ref: jax.Array
    leg_lengths: jax.Array
    displacement: jax.Array
    displacement_ref: jax.Array
    velocity: jax.Array
    pressure_a: jax.Array
    pressure_b: jax.Array
    spool_position: jax.Array
    valve_input: jax.Array
    actuator_force: jax.Array
    diverged: jax.Array
    first_bad_time: jax.Array


def reference_samples(reference: Reference, p: Params) -> ReferenceSample:
    """Attitude reference (N samples) -> ReferenceSample arrays with the leg-space reference
    r = l(q_ref) - L_min and rdot = J W qdot_ref, shapes (N,) and (N, 3)."""
    r, rdot = leg_reference(reference, p)
    return ReferenceSample(reference.t, reference.q, reference.qdot, r, rdot)


def divergence(t, q, pressure_a, pressure_b, p: Params):
    """(diverged, first_bad_time) of a sampled trajectory; see :class:`Trajectory`."""
    finite = (jnp.all(jnp.isfinite(q), -1) & jnp.all(jnp.isfinite(pressure_a), -1)
              & jnp.all(jnp.isfinite(pressure_b), -1))
    inside = (jnp.all(jnp.abs(q[:, :2]) < 1.0, -1)
              & jnp.all((pressure_a > -1e5) & (pressure_a < 3 * p.supply_pressure), -1)
              & jnp.all((pressure_b > -1e5) & (pressure_b < 3 * p.supply_pressure), -1))
    bad = ~(finite & inside)
    diverged = jnp.any(bad)
    first = jnp.where(diverged, t[jnp.argmax(bad)], jnp.inf)
    return diverged, first


def run_closed_loop(p: Params, controller: Controller, gains: Any, refs: ReferenceSample,
            state0: PlantState, key, sensor_config: sens.SensorConfig,
            config: RolloutConfig = RolloutConfig(), disturbance=None) -> Trajectory:
    """Run one closed loop over the N samples of ``refs``.

    Args:
      p: true plant parameters (may differ from what the controller was built with).
      controller: a :class:`Controller`; gains: its gains pytree (differentiable leaves).
      refs: ReferenceSample with (N,)-leading arrays (see ``reference_samples``).
      state0: initial PlantState (e.g. ``plant.initial_state``).
      key: jax PRNG key for the sensor noise (split per tick).
      sensor_config: sensors.SensorConfig (``SensorConfig.ideal()`` for none).
      config: static RolloutConfig.
      disturbance: optional (force (N,3) N, torque (N,3) N m) on the platform, held per tick.
    Returns: Trajectory.
    """
    plant_config = config.plant
    n = refs.t.shape[0]
    dtype = state0.q.dtype
    if disturbance is None:
        zeros = jnp.zeros((n, 3), dtype)
        disturbance = (zeros, zeros)

    def measure(state: PlantState, t, tick_key) -> Measurement:
        k_disp, k_att = jax.random.split(tick_key)
        x1 = plant_outputs(state, state.spool_position, p, plant_config).displacement
        return Measurement(t, sens.measure_displacement(x1, k_disp, sensor_config),
                           sens.measure_attitude(state.q, k_att, sensor_config))

    def advance(state: PlantState, u, wrench):
        rhs = lambda s: plant_rhs(s, u, p, wrench, plant_config)  # noqa: E731
        new = integrate_fixed(rhs, state, config.dt, config.substeps)
        return finalize_state(new, u, p, plant_config)

    if config.checkpoint:
        advance = jax.checkpoint(advance)

    keys = jax.random.split(key, n)
    ref0 = jax.tree.map(lambda a: a[0], refs)
    ctrl0 = controller.init(measure(state0, refs.t[0], keys[0]), ref0, gains)

    def tick(carry, inputs):
        state, ctrl = carry
        ref, tick_key, force, torque = inputs
        measurement = measure(state, ref.t, tick_key)
        ctrl, u = controller.step(ctrl, measurement, ref, gains)
        out = plant_outputs(state, u, p, plant_config)
        record = (state.q, state.omega, out, state.spool_position, u)
        return (advance(state, u, (force, torque)), ctrl), record

    _, (q, omega, out, spool, u) = jax.lax.scan(
        tick, (state0, ctrl0), (refs, keys, disturbance[0], disturbance[1]), unroll=config.unroll)
    diverged, first_bad = divergence(refs.t, q, out.pressure_a, out.pressure_b, p)
    return Trajectory(refs.t, q, omega, refs.q, refs.qdot, out.leg_lengths, out.displacement,
                      refs.displacement, out.velocity, out.pressure_a, out.pressure_b, spool, u,
                      out.actuator_force, diverged, first_bad)
