"""The closed-loop rollout engine: controller at 1 kHz, zero-order hold, plant integrated between
samples with fixed-step RK4, all inside one ``jax.lax.scan`` (compiled once per shape).

Per control tick k (t_k = k dt):
  1. the sensors read the plant state (explicit PRNG key per tick; the noise of all ticks is
     drawn up front in one vectorised call, ``sensor_noise``, with the same values),
  2. the controller maps (ctrl_state, measurement, reference sample k, gains) -> (ctrl_state, u_k),
  3. the plant is integrated over [t_k, t_k + dt] with u_k held, in ``substeps`` RK4 steps.
The trajectory records the state at t_k and the input u_k applied from t_k on.
Each tick is wrapped in ``jax.checkpoint`` with a policy that saves only the solver's named stage
states (``integrate.STAGE_STATE``), so a reverse-mode gradient stores per tick the carry and the
input of each right-hand-side evaluation (a constant number of values per tick) and recomputes
the sensors, the controller and each evaluation's residuals in the backward pass
(``loop_ticks``, ``integrate_tick``).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from . import sensors as sens
from .control.base import Controller, Measurement, ReferenceSample
from .integrate import STAGE_STATE, RK4Embedded, Solver
from .linalg import as_vec, stack_vec
from .params import Params
from .plant import (PlantConfig, PlantState, actuator_displacement_components,
                    finalize_state_components, friction_switch_error_components,
                    initial_state, plant_outputs,
                    plant_rhs_and_pressure_diagonal_components, plant_rhs_components,
                    state_arrays, state_components)
from .references import Reference, leg_reference

__all__ = ["RolloutConfig", "Trajectory", "reference_samples", "run_closed_loop", "run_from_rest",
           "loop_inputs", "loop_start", "loop_ticks", "loop_trajectory", "integrate_tick",
           "divergence", "sensor_noise", "UNRESOLVED_PRESSURE_PA", "RESOLVED_ERROR",
           "error_scale", "scaled_error", "accuracy_summary", "accuracy_line"]

# Min chamber pressure (Pa, absolute) of the first cavitation law's resolution rule (kept for
# old results; with the gas-law modulus of docs/model.md section 4 the chamber stays above the
# vapour pressure, and resolution is judged by the in-scan error estimate, ``RESOLVED_ERROR``).
UNRESOLVED_PRESSURE_PA = -1e4

# Largest scaled local error estimate (see :func:`scaled_error`) of a tick for which the rollout
# counts as resolved by its step (calibrated against 16x finer steps in docs/model.md section 6).
RESOLVED_ERROR = 1e-3


class RolloutConfig(NamedTuple):
    """Static settings of a rollout (hashable).

    dt: s, control period (1 kHz); substeps: RK4 steps per control period (plant step dt/substeps,
    see docs/model.md for the measured choice); plant: PlantConfig; checkpoint: in reverse
    mode store per tick only the carry and the solver's stage states and recompute the rest of
    the tick (``loop_ticks``; False stores every residual of the tick but those of the
    right-hand sides of the stage loop, which are rematerialised either way,
    ``integrate_tick``); unroll: scan unroll factor (ticks); substep_unroll: unroll factor
    of the substep loop (1: a loop over the RK4 steps; ``substeps``: fully inlined);
    stage_loop: the four RK4 stages as a loop over one copy of the plant right-hand side
    (identical arithmetic, about 4x smaller program and faster compile; see
    ``integrate.rk4_step_looped``; for the default solver one loop over all evaluations of the
    tick); False writes the stages out (with ``substep_unroll=substeps`` no loop at all): equal
    states to round-off, a faster forward and reverse-mode run (0.79-0.88x) for a 2.7x longer
    rollout compile and a ~8x longer gradient compile (docs/performance.md); solver: the scheme, a frozen ``integrate.Solver`` value
    (default ``RK4Embedded()``: RK4 with the in-scan local error estimate that sets
    ``Trajectory.resolved``; ``integrate.RK4()`` is the same states without the estimate;
    ``integrate.ETDRK4()`` integrates each chamber's pressure mode exponentially, an option
    measured in docs/model.md section 6, e.g. ``RolloutConfig(solver=ETDRK4(), substeps=1)``).
    error_tolerance: the largest scaled local error estimate of a resolved tick (default
    ``RESOLVED_ERROR``); refine_substeps (default 0: off, the rollout is flagged instead; see
    docs/model.md section 6 for why): a tick whose estimate exceeds the tolerance is
    integrated again with this many substeps (inside the scan; 0: off; only with a solver that
    estimates its error); the rollout stays flagged (``Trajectory.resolved`` False): the
    refinement makes it more accurate, it does not certify it. Under vmap the whole batch takes
    the refined branch at such a tick and each sample keeps its own result. A fixed finer step
    for checks: ``RolloutConfig(substeps=N, refine_substeps=0)``.
    switch_estimate (default True): the tick's estimate also bounds the error at a Coulomb
    friction reversal, which the solver's embedded estimate does not see
    (``plant.friction_switch_error_components``; docs/model.md section 6, "The estimate at
    friction reversals"); False: the embedded estimate alone (the diagnostic before
    2026-12-24; the states are the same either way unless refinement is on).
    """

    dt: float = 1e-3
    substeps: int = 2
    plant: PlantConfig = PlantConfig()
    checkpoint: bool = True
    unroll: int = 1
    substep_unroll: int = 1
    stage_loop: bool = True
    solver: Solver = RK4Embedded()
    refine_substeps: int = 0
    error_tolerance: float = RESOLVED_ERROR
    switch_estimate: bool = True


class Trajectory(NamedTuple):
    """A rollout, sampled at the control rate; N samples, (N, 3) per-axis / per-actuator arrays.

    t (N,) s; q, omega (N,3) rad, rad/s; q_ref, qdot_ref (N,3) rad, rad/s;
    leg_lengths, displacement, displacement_ref (N,3) m; velocity (N,3) m/s;
    pressure_a, pressure_b (N,3) Pa; spool_position (N,3); valve_input (N,3) (the controller's
    command as it left the controller; the valve saturates it to [-1, 1]); actuator_force (N,3) N;
    diverged () bool: a state became non-finite or left the physical envelope (|roll|, |pitch|
    > 1 rad, a pressure below -0.1 MPa absolute or above 3 Ps); first_bad_time () s, inf when
    not diverged.

    Accuracy diagnostic (computed inside the scan from the solver's local error estimate; NaN /
    True when the solver has none): local_error (N,) the largest scaled local error estimate of
    the tick's substeps (:func:`scaled_error`, dimensionless); resolved () bool, every tick's
    estimate at the rollout's own step <= ``RolloutConfig.error_tolerance`` (and not
    diverged): a rollout with refined ticks is not resolved (the refinement makes it more
    accurate, it does not certify it); worst_error_time () s, the tick with the largest
    estimate; refined_ticks () int, the ticks integrated again with
    ``RolloutConfig.refine_substeps`` because their first estimate exceeded the tolerance (their
    local_error is the refined one).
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
    local_error: jax.Array = None
    resolved: jax.Array = None
    worst_error_time: jax.Array = None
    refined_ticks: jax.Array = None


