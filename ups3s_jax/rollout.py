"""The closed-loop rollout engine: controller at 1 kHz, zero-order hold, plant integrated between
samples with fixed-step RK4, all inside one ``jax.lax.scan`` (compiled once per shape).

Per control tick k (t_k = k dt):
  1. the sensors read the plant state (explicit PRNG key per tick; the noise of all ticks is
     drawn up front in one vectorised call, ``sensor_noise``, with the same values),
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
from .linalg import as_vec, stack_vec
from .params import Params
from .plant import (PlantConfig, PlantState, actuator_displacement_components,
                    finalize_state_components, initial_state, plant_outputs,
                    plant_rhs_components, state_arrays, state_components)
from .references import Reference, leg_reference

__all__ = ["RolloutConfig", "Trajectory", "reference_samples", "run_closed_loop", "run_from_rest",
           "divergence",
           "sensor_noise", "UNRESOLVED_PRESSURE_PA"]

# Min chamber pressure (Pa, absolute) below which a rollout is reported as possibly under-resolved
# by the fixed step: in benchmarks/results/step_convergence.md every sample that differed from 8
# substeps at the default step had gone below it, and none did at 8 substeps. A prompt to rerun
# finer, not a verdict: a chamber pulled for 0.2 s with its valve closed reaches -11 kPa exactly
# (tests/test_hydraulics.py). The sweeps and the tuner's held-out evaluation rerun such samples.
UNRESOLVED_PRESSURE_PA = -1e4


class RolloutConfig(NamedTuple):
    """Static settings of a rollout (hashable).

    dt: s, control period (1 kHz); substeps: RK4 steps per control period (plant step dt/substeps,
    see docs/model.md for the measured choice); plant: PlantConfig; checkpoint: rematerialise the
    substeps in reverse mode; unroll: scan unroll factor (ticks); substep_unroll: unroll factor
    of the substep loop (1: a loop over the RK4 steps; ``substeps``: fully inlined);
    stage_loop: the four RK4 stages as a loop over one copy of the plant right-hand side
    (identical arithmetic, about 4x smaller program and faster compile; see
    ``integrate.rk4_step_looped``).
    """

    dt: float = 1e-3
    substeps: int = 2
    plant: PlantConfig = PlantConfig()
    checkpoint: bool = True
    unroll: int = 1
    substep_unroll: int = 1
    stage_loop: bool = True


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


def sensor_noise(key, n: int, sensor_config: sens.SensorConfig, dtype):
    """The additive sensor noise of all N ticks, drawn up front in one vectorised call.

    Tick k uses key k of ``jax.random.split(key, n)``, split into a displacement and an
    attitude key, exactly as a per-tick draw would (the values are bitwise those of calling
    ``sensors.measure_displacement`` / ``measure_attitude`` with that key). The noise comes from
    the sensor functions themselves (with quantisation off), so it is added before quantisation as
    they do. Returns (displacement noise (N, 3) m, attitude noise (N, 3) rad, yaw entry 0).
    """
    keys = jax.random.split(key, n)
    zero = jnp.zeros(3, dtype)
    no_quantisation = sensor_config._replace(displacement_resolution=0.0,
                                             inclinometer_resolution=0.0)

    def one(tick_key):
        k_disp, k_att = jax.random.split(tick_key)
        return (sens.measure_displacement(zero, k_disp, no_quantisation),
                sens.measure_attitude(zero, k_att, no_quantisation))

    return jax.vmap(one)(keys)


def _measure(t, q, x1, noise_displacement, noise_attitude, sensor_config) -> Measurement:
    """Sensor readings from the true (q, x1) and this tick's pre-drawn noise (no key: the noise is
    already in the argument, the sensor functions only quantise)."""
    return Measurement(t, sens.measure_displacement(x1 + noise_displacement, None, sensor_config),
                       sens.measure_attitude(q + noise_attitude, None, sensor_config))


def run_closed_loop(p: Params, controller: Controller, gains: Any, refs: ReferenceSample,
            state0: PlantState, key, sensor_config: sens.SensorConfig,
            config: RolloutConfig = RolloutConfig(), disturbance=None) -> Trajectory:
    """Run one closed loop over the N samples of ``refs``.

    Args:
      p: true plant parameters (may differ from what the controller was built with).
      controller: a :class:`Controller`; gains: its gains pytree (differentiable leaves).
      refs: ReferenceSample with (N,)-leading arrays (see ``reference_samples``).
      state0: initial PlantState (e.g. ``plant.initial_state``).
      key: jax PRNG key for the sensor noise (split per tick, see ``sensor_noise``).
      sensor_config: sensors.SensorConfig (``SensorConfig.ideal()`` for none).
      config: static RolloutConfig.
      disturbance: optional (force (N,3) N, torque (N,3) N m) on the platform, held per tick.
    Returns: Trajectory.

    Inside the scan the plant state is carried in component form (``plant.state_components``:
    q and omega as three scalar arrays each, (B,) under vmap) and integrated by
    ``plant_rhs_components``; the controller sees ordinary (3,) arrays. The per-tick record is the state and the input; the
    derived outputs (leg lengths, x1, x2, forces, pressures) are computed after the scan for all
    samples at once (``plant_outputs`` on (N, 3) arrays: the same function, vectorised).
    """
    plant_config = config.plant
    n = refs.t.shape[0]
    dtype = state0.q.dtype
    noise_d, noise_a = sensor_noise(key, n, sensor_config, dtype)
    if disturbance is None:
        wrenches = None
    else:
        wrenches = (jnp.asarray(disturbance[0]), jnp.asarray(disturbance[1]))

    def measure(state_c: PlantState, t, nd, na) -> Measurement:
        x1 = actuator_displacement_components(state_c.q, p)
        return _measure(t, stack_vec(state_c.q), x1, nd, na, sensor_config)

    def advance(state_c: PlantState, u_c, wrench_c):
        rhs = lambda s: plant_rhs_components(s, u_c, p, wrench_c, plant_config)  # noqa: E731
        new = integrate_fixed(rhs, state_c, config.dt, config.substeps, config.substep_unroll,
                             config.stage_loop)
        return finalize_state_components(new, u_c, p, plant_config)

    if config.checkpoint:
        advance = jax.checkpoint(advance)

    state0_c = state_components(state0)
    ref0 = jax.tree.map(lambda a: a[0], refs)
    ctrl0 = controller.init(measure(state0_c, refs.t[0], noise_d[0], noise_a[0]), ref0, gains)

    def tick(carry, inputs):
        state_c, ctrl = carry
        ref, nd, na, wrench = inputs
        measurement = measure(state_c, ref.t, nd, na)
        ctrl, u = controller.step(ctrl, measurement, ref, gains)
        u = jnp.asarray(u)
        wrench_c = None if wrench is None else (as_vec(wrench[0]), as_vec(wrench[1]))
        new = advance(state_c, u, wrench_c)
        return (new, ctrl), (state_c, u)

    _, (states_c, u) = jax.lax.scan(tick, (state0_c, ctrl0), (refs, noise_d, noise_a, wrenches),
                                    unroll=config.unroll)
    states = state_arrays(states_c)                       # fields (N, 3)
    out = plant_outputs(states, u, p, plant_config)
    diverged, first_bad = divergence(refs.t, states.q, out.pressure_a, out.pressure_b, p)
    return Trajectory(refs.t, states.q, states.omega, refs.q, refs.qdot, out.leg_lengths,
                      out.displacement, refs.displacement, out.velocity, out.pressure_a,
                      out.pressure_b, states.spool_position, u, out.actuator_force, diverged,
                      first_bad)


def run_from_rest(p: Params, controller: Controller, gains: Any, refs: ReferenceSample, key,
                  sensor_config: sens.SensorConfig, config: RolloutConfig = RolloutConfig(),
                  disturbance=None) -> Trajectory:
    """:func:`run_closed_loop` with the plant starting at rest in static equilibrium at the
    reference's first attitude (``plant.initial_state(refs.q[0], p)``): the start every
    simulation, sweep sample, sensitivity and tuning rollout uses. Arguments as
    :func:`run_closed_loop`; pure, so jit / vmap / grad pass through both steps (the equilibrium
    has an implicit gradient)."""
    state0 = initial_state(refs.q[0], p, config.plant)
    return run_closed_loop(p, controller, gains, refs, state0, key, sensor_config, config,
                           disturbance)
