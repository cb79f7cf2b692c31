"""``simulate``: the convenience entry for one closed-loop rollout (docs/model.md section 10).

It builds the reference (the paper's motion by default), rejects a reference that leaves the
stroke before simulating, starts the plant at rest in static equilibrium at the reference's first
attitude, and runs the compiled rollout.
"""

from __future__ import annotations

import functools
import os
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from .conditioning import ConditioningCheck, relative_spread, twin_mean_zc
from .control import Controller, get_controller, validate_gains
from .fields import field_infos
from .params import Params, validate_params
from .plant import check_equilibrium, initial_state
from .references import Reference, check_reference, paper_motion
from .rollout import (RolloutConfig, Trajectory, accuracy_summary, loop_inputs, loop_start,
                      loop_ticks, loop_trajectory, reference_samples, run_from_rest)
from .sensors import SensorConfig, validate_sensors

__all__ = ["simulate", "check_inputs", "check_conditioning", "control_times", "compiled_rollout",
           "rollout_in_parts",
           "rollout_memory", "check_rollout_memory", "UnresolvedStepWarning", "unresolved_message"]

# Memory of one rollout per control step, as a multiple of the Trajectory it returns: the compiled
# rollout's memory analysis (``compiled_rollout.lower(...).compile().memory_analysis()``, compound
# controller, float64, N = 1000 / 2000 / 4000 steps) gave 795 / 794 / 793 bytes per step in all
# (arguments, temporaries and output), of which the Trajectory is 320 (40 floats per step).
_WORKING_FACTOR = 2.5
# floats per step of a Trajectory: t, and (N, 3) for every field but t, diverged, first_bad_time
# and the four accuracy-diagnostic fields (local_error (N,) adds 1 float per step, 2.5 %, inside
# the working factor's margin; the other three are scalars)
_TRAJECTORY_FLOATS = 1 + 3 * (len(Trajectory._fields) - 7)


def rollout_memory(n_steps: int, dtype=jnp.float64) -> dict:
    """Estimated memory of one rollout of ``n_steps`` control steps: {"trajectory": bytes of the
    returned Trajectory, "total": bytes with the rollout's working arrays, "per_step": total /
    n_steps}. One rollout holds every sample in memory (the scan records each tick)."""
    per_traj = _TRAJECTORY_FLOATS * jnp.dtype(dtype).itemsize
    per_step = per_traj * _WORKING_FACTOR
    return {"trajectory": n_steps * per_traj, "total": n_steps * per_step, "per_step": per_step}


def _memory_limit() -> tuple[int | None, str]:
    """(bytes, where) the rollout's arrays must fit in: the accelerator's memory, or the host's."""
    try:
        stats = jax.devices()[0].memory_stats() or {}
    except Exception:  # noqa: BLE001 -- a backend without memory statistics
        stats = {}
    if stats.get("bytes_limit"):
        return int(stats["bytes_limit"]), f"{jax.devices()[0].device_kind} memory"
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"), "this machine's memory"
    except (ValueError, OSError, AttributeError):
        return None, ""


def _bytes(n: float) -> str:
    for unit, size in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{n:.0f} B"


