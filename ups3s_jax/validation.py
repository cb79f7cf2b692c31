"""Accuracy evidence: the fixed-step rollout against an adaptive stiff solver (scipy Radau).

The plant right-hand side is the same JAX function (jit-compiled, its Jacobian by ``jax.jacfwd``);
only the integrator differs. The valve input is a zero-order-hold sequence at the control rate, so
the stiff solver is restarted at every control sample (the input is discontinuous there).
scipy is needed only here (the ``test`` extra installs it).
"""

from __future__ import annotations

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np

from .integrate import integrate_fixed
from .params import Params
from .plant import PlantConfig, PlantState, finalize_state, plant_rhs

__all__ = ["open_loop_fixed_step", "open_loop_radau", "open_loop_test_input",
           "closed_loop_radau"]


def open_loop_test_input(t, u_equilibrium, amplitude=0.1):
    """A zero-mean valve input around the equilibrium spool (N,) -> (N, 3): three sines of
    0.7, 1.3 and 2.1 Hz (one per valve, phase-shifted), so the valves cross zero opening and
    the legs move a few millimetres without reaching a stroke end."""
    t = jnp.asarray(t)[:, None]
    freq = jnp.array([0.7, 1.3, 2.1])
    phase = jnp.array([0.0, 2.0, 4.0])
    return u_equilibrium + amplitude * jnp.sin(2 * jnp.pi * freq * t + phase)


def open_loop_fixed_step(p: Params, state0: PlantState, valve_inputs, dt=1e-3, substeps=4,
                         config: PlantConfig = PlantConfig(), rollout=None):
    """Fixed-step RK4 under a ZOH input sequence (N, 3); returns the states at the N+1 sample
    times as a PlantState of (N+1, 3) arrays.

    ``rollout``: a ``RolloutConfig``: integrate each tick exactly as the closed-loop rollout does
    (its solver, substeps and refinement; ``dt``, ``substeps`` and ``config`` are then taken from
    it) and return (states, per-tick scaled error estimates (N,))."""
    if rollout is not None:
        from .plant import state_arrays, state_components
        from .rollout import integrate_tick

        def tick_c(state_c, u):
            new, (err, _) = integrate_tick(p, state_c, u, None, rollout)
            return new, (new, err)

        _, (states_c, errs) = jax.lax.scan(tick_c, state_components(state0), valve_inputs)
        states = state_arrays(states_c)
        return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), state0, states), errs

    def tick(state, u):
        new = integrate_fixed(lambda s: plant_rhs(s, u, p, None, config), state, dt, substeps)
        new = finalize_state(new, u, p, config)
        return new, new

    _, states = jax.lax.scan(tick, state0, valve_inputs)
    return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), state0, states)


def open_loop_radau(p: Params, state0: PlantState, valve_inputs, dt=1e-3, rtol=1e-9,
                    atol_scale=1e-9, config: PlantConfig = PlantConfig()):
    """The same open-loop run with scipy's Radau (implicit, order 5, adaptive), restarted at
    every control sample. ``atol`` per state is ``atol_scale`` times the state's scale (rad,
    rad/s, Pa, spool units). Returns a PlantState of (N+1, 3) numpy arrays."""
    from scipy.integrate import solve_ivp

    if config.model != "full" or config.ideal_valve:
        raise ValueError("open_loop_radau integrates the full plant with the dynamic valve only")
    flat0, unravel = jax.flatten_util.ravel_pytree(state0)

    def f(y, u):
        return jax.flatten_util.ravel_pytree(plant_rhs(unravel(y), u, p, None, config))[0]

    f_jit = jax.jit(f)
    jac_jit = jax.jit(jax.jacfwd(f))
    scale = jax.flatten_util.ravel_pytree(PlantState(
        jnp.full(3, 1.0), jnp.full(3, 1.0), jnp.full(3, float(p.supply_pressure)),
        jnp.full(3, float(p.supply_pressure)), jnp.full(3, 1.0), jnp.full(3, 100.0)))[0]
    atol = np.asarray(scale) * atol_scale
    y = np.asarray(flat0, dtype=np.float64)
    out = [y]
    for u in np.asarray(valve_inputs, dtype=np.float64):
        uj = jnp.asarray(u)
        sol = solve_ivp(lambda _t, yy: np.asarray(f_jit(jnp.asarray(yy), uj)), (0.0, dt), y,
                        method="Radau", rtol=rtol, atol=atol,
                        jac=lambda _t, yy: np.asarray(jac_jit(jnp.asarray(yy), uj)))
        if not sol.success:
            raise RuntimeError(f"Radau failed after {len(out) - 1} samples: {sol.message}")
        y = sol.y[:, -1]
        out.append(y)
    return jax.vmap(unravel)(jnp.asarray(np.stack(out)))