def error_scale(state_c: PlantState, p: Params) -> PlantState:
    """Per-component scale of the local error estimate, in the component form of the state:
    q 1 rad, omega 1 rad/s, pressures the supply pressure, spool 1, spool velocity 100 1/s (the
    scales of the stiff reference's absolute tolerance, ``validation.open_loop_radau``)."""
    one = lambda a: jnp.ones_like(a)  # noqa: E731
    ps = p.supply_pressure * jnp.ones_like(state_c.pressure_a)
    return PlantState(jax.tree.map(one, state_c.q), jax.tree.map(one, state_c.omega), ps, ps,
                      one(state_c.spool_position), 100.0 * one(state_c.spool_velocity))


def scaled_error(error, scale):
    """max over components of |error| / scale (a scalar; (B,) under vmap)."""
    parts = jax.tree.leaves(jax.tree.map(lambda e, s: jnp.max(jnp.abs(e) / s), error, scale))
    return jnp.max(jnp.stack(parts))


def accuracy_summary(traj: Trajectory, tolerance: float = RESOLVED_ERROR) -> dict:
    """Plain-Python summary of a trajectory's accuracy diagnostic (for ``simulate``'s summary,
    the sweeps and the tuner): {"resolved", "max_local_error", "worst_error_time",
    "unresolved_ticks", "tolerance", "refined_ticks"}; "resolved" is None when the solver gave
    no estimate."""
    import numpy as np

    if traj.local_error is None:
        return {"resolved": None, "max_local_error": None, "worst_error_time": None,
                "unresolved_ticks": None, "tolerance": tolerance, "refined_ticks": None}
    err = np.asarray(traj.local_error)
    if not np.any(np.isfinite(err)):
        return {"resolved": None, "max_local_error": None, "worst_error_time": None,
                "unresolved_ticks": None, "tolerance": tolerance, "refined_ticks": None}
    return {"resolved": bool(traj.resolved), "max_local_error": float(np.nanmax(err)),
            "worst_error_time": float(traj.worst_error_time),
            "unresolved_ticks": int(np.sum(err > tolerance)), "tolerance": tolerance,
            "refined_ticks": None if traj.refined_ticks is None else int(traj.refined_ticks)}


