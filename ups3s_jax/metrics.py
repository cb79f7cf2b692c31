"""Tracking metrics of the paper (Section 5, Eq. 52-53; docs/model.md section 8).

Inputs are "trajectory-like": any object with attributes ``t`` (N,) s, ``q`` (N, 3) rad,
``q_ref`` (N, 3) rad and, for the speed metrics, ``qdot_ref`` (N, 3) rad/s (the rollout's
``Trajectory`` has these names), plus optionally ``diverged`` (bool). :func:`as_tracking` builds
one from explicit arrays, and the per-sample functions also take arrays directly
(``attitude_error(q, q_ref)``, ``command_speed(qdot_ref)``).

Conventions
- attitude error E = q - q_ref, plain difference per axis (roll, pitch, yaw), no angle wrapping
  (attitudes stay within a few tenths of a radian of home).
- z_c = sqrt(E_R^2 + E_P^2) (Eq. 52, roll and pitch only); v_c = sqrt(qdot1_ref^2 + qdot2_ref^2)
  (Eq. 53). Yaw is not in z_c, so every summary also reports the per-axis errors, yaw included.
- windows: model.md 8 asks for the whole run *and* the window from 1 s (the plant starts at rest
  while the reference starts at full speed). :func:`error_summary` takes one window (default
  t >= 1 s); :func:`error_report` returns both, labelled.
- divergence: a trajectory whose ``diverged`` flag is set, or whose q has any NaN/inf, gives NaN
  for every statistic and ``diverged = True``; nothing is averaged over garbage.

All functions are pure jnp (jit/vmap friendly; the window bounds and ``n_bins`` are static); the
summaries jit their array core, so any object with the attributes works, not only pytrees.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

__all__ = [
    "TrackingData",
    "as_tracking",
    "attitude_error",
    "comprehensive_error",
    "smooth_comprehensive_error",
    "command_speed",
    "is_diverged",
    "WindowStats",
    "window_mask",
    "window_stats",
    "ErrorSummary",
    "error_summary",
    "ErrorReport",
    "error_report",
    "BinnedError",
    "binned_error_vs_speed",
]


class TrackingData(NamedTuple):
    """Minimal trajectory-like container for the metrics (a pytree).

    t (N,) s; q (N, 3) rad; q_ref (N, 3) rad; qdot_ref (N, 3) rad/s or None; diverged bool.
    """

    t: Any
    q: Any
    q_ref: Any
    qdot_ref: Any = None
    diverged: Any = False


def as_tracking(t, q, q_ref, qdot_ref=None, diverged=False) -> TrackingData:
    """Wrap explicit arrays as a :class:`TrackingData` (shapes as in its docstring)."""
    return TrackingData(jnp.asarray(t), jnp.asarray(q), jnp.asarray(q_ref),
                        None if qdot_ref is None else jnp.asarray(qdot_ref), diverged)


# ---------------------------------------------------------------------------------------------
# per-sample signals


def attitude_error(traj, q_ref=None):
    """E = q - q_ref, (N, 3) rad (roll, pitch, yaw errors).

    Call as ``attitude_error(traj)`` or ``attitude_error(q, q_ref)`` with arrays (..., 3).
    """
    if q_ref is None:
        q, q_ref = traj.q, traj.q_ref
    else:
        q = traj
    return jnp.asarray(q) - jnp.asarray(q_ref)


def comprehensive_error(traj, q_ref=None):
    """Comprehensive error z_c = sqrt(E_P^2 + E_R^2), (N,) rad (Eq. 52; roll and pitch only).

    Call as ``comprehensive_error(traj)`` or ``comprehensive_error(q, q_ref)``. Its derivative is
    unbounded at zero error (NaN under ``jax.grad`` at exactly 0); for losses use
    :func:`smooth_comprehensive_error`.
    """
    e = attitude_error(traj, q_ref)
    return jnp.sqrt(e[..., 0] ** 2 + e[..., 1] ** 2)


def smooth_comprehensive_error(traj, eps=1e-4, q_ref=None):
    """Differentiable z_c for tuning losses: sqrt(E_P^2 + E_R^2 + eps^2) - eps, (N,) rad.

    z_c = |E| has an infinite slope (a cone point) at zero error, and jax.grad of sqrt at 0 is
    NaN. This pseudo-Huber form is smooth everywhere, equals 0 at E = 0 with gradient 0, has
    gradient norm < 1, and satisfies z_c - eps <= smooth <= z_c: quadratic (|E|^2 / (2 eps)) for
    |E| << eps, linear (z_c - eps) for |E| >> eps. Default eps = 1e-4 rad: below the inclinometer
    noise (5.6e-4 rad) and 50x below the paper's mean errors (~5e-3 rad), so the loss is z_c to
    within 2 % where it matters.
    """
    e = attitude_error(traj, q_ref)
    eps = jnp.asarray(eps, e.dtype)
    return jnp.sqrt(e[..., 0] ** 2 + e[..., 1] ** 2 + eps**2) - eps


def command_speed(traj):
    """Command speed v_c = sqrt(qdot1_ref^2 + qdot2_ref^2), (N,) rad/s (Eq. 53).

    ``traj`` has ``qdot_ref`` (N, 3), or is that array itself.
    """
    qd = getattr(traj, "qdot_ref", None if hasattr(traj, "q") else traj)
    if qd is None:
        raise ValueError("command_speed needs qdot_ref (N, 3) rad/s; the trajectory has None")
    qd = jnp.asarray(qd)
    return jnp.sqrt(qd[..., 0] ** 2 + qd[..., 1] ** 2)


def is_diverged(traj):
    """True (a jnp bool) if ``traj.diverged`` is set or q has any NaN/inf over the whole run."""
    flag = jnp.asarray(getattr(traj, "diverged", False), dtype=bool)
    q = jnp.asarray(traj.q)
    return jnp.logical_or(jnp.any(flag), ~jnp.all(jnp.isfinite(q)))


# ---------------------------------------------------------------------------------------------
# windowed summaries


def window_mask(t, t_start=None, t_end=None):
    """(N,) bool: t_start <= t <= t_end (None: that end open). The bounds may be traced."""
    t = jnp.asarray(t)
    mask = jnp.ones(t.shape, bool)
    if t_start is not None:
        mask = mask & (t >= jnp.asarray(t_start, t.dtype))
    if t_end is not None:
        mask = mask & (t <= jnp.asarray(t_end, t.dtype))
    return mask


class WindowStats(NamedTuple):
    """Statistics of x over a time window (reduced over the time axis): ``count`` samples in
    the window, ``mean``, ``peak`` (max) and ``rms``; each is ``empty`` where the window holds
    no sample."""

    count: Any
    mean: Any
    peak: Any
    rms: Any


def window_stats(x, mask, axis=0, empty=jnp.nan) -> WindowStats:
    """Mean, peak (max) and RMS of ``x`` over the samples where ``mask`` is set: the one
    windowed-statistics helper of the metrics, the sweeps' per-sample metrics and the tuning loss.

    Args: x (N, ...) (time on ``axis``); mask (N,) bool (:func:`window_mask`); empty: the value
    of a statistic over an empty window (NaN; the tuning loss passes 0). Pure jnp: jit, vmap and
    grad pass (the masked-out samples get zero gradient; a NaN outside the window does not leak
    into the mean or RMS).
    """
    m = mask.reshape(mask.shape + (1,) * (x.ndim - mask.ndim))
    n = jnp.sum(m, axis=axis)
    fill = jnp.asarray(empty, x.dtype)
    safe = jnp.where(m, x, 0.0)
    some = n > 0
    mean = jnp.where(some, jnp.sum(safe, axis=axis) / jnp.maximum(n, 1), fill)
    rms = jnp.where(some, jnp.sqrt(jnp.sum(safe**2, axis=axis) / jnp.maximum(n, 1)), fill)
    peak = jnp.where(some, jnp.max(jnp.where(m, x, -jnp.inf), axis=axis), fill)
    return WindowStats(n, mean, peak, rms)


class ErrorSummary(NamedTuple):
    """Statistics of one window (all jnp scalars / (3,) arrays; NaN when diverged or empty).

    window:       (2,) s, the requested window [t_start, t_end] (whole-run ends filled in)
    n_samples:    number of samples in the window
    zc_mean, zc_peak, zc_rms:  rad, of z_c (Eq. 52)
    t_zc_peak:    s, time of the z_c peak
    err_mean_abs: (3,) rad, mean |E| per axis (roll, pitch, yaw)
    err_bias:     (3,) rad, mean signed E per axis
    err_peak:     (3,) rad, max |E| per axis
    err_rms:      (3,) rad, RMS of E per axis
    diverged:     bool, the run diverged (flag set or non-finite q anywhere in the run)
    """

    window: Any
    n_samples: Any
    zc_mean: Any
    zc_peak: Any
    zc_rms: Any
    t_zc_peak: Any
    err_mean_abs: Any
    err_bias: Any
    err_peak: Any
    err_rms: Any
    diverged: Any

    def as_dict(self) -> dict:
        """Plain Python floats / lists (for JSON reports)."""
        out = {}
        for k, v in self._asdict().items():
            a = jax.device_get(v)
            out[k] = a.tolist() if hasattr(a, "tolist") else a
        return out


def error_summary(traj, t_start=1.0, t_end=None) -> ErrorSummary:
    """Mean, peak and RMS of z_c and per-axis errors over the window t_start <= t <= t_end.

    Args: traj (t, q, q_ref, optional diverged); t_start s (None: from the first sample;
    default 1 s, after the start-up transient, model.md 8); t_end s (None: to the last sample).
    Both bounds are static (Python floats or None). Returns: :class:`ErrorSummary`. A diverged
    run gives NaN statistics and ``diverged=True``.
    """
    flag = jnp.asarray(getattr(traj, "diverged", False), dtype=bool)
    return _error_summary(jnp.asarray(traj.t), jnp.asarray(traj.q), jnp.asarray(traj.q_ref),
                          flag, t_start, t_end)


@functools.partial(jax.jit, static_argnames=("t_start", "t_end"))
def _error_summary(t, q, q_ref, flag, t_start, t_end) -> ErrorSummary:
    traj = TrackingData(t, q, q_ref, None, flag)
    e = attitude_error(traj)
    z = comprehensive_error(traj)
    mask = window_mask(t, t_start, t_end)
    div = is_diverged(traj)
    nanv = jnp.asarray(jnp.nan, z.dtype)

    _, zc_mean, zc_peak, zc_rms = window_stats(z, mask)
    k_peak = jnp.argmax(jnp.where(mask, z, -jnp.inf))
    t_peak = jnp.where(jnp.any(mask), t[k_peak], nanv)
    _, mean_abs, peak, rms = window_stats(jnp.abs(e), mask)
    bias = window_stats(e, mask).mean

    def g(x):  # NaN-guard for divergence
        return jnp.where(div, nanv, x)

    window = jnp.stack([jnp.asarray(t[0] if t_start is None else t_start, t.dtype),
                        jnp.asarray(t[-1] if t_end is None else t_end, t.dtype)])
    return ErrorSummary(window, jnp.sum(mask), g(zc_mean), g(zc_peak), g(zc_rms), g(t_peak),
                        g(mean_abs), g(bias), g(peak), g(rms), div)


class ErrorReport(NamedTuple):
    """Both windows model.md 8 asks for: ``whole_run`` (all samples) and ``after_transient``
    (t >= t_start, default 1 s). Each is an :class:`ErrorSummary`."""

    whole_run: ErrorSummary
    after_transient: ErrorSummary

    def as_dict(self) -> dict:
        return {"whole_run": self.whole_run.as_dict(),
                "after_transient": self.after_transient.as_dict()}


def error_report(traj, t_start=1.0) -> ErrorReport:
    """:func:`error_summary` over the whole run and over t >= t_start (default 1 s), labelled."""
    return ErrorReport(error_summary(traj, None, None), error_summary(traj, t_start, None))


# ---------------------------------------------------------------------------------------------
# z_c against command speed (Fig. 14)


class BinnedError(NamedTuple):
    """z_c binned by command speed v_c (Fig. 14); NaN for empty bins and diverged runs.

    edges:   (n_bins + 1,) rad/s, bin edges (bin b is [edges[b], edges[b+1]), last one closed)
    centers: (n_bins,) rad/s
    count:   (n_bins,) samples per bin
    zc_mean: (n_bins,) rad, mean z_c per bin
    zc_max:  (n_bins,) rad, max z_c per bin
    diverged: bool
    """

    edges: Any
    centers: Any
    count: Any
    zc_mean: Any
    zc_max: Any
    diverged: Any


def binned_error_vs_speed(traj, n_bins: int = 10, t_start=1.0, t_end=None,
                          v_range=None) -> BinnedError:
    """Mean and max z_c per bin of command speed v_c over a time window (Fig. 14).

    Args:
      traj: t, q, q_ref, qdot_ref (optional diverged).
      n_bins: number of equal-width bins (static int).
      t_start, t_end: s, time window (None: open end); default from 1 s.
      v_range: (lo, hi) rad/s; default (min, max) of v_c inside the window. Samples with v_c
        outside [lo, hi] are not counted.
    Returns: :class:`BinnedError`.
    """
    flag = jnp.asarray(getattr(traj, "diverged", False), dtype=bool)
    qdot_ref = getattr(traj, "qdot_ref", None)
    if qdot_ref is None:
        raise ValueError("binned_error_vs_speed needs traj.qdot_ref (N, 3) rad/s")
    vr = None if v_range is None else tuple(jnp.asarray(x) for x in v_range)
    return _binned(jnp.asarray(traj.t), jnp.asarray(traj.q), jnp.asarray(traj.q_ref),
                   jnp.asarray(qdot_ref), flag, vr, int(n_bins), t_start, t_end)


@functools.partial(jax.jit, static_argnames=("n_bins", "t_start", "t_end"))
def _binned(t, q, q_ref, qdot_ref, flag, v_range, n_bins, t_start, t_end) -> BinnedError:
    traj = TrackingData(t, q, q_ref, qdot_ref, flag)
    z = comprehensive_error(traj)
    v = command_speed(traj)
    mask = window_mask(t, t_start, t_end)
    div = is_diverged(traj)
    if v_range is None:
        lo = jnp.min(jnp.where(mask, v, jnp.inf))
        hi = jnp.max(jnp.where(mask, v, -jnp.inf))
    else:
        lo, hi = (jnp.asarray(x, v.dtype) for x in v_range)
    width = jnp.where(hi > lo, hi - lo, jnp.ones_like(hi))
    edges = lo + width * jnp.linspace(0.0, 1.0, n_bins + 1, dtype=v.dtype)
    idx = jnp.clip(jnp.floor((v - lo) / width * n_bins).astype(jnp.int32), 0, n_bins - 1)
    inside = mask & (v >= lo) & (v <= hi)
    count = jax.ops.segment_sum(inside.astype(jnp.int32), idx, num_segments=n_bins)
    total = jax.ops.segment_sum(jnp.where(inside, z, 0.0), idx, num_segments=n_bins)
    zmax = jax.ops.segment_max(jnp.where(inside, z, -jnp.inf), idx, num_segments=n_bins)
    nanv = jnp.asarray(jnp.nan, z.dtype)
    empty = (count == 0) | div
    zc_mean = jnp.where(empty, nanv, total / jnp.maximum(count, 1))
    zc_max = jnp.where(empty, nanv, zmax)
    centers = 0.5 * (edges[1:] + edges[:-1])
    return BinnedError(edges, centers, count, zc_mean, zc_max, div)
