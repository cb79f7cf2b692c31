"""``simulate``: the convenience entry for one closed-loop rollout (SPEC 6).

It builds the reference (the paper's motion by default), rejects a reference that leaves the
stroke before simulating, starts the plant at rest in static equilibrium at the reference's first
attitude, and runs the compiled rollout.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .control import Controller, get_controller, validate_gains
from .params import Params, validate_params
from .references import Reference, check_reference, paper_motion
from .rollout import RolloutConfig, Trajectory, reference_samples, run_from_rest
from .sensors import SensorConfig, validate_sensors

__all__ = ["simulate", "control_times", "compiled_rollout"]


def control_times(duration: float, dt: float = 1e-3, dtype=None):
    """Sample times 0, dt, ..., of a ``duration`` s rollout, (N,) with N = round(duration/dt)."""
    if not np.isfinite(duration) or duration <= 0:
        raise ValueError(f"duration = {duration!r} is not allowed: must be a finite number > 0 s")
    n = int(round(duration / dt))
    if n < 1:
        raise ValueError(f"duration = {duration!r} s is shorter than one control period dt = {dt} s")
    dtype = dtype or (jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
    return jnp.arange(n, dtype=dtype) * dt


@functools.partial(jax.jit, static_argnames=("controller", "config"))
def compiled_rollout(p, controller, gains, reference: Reference, key, sensor_config,
                     config: RolloutConfig, disturbance=None) -> Trajectory:
    """jit-compiled: reference -> leg references -> equilibrium start -> rollout."""
    return run_from_rest(p, controller, gains, reference_samples(reference, p), key,
                         sensor_config, config, disturbance)


def _strong(tree):
    """Leaves as strongly typed arrays: a Python float or ``jnp.asarray(0.5)`` is weakly typed,
    and a weak leaf where a strong one was before would make jit compile the rollout again."""
    return jax.tree.map(lambda x: jnp.asarray(x, dtype=jnp.asarray(x).dtype), tree)


def simulate(p: Params, controller: str | Controller = "pid", gains=None, duration: float = 10.0,
             reference: Reference | None = None, key=None, sensors: SensorConfig | None = None,
             config: RolloutConfig = RolloutConfig(), disturbance=None) -> Trajectory:
    """Closed-loop rollout of ``controller`` on the plant ``p``.

    Args:
      p: plant parameters (validated first).
      controller: a name ("pid", ...) or a Controller; gains: its gains (hand-set if None).
      duration: s (ignored when ``reference`` is given).
      reference: a Reference; default the paper's roll/pitch motion (SPEC 5) over ``duration``.
      key: PRNG key for sensor noise (default PRNGKey(0): reproducible).
      sensors: SensorConfig (default: the prototype's accuracies).
      config: RolloutConfig (control period, RK4 substeps, plant model).
      disturbance: optional (force (N,3) N, torque (N,3) N m) on the platform.
    Returns: Trajectory; ``traj.diverged`` flags a run that blew up (and when).
    Raises: ValueError for invalid parameters or gains (naming the field, value and allowed
      range) or a reference that leaves the stroke.
    """
    validate_params(p)
    config.plant.check()
    if isinstance(controller, str):
        controller = get_controller(controller, config.dt)
    if reference is None:
        reference = paper_motion(control_times(duration, config.dt, p.stroke.dtype))
    check_reference(reference, p)
    gains = controller.default_gains() if gains is None else validate_gains(gains)
    key = jax.random.PRNGKey(0) if key is None else key
    sensors = validate_sensors(SensorConfig() if sensors is None else sensors)
    return compiled_rollout(_strong(p), controller, _strong(gains), reference, key,
                            _strong(sensors), config, disturbance)