def accuracy_line(traj: Trajectory, tolerance: float = RESOLVED_ERROR) -> str:
    """One line for a summary: whether the step resolved the rollout, from its diagnostic."""
    s = accuracy_summary(traj, tolerance)
    if s["resolved"] is None:
        return "step: no accuracy estimate (solver without one)"
    if s["resolved"]:
        return (f"step: resolved (largest local error estimate {s['max_local_error']:.1e} <= "
                f"{s['tolerance']:.0e})")
    if s["refined_ticks"] and not s["unresolved_ticks"]:
        return (f"step: NOT RESOLVED - {s['refined_ticks']} tick(s) had a local error estimate "
                f"over {s['tolerance']:.0e} and were refined (refinement does not certify a "
                f"rollout); rerun with more --substeps")
    return (f"step: NOT RESOLVED - local error estimate {s['max_local_error']:.1e} > "
            f"{s['tolerance']:.0e} at t = {s['worst_error_time']:.3f} s "
            f"({s['unresolved_ticks']} tick(s) over); rerun with more --substeps")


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


# the plant right-hand side rematerialised in reverse mode (see integrate_tick); prevent_cse
# off: inside a loop there is nothing for XLA to merge, and the barrier it adds costs fusion
_plant_rhs_remat = jax.checkpoint(plant_rhs_components, static_argnums=(4,), prevent_cse=False)

# the per-tick checkpoint's policy (see loop_ticks)
_SAVE_STAGE_STATES = jax.checkpoint_policies.save_only_these_names(STAGE_STATE)


def integrate_tick(p: Params, state_c: PlantState, u_c, wrench_c, config: RolloutConfig):
    """The plant over one control period with the input ``u_c`` (..., 3) held: the solver's
    ``config.substeps`` steps and, where its scaled error estimate exceeds ``RESOLVED_ERROR``,
    the tick again with ``config.refine_substeps`` (see :class:`RolloutConfig`).

    ``state_c`` in component form (``plant.state_components``), ``wrench_c`` None or (force,
    torque) component tuples. Returns (new state_c, (tick_error, refined)): the scaled error
    estimate of the tick (NaN for a solver without one) and whether it was refined."""
    rhs = lambda s: plant_rhs_components(s, u_c, p, wrench_c, config.plant)  # noqa: E731
    if config.stage_loop and config.solver.evaluations_in_loop:
        # reverse mode: the tick stores only each evaluation's input state (the stage state,
        # which the per-tick checkpoint's policy saves, loop_ticks), and the pullback loop
        # recomputes that evaluation's residuals where it needs them, instead of stacking every
        # intermediate of every evaluation of the loop (~5x the forward's kernels): measured
        # with the former checkpoint on the integration alone, the gradient 11 % faster, its
        # compile 40 % shorter, the same memory (docs/performance.md). Also without the
        # per-tick checkpoint (checkpoint=False: 119 instead of 190 ms and 6 instead of 108 MiB
        # for 2 s). No effect on forward mode or without derivatives.
        rhs = lambda s: _plant_rhs_remat(s, u_c, p, wrench_c, config.plant)  # noqa: E731
    # the rates and the per-chamber pressure diagonal (the linear part of an exponential solver)
    linear = lambda s: plant_rhs_and_pressure_diagonal_components(  # noqa: E731
        s, u_c, p, wrench_c, config.plant)
    # the reduced model's pressures and the ideal valve's spool are algebraic (refreshed below);
    # their rates are zero, so they add nothing to the estimate
    scale = error_scale(state_c, jax.lax.stop_gradient(p))
    norm = lambda err: scaled_error(jax.lax.stop_gradient(err), scale)  # noqa: E731
    switch = None
    if config.switch_estimate:
        def switch(start, end, n):
            # only the angular velocity takes the friction's impulse error (scaled as omega's)
            start, end, pp = jax.lax.stop_gradient((start, end, p))
            dw = friction_switch_error_components(start, end, pp, config.dt, n)
            return jnp.max(jnp.stack([d / s for d, s in zip(dw, scale.omega)]), 0)
    new, tick_error, refined = config.solver.integrate_checked(
        rhs, state_c, config.dt, config.substeps, norm, config.refine_substeps,
        config.error_tolerance,
        config.substep_unroll, config.stage_loop, linear=linear, switch_error=switch)
    return finalize_state_components(new, u_c, p, config.plant), (tick_error, refined)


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

    The four steps (:func:`loop_inputs` -> :func:`loop_start` -> :func:`loop_ticks` ->
    :func:`loop_trajectory`) are public so that a caller can run the ticks in parts, carrying
    the state between them (``simulate(progress=...)`` does, for its progress bar).
    """
    inputs = loop_inputs(refs, key, sensor_config, state0.q.dtype, disturbance)
    carry = loop_start(p, controller, gains, state0, inputs, sensor_config)
    _, records = loop_ticks(p, controller, gains, carry, inputs, sensor_config, config)
    return loop_trajectory(p, refs, records, config)


def loop_inputs(refs: ReferenceSample, key, sensor_config: sens.SensorConfig, dtype,
                disturbance=None):
    """The per-tick inputs of the closed loop's scan, (N,)-leading: (refs, displacement noise,
    attitude noise, wrenches or None); see :func:`run_closed_loop`."""
    noise_d, noise_a = sensor_noise(key, refs.t.shape[0], sensor_config, dtype)
    wrenches = None if disturbance is None else (jnp.asarray(disturbance[0]),
                                                 jnp.asarray(disturbance[1]))
    return refs, noise_d, noise_a, wrenches


def _measure_components(p: Params, state_c: PlantState, t, nd, na, sensor_config) -> Measurement:
    x1 = actuator_displacement_components(state_c.q, p)
    return _measure(t, stack_vec(state_c.q), x1, nd, na, sensor_config)


def loop_start(p: Params, controller: Controller, gains: Any, state0: PlantState, inputs,
               sensor_config: sens.SensorConfig):
    """The scan's first carry: (plant state in component form, controller state initialised
    from the first tick's measurement and reference)."""
    refs, noise_d, noise_a, _ = inputs
    state0_c = state_components(state0)
    ref0 = jax.tree.map(lambda a: a[0], refs)
    measurement = _measure_components(p, state0_c, refs.t[0], noise_d[0], noise_a[0],
                                      sensor_config)
    return state0_c, controller.init(measurement, ref0, gains)