def check_rollout_memory(n_steps: int, dt: float, dtype, batch: int = 1) -> None:
    """Raise ``ValueError`` if ``batch`` rollouts of ``n_steps`` control steps, held at once
    (a sweep's chunk runs them as one vmapped call), cannot fit in the device's or the host's
    memory (:func:`rollout_memory`); the message gives the estimate and what would fit."""
    need = rollout_memory(n_steps, dtype)
    limit, where = _memory_limit()
    total = need["total"] * batch
    if limit is None or total <= limit:
        return
    duration = n_steps * dt
    steps = f"{n_steps:,} control steps of {dt:g} s"
    if batch == 1:
        raise ValueError(
            f"duration = {duration:g} s is not allowed here: {steps}, whose rollout needs about "
            f"{_bytes(total)} ({need['per_step']:.0f} B per step: the "
            f"{_bytes(need['trajectory'])} trajectory and the rollout's working arrays), more "
            f"than {where} ({_bytes(limit)}). Use at most about "
            f"{limit / need['per_step'] * dt:.3g} s here, or simulate in pieces")
    fits = int(limit // need["total"])
    raise ValueError(
        f"a batch of {batch} rollouts of {duration:g} s ({steps} each) needs about "
        f"{_bytes(total)} ({need['per_step']:.0f} B per step and sample), more than {where} "
        f"({_bytes(limit)}). Use a chunk_size of at most {fits} here"
        + ("" if fits >= 1 else " (none fits: shorten the duration)"))


class UnresolvedStepWarning(UserWarning):
    """A rollout whose in-scan local error estimate exceeded ``rollout.RESOLVED_ERROR``: the
    fixed step may not resolve it (docs/model.md section 6); rerun with more substeps."""


def unresolved_message(traj: Trajectory, config: RolloutConfig) -> str | None:
    """The warning text for a rollout that is not resolved by its step, None if it is (or if
    the solver gives no estimate, or the run diverged: that is reported on its own)."""
    s = accuracy_summary(traj, config.error_tolerance)
    if s["resolved"] is not False or bool(traj.diverged):
        return None
    rerun = (f"rerun with more substeps (RolloutConfig(substeps={4 * config.substeps}), CLI "
             f"--substeps {4 * config.substeps}) to check the result")
    if s["refined_ticks"] and not s["unresolved_ticks"]:
        return (f"the step may not resolve this rollout: {s['refined_ticks']} tick(s) had a "
                f"local error estimate over {s['tolerance']:.0e} and were refined (refinement "
                f"does not certify a rollout); {rerun}")
    return (f"the step may not resolve this rollout: local error estimate "
            f"{s['max_local_error']:.2e} > {s['tolerance']:.0e} (worst at t = "
            f"{s['worst_error_time']:.3f} s, {s['unresolved_ticks']} tick(s) over); {rerun}")


def control_times(duration: float, dt: float = 1e-3, dtype=None):
    """Sample times 0, dt, ..., of a ``duration`` s rollout, (N,) with N = round(duration/dt).

    Raises ``ValueError`` for a non-finite or non-positive duration, one shorter than dt, and
    one whose rollout could not fit in memory (:func:`rollout_memory` against the device's or
    the host's memory; the message gives the estimate and the longest duration that fits), so a
    long duration fails at once with a reason instead of an out-of-memory error mid-run.
    """
    if not isinstance(duration, (int, float, np.integer, np.floating)) or isinstance(duration, bool) \
            or not np.isfinite(duration) or duration <= 0:
        raise ValueError(f"duration = {duration!r} is not allowed: must be a finite number > 0 s")
    n = int(round(duration / dt))
    if n < 1:
        raise ValueError(f"duration = {duration!r} s is shorter than one control period dt = {dt} s")
    dtype = dtype or (jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
    check_rollout_memory(n, dt, dtype)
    return jnp.arange(n, dtype=dtype) * dt


@functools.partial(jax.jit, static_argnames=("controller", "config"))
def compiled_rollout(p, controller, gains, reference: Reference, key, sensor_config,
                     config: RolloutConfig, disturbance=None) -> Trajectory:
    """jit-compiled: reference -> leg references -> equilibrium start -> rollout."""
    return run_from_rest(p, controller, gains, reference_samples(reference, p), key,
                         sensor_config, config, disturbance)


# ``simulate(progress=...)`` runs the ticks in this many equal parts (fewer for a shorter run)
PROGRESS_PARTS = 10


@functools.partial(jax.jit, static_argnames=("controller", "config", "parts"))
def _parts_start(p, controller, gains, reference: Reference, key, sensor_config,
                 config: RolloutConfig, disturbance, parts: int):
    """The first carry and the scan's inputs cut into ``parts`` equal parts (leading axis; the
    last part padded by repeating the last tick, whose records are dropped)."""
    refs = reference_samples(reference, p)
    state0 = initial_state(refs.q[0], p, config.plant)
    inputs = loop_inputs(refs, key, sensor_config, state0.q.dtype, disturbance)
    carry = loop_start(p, controller, gains, state0, inputs, sensor_config)
    n = refs.t.shape[0]
    length = -(-n // parts)

    def cut(a):
        a = jnp.concatenate([a, jnp.repeat(a[-1:], parts * length - n, axis=0)])
        return a.reshape((parts, length) + a.shape[1:])

    return refs, carry, jax.tree.map(cut, inputs)


@functools.partial(jax.jit, static_argnames=("controller", "config"))
def _parts_ticks(p, controller, gains, carry, inputs, sensor_config, config: RolloutConfig):
    return loop_ticks(p, controller, gains, carry, inputs, sensor_config, config)


@functools.partial(jax.jit, static_argnames=("config",))
def _parts_finish(p, refs, records, config: RolloutConfig):
    n = refs.t.shape[0]
    joined = jax.tree.map(lambda *a: jnp.concatenate(a)[:n], *records)
    return loop_trajectory(p, refs, joined, config)


def rollout_in_parts(p, controller, gains, reference: Reference, key, sensor_config,
                     config: RolloutConfig, disturbance=None, progress=None,
                     parts: int | None = None) -> Trajectory:
    """:func:`compiled_rollout` with the ticks run in ``parts`` equal parts (one compiled
    program for all of them), the plant and controller state carried from one to the next, and
    ``progress(ticks_done, ticks_total)`` called after each: the same trajectory (a test checks
    it against the one-shot rollout) with progress to show. ``parts``: default
    ``PROGRESS_PARTS``, at most one per tick."""
    n = reference.t.shape[0]
    parts = max(1, min(PROGRESS_PARTS if parts is None else parts, n))
    refs, carry, inputs = _parts_start(p, controller, gains, reference, key, sensor_config,
                                       config, disturbance, parts)
    length = -(-n // parts)
    records, pending = [], None

    def report(part_carry, done):
        jax.block_until_ready(part_carry)
        if progress is not None:
            progress(done, n)

    for i in range(parts):
        carry, rec = _parts_ticks(p, controller, gains, carry,
                                  jax.tree.map(lambda a: a[i], inputs), sensor_config, config)
        records.append(rec)
        if pending is not None:      # part i is queued behind part i - 1: report that one
            report(*pending)
        pending = (carry, min((i + 1) * length, n))
    report(*pending)
    return _parts_finish(p, refs, records, config)


def _strong(tree):
    """Leaves as strongly typed arrays: a Python float or ``jnp.asarray(0.5)`` is weakly typed,
    and a weak leaf where a strong one was before would make jit compile the rollout again."""
    return jax.tree.map(lambda x: jnp.asarray(x, dtype=jnp.asarray(x).dtype), tree)


def check_inputs(p: Params, controller: str | Controller = "pid", gains=None,
                 duration: float = 10.0, reference: Reference | None = None,
                 sensors: SensorConfig | None = None, config: RolloutConfig = RolloutConfig()):
    """The checks :func:`simulate` makes before it compiles anything (its "Raises"), so that a
    caller can refuse bad inputs before announcing a long run. Returns (controller, gains,
    reference, sensors) as ``simulate`` uses them (a name resolved, defaults filled in)."""
    validate_params(p)
    for name, info in field_infos(Params).items():
        shape = np.shape(getattr(p, name))
        if shape != tuple(info.shape):
            raise ValueError(f"Params.{name} has shape {shape}: simulate runs one plant, whose "
                             f"{name} has shape {tuple(info.shape)} (a batch of plants: "
                             "ups3s_jax.sweeps.run_sweep, or jax.vmap over run_from_rest)")
    config.plant.check()
    if isinstance(controller, str):
        controller = get_controller(controller, config.dt)
    if reference is None:
        reference = paper_motion(control_times(duration, config.dt, p.stroke.dtype))
    check_reference(reference, p, dt=config.dt)
    check_equilibrium(reference.q[0], p)
    gains = controller.default_gains() if gains is None else validate_gains(
        gains, controller=controller)
    sensors = validate_sensors(SensorConfig() if sensors is None else sensors)
    return controller, gains, reference, sensors


def simulate(p: Params, controller: str | Controller = "pid", gains=None, duration: float = 10.0,
             reference: Reference | None = None, key=None, sensors: SensorConfig | None = None,
             config: RolloutConfig = RolloutConfig(), disturbance=None,
             progress=None) -> Trajectory:
    """Closed-loop rollout of ``controller`` on the plant ``p``.

    Args:
      p: plant parameters (validated first).
      controller: a name ("pid", ...) or a Controller; gains: its gains (hand-set if None).
      duration: s (ignored when ``reference`` is given).
      reference: a Reference; default the paper motion (model.md 8) over ``duration``.
      key: PRNG key for sensor noise (default PRNGKey(0): reproducible).
      sensors: SensorConfig (default: the prototype's accuracies).
      config: RolloutConfig (control period, RK4 substeps, plant model).
      disturbance: optional (force (N,3) N, torque (N,3) N m) on the platform.
      progress: optional ``progress(ticks_done, ticks_total)``, called as the rollout goes: the
        ticks then run in ``PROGRESS_PARTS`` parts (:func:`rollout_in_parts`, the same result).
    Returns: Trajectory; ``traj.diverged`` flags a run that blew up (and when), and
    ``traj.resolved`` / ``traj.local_error`` carry the step's accuracy diagnostic: an
    :class:`UnresolvedStepWarning` is issued when the estimate exceeds its tolerance.
    Raises: ValueError for invalid parameters, sensors or gains (naming the field, value and
      allowed range), a reference that leaves the stroke or is sampled at another step than
      ``config.dt``, a duration whose rollout cannot fit in memory, and a load no actuator force
      can hold at the start (no static equilibrium).
    """
    controller, gains, reference, sensors = check_inputs(p, controller, gains, duration,
                                                         reference, sensors, config)
    key = jax.random.PRNGKey(0) if key is None else key
    args = (_strong(p), controller, _strong(gains), reference, key, _strong(sensors), config,
            disturbance)
    traj = compiled_rollout(*args) if progress is None else \
        rollout_in_parts(*args, progress=progress)
    message = unresolved_message(traj, config)
    if message is not None:
        warnings.warn(message, UnresolvedStepWarning, stacklevel=2)
    return traj


def check_conditioning(p: Params, controller="compound", gains=None, duration: float = 10.0,
                       *, t_start: float = 1.0, key=None, sensors=None,
                       config: RolloutConfig = RolloutConfig(),
                       check: ConditioningCheck | None = None) -> dict:
    """Run one simulation (as :func:`simulate`: paper motion from rest, noise key default
    PRNGKey(0)) with its twins (``conditioning.ConditioningCheck``, default two twins at
    -1e-5 / +1e-5 rad, tolerance 5e-3) and say whether its mean z_c (from ``t_start`` s) is
    determined to ``check.tolerance``.

    Returns {"zc_mean": rad (the rollout's), "twins": [rad, ...], "yaw_offsets": [rad, ...],
    "spread": relative, "tolerance", "well_conditioned": bool (False also when a twin diverged),
    "diverged": bool (the rollout itself)}. Raises ValueError for a bad check, ``t_start``
    or input (:func:`check_inputs`)."""
    check = ConditioningCheck() if check is None else check
    check.check()
    controller, gains, reference, sensors = check_inputs(p, controller, gains, duration,
                                                         sensors=sensors, config=config)
    t_last = float(np.asarray(reference.t)[-1])
    if not (isinstance(t_start, (int, float)) and 0.0 <= t_start < t_last):
        raise ValueError(f"t_start = {t_start!r} s is not allowed: the metric window must "
                         f"start within the run (0 .. {t_last:g} s)")
    key = jax.random.PRNGKey(0) if key is None else key
    refs = reference_samples(reference, p)
    zc, diverged = twin_mean_zc(_strong(p), controller, _strong(gains), refs, key,
                                _strong(sensors), jnp.asarray(t_start, p.stroke.dtype),
                                config, check)
    zc, diverged = np.asarray(zc), np.asarray(diverged)
    spread = float(relative_spread(zc[0], zc[1:]))
    return {"zc_mean": float(zc[0]), "twins": [float(v) for v in zc[1:]],
            "yaw_offsets": list(check.yaw_offsets), "spread": spread,
            "tolerance": check.tolerance,
            "well_conditioned": bool(np.isfinite(spread) and spread <= check.tolerance),
            "diverged": bool(diverged[0])}
