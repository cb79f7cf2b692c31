"""Differentiable tracking loss of a rollout (model.md 8: "a tuning loss must be differentiable" and
"must keep yaw in check").

Over the window t >= ``t_start`` (default 0.2 s: the plant starts at rest while the paper motion
starts at full speed, and the first ~0.2 s are the start transient that no gain removes; the
reports use the window from 1 s), with z~ = ``smooth_comprehensive_error`` (eps = 1e-4 rad),
E_yaw the yaw error, u the valve input and F the leg forces, and s = ``zc_scale`` (1e-3 rad, the
order of the hand-set mean z_c, so that every term is O(1)):

    track      = mean(z~^2) / s^2
    yaw        = mean(E_yaw^2) / s^2                        (z_c ignores yaw; the soft mode)
    yaw_rate   = mean((dE_yaw/dt)^2) / r^2                  (the ~10 Hz yaw oscillation)
    peak       = (mean(z~^p))^(2/p) / s^2                   (smooth peak of z_c: a p-norm, p = 8)
    effort     = mean(u^2)
    saturation = mean(sigmoid((|u|~ - u_sat) / width))      (smooth fraction of time in saturation)
    force      = softplus((Fmax~ - force_limit) / force_scale)
                 Fmax~ = T logsumexp(|F|~ / T) over time and legs (smooth max, T = 25 N:
                 max <= Fmax~ <= max + T ln(3 N))

    loss = w_track track + w_yaw yaw + w_yaw_rate yaw_rate + w_peak peak + w_effort effort
           + w_saturation saturation + w_force force

Why a yaw-rate term: the yaw error term alone lets the tuner trade the hand-set gains' slow yaw
excursion (~8e-3 rad at the motion's frequency) for a persistent oscillation of the soft ~10 Hz
yaw mode of a few 1e-3 rad (seen on the first ``ups3s tune`` runs), which z_c does not see. The
derivative weighs each frequency by (2 pi f)^2, so at equal amplitude a 10 Hz oscillation costs
~1600x a 0.25 Hz excursion. ``yaw_rate_scale`` r = 2 pi 10 Hz x 1e-3 rad = 0.0628 rad/s makes a
10 Hz oscillation score in the rate term what it scores in the yaw term, so the default weight
``w_yaw_rate`` = 10 prices oscillation in the yaw mode at 11x a slow yaw error of the same
amplitude. Measured (``ups3s tune``, compound, 10 s evaluation): with w_yaw_rate = 0 the tuned
gains rang at ~2e-3 rad in yaw (RMS yaw-rate error 2.5x the hand-set gains'); with 10 the ringing
is ~5e-4 rad and z_c is lower too (docs/tuning.md). dE_yaw/dt by finite differences of the true
yaw over the control period.

(|x|~ = sqrt(x^2 + small^2), smooth.) The force term is a smooth hinge: ~0 while the smooth peak
leg force stays below ``force_limit`` (2 kN; the hand-set gains stay below 0.5 kN, the yaw
oscillation of too high a gain drives ~10 kN, model.md 8), then linear in the excess.

Divergence: a rollout that diverged (``traj.diverged``: a non-finite state or one that left the
physical envelope) or whose loss is not finite gives ``loss = NaN`` and ``diverged = True`` in the
terms: it is never averaged in; the optimiser skips such a step and counts it.

Beside the loss, the terms report the true (non-smooth) figures over the same window: mean and peak
z_c, peak |yaw error|, RMS yaw-rate error and peak |leg force| (over the whole run).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ups3s_jax.metrics import (comprehensive_error, smooth_comprehensive_error, window_mask,
                              window_stats)

__all__ = ["LossConfig", "LossTerms", "trajectory_loss", "trajectory_residuals", "smooth_max",
           "check_loss_config"]


class LossConfig(NamedTuple):
    """Weights and scales of the tuning loss (see module docstring); hashable (static)."""

    t_start: float = 0.2
    zc_scale: float = 1e-3
    eps: float = 1e-4
    w_track: float = 1.0
    w_yaw: float = 1.0
    w_yaw_rate: float = 10.0
    yaw_rate_scale: float = 0.0628
    w_peak: float = 0.1
    peak_p: float = 8.0
    w_effort: float = 0.0
    w_saturation: float = 0.0
    u_sat: float = 0.95
    saturation_width: float = 0.02
    w_force: float = 1.0
    force_limit: float = 2000.0
    force_scale: float = 100.0
    force_temperature: float = 25.0


_POSITIVE = ("zc_scale", "yaw_rate_scale", "eps", "peak_p", "u_sat", "saturation_width", "force_scale",
             "force_temperature")
_NON_NEGATIVE = ("t_start", "w_track", "w_yaw", "w_yaw_rate", "w_peak", "w_effort", "w_saturation", "w_force",
                 "force_limit")


def check_loss_config(cfg: LossConfig, where: str = "loss") -> LossConfig:
    """ValueError naming the key, the value and what is allowed."""
    import math

    for name, value in cfg._asdict().items():
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        if ok and name in _POSITIVE:
            ok = value > 0
        if ok and name in _NON_NEGATIVE:
            ok = value >= 0
        if ok and name == "peak_p":
            ok = value >= 1
        if not ok:
            need = ("a finite number >= 1" if name == "peak_p" else
                    "a finite number > 0" if name in _POSITIVE else "a finite number >= 0")
            raise ValueError(f"{where}.{name} = {value!r} is not allowed: must be {need}")
    return cfg


class LossTerms(NamedTuple):
    """The loss, its weighted-in terms (unweighted values) and the true figures (window t >=
    t_start, forces and pressures over the whole run); jnp scalars. min_pressure: Pa absolute,
    the lowest chamber pressure; unresolved: the problem's trust test failed (the rollout's accuracy diagnostic
    ``Trajectory.resolved`` is false, or a chamber fell below
    ``ups3s_jax.rollout.UNRESOLVED_PRESSURE_PA``: the step may not resolve it), set by
    :class:`tuning.problem.TuningProblem`, which then treats the rollout as a failure."""

    loss: jax.Array
    track: jax.Array
    yaw: jax.Array
    yaw_rate: jax.Array
    peak: jax.Array
    effort: jax.Array
    saturation: jax.Array
    force: jax.Array
    zc_mean: jax.Array
    zc_peak: jax.Array
    yaw_peak: jax.Array
    yaw_rate_rms: jax.Array
    force_peak: jax.Array
    diverged: jax.Array
    min_pressure: jax.Array
    unresolved: jax.Array


def smooth_max(x, temperature):
    """temperature * logsumexp(x / temperature) over all entries: >= max(x), excess <=
    temperature * ln(x.size)."""
    return temperature * jax.scipy.special.logsumexp(x / temperature)


def _loss_parts(traj, cfg: LossConfig):
    """The pieces of the loss (module docstring), shared by :func:`trajectory_loss` and
    :func:`trajectory_residuals` so that both are the same function of the rollout."""
    t = traj.t
    dtype = traj.q.dtype
    mask = window_mask(t, cfg.t_start)

    def mean(x):  # over the window (0 if empty); x (N,) or (N, 3) (mean over the legs too)
        x = x if x.ndim == 1 else jnp.mean(x, axis=-1)
        return window_stats(x, mask, empty=0.0).mean

    z = smooth_comprehensive_error(traj, cfg.eps)
    e_yaw = traj.q[:, 2] - traj.q_ref[:, 2]
    u = traj.valve_input
    e_yaw_rate = jnp.diff(e_yaw) / jnp.diff(t)
    # p-norm of z~ / s >= 0; the tiny offset keeps the p-th root's derivative finite at z~ = 0
    tiny = jnp.finfo(dtype).tiny
    peak = (mean((z / cfg.zc_scale) ** cfg.peak_p) + tiny) ** (2.0 / cfg.peak_p)
    width = cfg.saturation_width
    u_abs = jnp.sqrt(u**2 + width**2)
    saturation = mean(jax.nn.sigmoid((u_abs - cfg.u_sat) / width))
    f_abs = jnp.sqrt(traj.actuator_force**2 + 1.0)
    f_smax = smooth_max(f_abs, cfg.force_temperature)
    force_term = jax.nn.softplus((f_smax - cfg.force_limit) / cfg.force_scale)
    return dict(mask=mask, mean=mean, z=z, e_yaw=e_yaw, u=u, e_yaw_rate=e_yaw_rate, peak=peak,
                saturation=saturation, force_term=force_term)


def _terms(traj, cfg: LossConfig, parts, loss):
    mean, mask = parts["mean"], parts["mask"]
    s2 = cfg.zc_scale**2
    e_yaw = parts["e_yaw"]
    track = mean(parts["z"]**2) / s2
    yaw = mean(e_yaw**2) / s2
    yaw_rate_ms = window_stats(parts["e_yaw_rate"]**2, mask[1:], empty=0.0).mean
    yaw_rate = yaw_rate_ms / cfg.yaw_rate_scale**2
    effort = mean(parts["u"]**2)
    if loss is None:
        loss = (cfg.w_track * track + cfg.w_yaw * yaw + cfg.w_yaw_rate * yaw_rate
                + cfg.w_peak * parts["peak"] + cfg.w_effort * effort
                + cfg.w_saturation * parts["saturation"] + cfg.w_force * parts["force_term"])
    dtype = traj.q.dtype
    zc = window_stats(comprehensive_error(traj), mask, empty=0.0)
    zc_mean, zc_peak = zc.mean, zc.peak
    yaw_peak = window_stats(jnp.abs(e_yaw), mask, empty=0.0).peak
    force_peak = jnp.max(jnp.abs(traj.actuator_force))
    min_pressure = jnp.minimum(jnp.min(traj.pressure_a), jnp.min(traj.pressure_b))
    diverged = jnp.logical_or(jnp.asarray(traj.diverged, bool), ~jnp.isfinite(loss))
    nan = jnp.asarray(jnp.nan, dtype)
    loss = jnp.where(diverged, nan, loss)
    yaw_rate_rms = jnp.sqrt(yaw_rate_ms)
    stats = jax.lax.stop_gradient((zc_mean, zc_peak, yaw_peak, yaw_rate_rms, force_peak,
                                   min_pressure))
    return LossTerms(loss, track, yaw, yaw_rate, parts["peak"], effort, parts["saturation"],
                     parts["force_term"], *stats[:5], diverged, stats[5],
                     jnp.zeros((), bool))


def trajectory_loss(traj, cfg: LossConfig = LossConfig()):
    """(loss, LossTerms) of a rollout ``traj`` (a Trajectory: t, q, q_ref, valve_input,
    actuator_force, pressures, diverged). Differentiable; NaN loss for a diverged run."""
    terms = _terms(traj, cfg, _loss_parts(traj, cfg), None)
    return terms.loss, terms


def trajectory_residuals(traj, cfg: LossConfig = LossConfig()):
    """(residuals (M,), LossTerms) with sum(residuals**2) == the loss of
    :func:`trajectory_loss` (to round-off): the loss as a sum of squares, for Gauss-Newton /
    Levenberg-Marquardt (tuning/methods.py).

    Time series (N samples each, zero outside the window of n samples): sqrt(w_track / n) z~ / s,
    sqrt(w_yaw / n) E_yaw / s, sqrt(w_yaw_rate / n') dE_yaw/dt / r, and sqrt(w_effort / 3n) u
    (3N entries, only when w_effort > 0); then the scalar terms sqrt(w_peak peak),
    sqrt(w_saturation saturation) and sqrt(w_force force) (each term >= 0; those of weight 0
    left out). M = 3N - 1 + (up to 3) (+ 3N). NaN residuals for a diverged run."""
    parts = _loss_parts(traj, cfg)
    dtype = traj.q.dtype
    mask = parts["mask"].astype(dtype)
    mask_rate = mask[1:]
    w = jnp.sqrt(mask / jnp.maximum(jnp.sum(mask), 1.0))
    w_rate = jnp.sqrt(mask_rate / jnp.maximum(jnp.sum(mask_rate), 1.0))
    res = [math.sqrt(cfg.w_track) * w * parts["z"] / cfg.zc_scale,
           math.sqrt(cfg.w_yaw) * w * parts["e_yaw"] / cfg.zc_scale,
           math.sqrt(cfg.w_yaw_rate) * w_rate * parts["e_yaw_rate"] / cfg.yaw_rate_scale]
    if cfg.w_effort > 0:
        res.append((math.sqrt(cfg.w_effort / 3.0) * w[:, None] * parts["u"]).reshape(-1))
    # scalar terms (>= 0) whose weight is on (a zero weight has no square root's derivative)
    scalars = [jnp.sqrt(wt * parts[k]) for wt, k in ((cfg.w_peak, "peak"),
                                                     (cfg.w_saturation, "saturation"),
                                                     (cfg.w_force, "force_term")) if wt > 0]
    if scalars:
        res.append(jnp.stack(scalars))
    r = jnp.concatenate(res)
    terms = _terms(traj, cfg, parts, jnp.sum(r**2))
    r = jnp.where(terms.diverged, jnp.asarray(jnp.nan, r.dtype), r)
    return r, terms