def closed_loop_radau(p: Params, controller, gains, refs, state0: PlantState, dt=1e-3,
                      rtol=1e-9, atol_scale=1e-9, config: PlantConfig = PlantConfig()):
    """The closed loop with ideal sensors (exact measurements) and the plant integrated by scipy's
    Radau between control samples, restarted at each (the controller's zero-order hold makes the
    input discontinuous there): the stiff reference for ``run_closed_loop`` with
    ``SensorConfig.ideal()``. ``refs``: ReferenceSample of N samples (``rollout.reference_samples``).
    Returns (states, valve inputs): a PlantState of (N, 3) numpy arrays at the N control times (the
    state each tick's controller saw, as ``Trajectory`` records it) and (N, 3) inputs."""
    from scipy.integrate import solve_ivp

    from .control.base import Measurement
    from .kinematics import leg_geometry, min_leg_length

    if config.model != "full" or config.ideal_valve:
        raise ValueError("closed_loop_radau integrates the full plant with the dynamic valve only")
    flat0, unravel = jax.flatten_util.ravel_pytree(state0)

    def f(y, u):
        return jax.flatten_util.ravel_pytree(plant_rhs(unravel(y), u, p, None, config))[0]

    f_jit, jac_jit = jax.jit(f), jax.jit(jax.jacfwd(f))

    def measure(y, t):
        s = unravel(y)
        x1 = leg_geometry(s.q, p).length - min_leg_length(p)
        return Measurement(t, x1, s.q)

    ref_at = lambda k: jax.tree.map(lambda a: a[k], refs)  # noqa: E731
    init = jax.jit(lambda y, t, r: controller.init(measure(y, t), r, gains))
    step = jax.jit(lambda c, y, t, r: controller.step(c, measure(y, t), r, gains))
    scale = jax.flatten_util.ravel_pytree(PlantState(
        jnp.full(3, 1.0), jnp.full(3, 1.0), jnp.full(3, float(p.supply_pressure)),
        jnp.full(3, float(p.supply_pressure)), jnp.full(3, 1.0), jnp.full(3, 100.0)))[0]
    atol = np.asarray(scale) * atol_scale
    y = np.asarray(flat0, dtype=np.float64)
    n = refs.t.shape[0]
    ctrl = init(jnp.asarray(y), refs.t[0], ref_at(0))
    states, inputs = [], []
    for k in range(n):
        r = ref_at(k)
        ctrl, u = step(ctrl, jnp.asarray(y), refs.t[k], r)
        uj = jnp.asarray(u)
        states.append(y)
        inputs.append(np.asarray(u))
        sol = solve_ivp(lambda _t, yy: np.asarray(f_jit(jnp.asarray(yy), uj)), (0.0, dt), y,
                        method="Radau", rtol=rtol, atol=atol,
                        jac=lambda _t, yy: np.asarray(jac_jit(jnp.asarray(yy), uj)))
        if not sol.success:
            raise RuntimeError(f"Radau failed after {k} samples: {sol.message}")
        y = sol.y[:, -1]
    states = jax.vmap(unravel)(jnp.asarray(np.stack(states)))
    return jax.tree.map(np.asarray, states), np.stack(inputs)