def loop_ticks(p: Params, controller: Controller, gains: Any, carry, inputs,
               sensor_config: sens.SensorConfig, config: RolloutConfig = RolloutConfig()):
    """The scan over the ticks of ``inputs`` (any number of them) from ``carry``: (final carry,
    records (plant states in component form, u, (local error, refined)) per tick)."""

    def tick(carry, inputs):
        state_c, ctrl = carry
        ref, nd, na, wrench = inputs
        measurement = _measure_components(p, state_c, ref.t, nd, na, sensor_config)
        ctrl, u = controller.step(ctrl, measurement, ref, gains)
        u = jnp.asarray(u)
        wrench_c = None if wrench is None else (as_vec(wrench[0]), as_vec(wrench[1]))
        new, tick_error = integrate_tick(p, state_c, u, wrench_c, config)
        return (new, ctrl), (state_c, u, tick_error)

    if config.checkpoint:
        # reverse mode stores, per tick, the carry and the stage states the solver names
        # (integrate.STAGE_STATE: the input of each right-hand-side evaluation of its stage
        # loop), and recomputes the rest in the backward pass: the sensors and the controller,
        # and each evaluation's residuals from its stored input (integrate_tick). Against the
        # former checkpoint on the plant's integration alone, which stored the controller's
        # residuals and recomputed the tick's stages: the gradient 0.76x, less memory
        # (docs/performance.md). A solver that names no stage state (stages written out,
        # ETDRK4) has the whole tick recomputed. No effect on forward mode or without
        # derivatives.
        tick = jax.checkpoint(tick, policy=_SAVE_STAGE_STATES)

    return jax.lax.scan(tick, carry, inputs, unroll=config.unroll)


def loop_trajectory(p: Params, refs: ReferenceSample, records,
                    config: RolloutConfig = RolloutConfig()) -> Trajectory:
    """The Trajectory from the per-tick ``records`` of :func:`loop_ticks` over all of ``refs``:
    the derived outputs, divergence and the accuracy diagnostic."""
    states_c, u, (local_error, refined) = records
    states = state_arrays(states_c)                       # fields (N, 3)
    out = plant_outputs(states, u, p, config.plant)
    diverged, first_bad = divergence(refs.t, states.q, out.pressure_a, out.pressure_b, p)
    estimate = jnp.where(jnp.isnan(local_error), -jnp.inf, local_error)
    worst = jnp.argmax(estimate)
    # a refined tick's first estimate exceeded the tolerance: the refinement improves the states
    # but does not certify the rollout (docs/model.md section 6: rollouts within the tolerance
    # after refinement were measured off by up to 8 % in mean z_c)
    resolved = (~diverged & jnp.all(~(local_error > config.error_tolerance))
                & ~jnp.any(refined))
    return Trajectory(refs.t, states.q, states.omega, refs.q, refs.qdot, out.leg_lengths,
                      out.displacement, refs.displacement, out.velocity, out.pressure_a,
                      out.pressure_b, states.spool_position, u, out.actuator_force, diverged,
                      first_bad, local_error, resolved, refs.t[worst], jnp.sum(refined))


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
