"""Per-sample robustness metrics of one rollout (pure jnp, computed inside the compiled sweep).

For a trajectory of N samples at the control period dt (s):

  zc_mean, zc_peak, zc_rms   rad, z_c (Eq. 52) over t >= t_start (default 1 s; model.md 8)
  zc_mean_whole, zc_peak_whole  rad, z_c over the whole run
  zc_smooth_mean             rad, mean of metrics.smooth_comprehensive_error over the window
                             (the differentiable z_c of the sensitivity analysis, eps = 1e-4 rad)
  yaw_error_peak, yaw_error_rms  rad, yaw error over the window (z_c ignores yaw, model.md 8)
  peak_leg_force             N, max |actuator force| over the run
  peak_pressure, min_pressure  Pa (absolute), max / min chamber pressure (both chambers, all legs)
  saturation_time            s, time during which at least one valve command has |u| >= 1
  end_stop_time              s, time during which at least one actuator is outside [0, S]
  max_overtravel             m, largest excursion beyond 0 or S (0 if none)
  end_stop                   bool, end_stop_time > 0
  diverged                   bool, the rollout's divergence flag (or non-finite q)
  first_bad_time             s, first divergent sample (inf if none)
  local_error                -, the rollout's largest scaled local error estimate (its step's
                             accuracy diagnostic, ``rollout.scaled_error``; NaN if the solver
                             gives none)
  resolved                   bool, ``Trajectory.resolved``: local_error <= the tolerance, no
                             refined tick, and not diverged
                             (True when the solver gives no estimate)
  worst_error_time           s, the tick with the largest estimate
  refined_ticks              -, ticks integrated again with RolloutConfig.refine_substeps
  zc_mean_spread             -, with a conditioning check (``ups3s_jax.conditioning``): the
                             largest relative deviation of a twin's zc_mean from the sample's
                             (NaN without the check, or when the sample diverged)
  well_conditioned           bool, zc_mean_spread <= the check's tolerance (True without the
                             check)

A diverged run gives NaN for every z_c, yaw, force and pressure statistic (nothing is averaged
over garbage); its saturation and end-stop times count the samples before it diverged.
"""

from __future__ import annotations

import jax.numpy as jnp

from ..metrics import comprehensive_error, smooth_comprehensive_error, window_mask, window_stats

__all__ = ["METRICS", "BOOL_METRICS", "sample_metrics"]

METRICS = ("zc_mean", "zc_peak", "zc_rms", "zc_mean_whole", "zc_peak_whole", "zc_smooth_mean",
           "yaw_error_peak", "yaw_error_rms", "peak_leg_force", "peak_pressure", "min_pressure",
           "saturation_time", "end_stop_time", "max_overtravel", "end_stop", "diverged",
           "first_bad_time", "local_error", "resolved", "worst_error_time",
           "refined_ticks", "zc_mean_spread", "well_conditioned")
BOOL_METRICS = ("end_stop", "diverged", "resolved", "well_conditioned")


def sample_metrics(traj, stroke, t_start, dt) -> dict:
    """The METRICS of one Trajectory (see the module docstring); ``stroke`` S in m of the true
    plant, ``t_start`` s (may be traced), ``dt`` s. Returns {name: scalar}."""
    t = traj.t
    dtype = traj.q.dtype
    nan = jnp.asarray(jnp.nan, dtype)
    div = jnp.asarray(traj.diverged, bool) | ~jnp.all(jnp.isfinite(traj.q))
    before = t < traj.first_bad_time  # every sample when the run did not diverge
    win = window_mask(t, t_start)

    def g(x):  # NaN for a diverged run (an empty window is NaN already)
        return jnp.where(div, nan, x)

    z = comprehensive_error(traj)
    zs = smooth_comprehensive_error(traj)
    zc = window_stats(z, win)
    yaw = window_stats(jnp.abs(traj.q[:, 2] - traj.q_ref[:, 2]), win)
    pressures = jnp.concatenate([traj.pressure_a, traj.pressure_b], -1)
    sat = jnp.any(jnp.abs(traj.valve_input) >= 1.0, -1) & before
    x = traj.displacement
    s = jnp.asarray(stroke, x.dtype)
    outside = jnp.any((x < 0) | (x > s), -1) & before
    over = jnp.max(jnp.where(before[:, None], jnp.maximum(-x, x - s), 0.0))
    over = jnp.maximum(jnp.where(jnp.isfinite(over), over, 0.0), 0.0)
    return {
        "zc_mean": g(zc.mean),
        "zc_peak": g(zc.peak),
        "zc_rms": g(zc.rms),
        "zc_mean_whole": jnp.where(div, nan, jnp.mean(z)),
        "zc_peak_whole": jnp.where(div, nan, jnp.max(z)),
        "zc_smooth_mean": g(window_stats(zs, win).mean),
        "yaw_error_peak": g(yaw.peak),
        "yaw_error_rms": g(yaw.rms),
        "peak_leg_force": jnp.where(div, nan, jnp.max(jnp.abs(traj.actuator_force))),
        "peak_pressure": jnp.where(div, nan, jnp.max(pressures)),
        "min_pressure": jnp.where(div, nan, jnp.min(pressures)),
        "saturation_time": jnp.sum(sat) * jnp.asarray(dt, dtype),
        "end_stop_time": jnp.sum(outside) * jnp.asarray(dt, dtype),
        "max_overtravel": over,
        "end_stop": jnp.any(outside),
        "diverged": div,
        "first_bad_time": jnp.asarray(traj.first_bad_time, dtype),
        **_accuracy(traj, dtype),
        # filled in by the sweep's conditioning check when it runs (runner._one_sample)
        "zc_mean_spread": nan,
        "well_conditioned": jnp.asarray(True),
    }


def _accuracy(traj, dtype) -> dict:
    """The accuracy diagnostic's metrics (a Trajectory built without it: NaN / True / NaN)."""
    nan = jnp.asarray(jnp.nan, dtype)
    if traj.local_error is None:
        return {"local_error": nan, "resolved": jnp.asarray(True), "worst_error_time": nan,
                "refined_ticks": jnp.asarray(0, dtype)}
    est = jnp.asarray(traj.local_error, dtype)
    return {"local_error": jnp.where(jnp.all(jnp.isnan(est)), nan, jnp.nanmax(est)),
            "resolved": jnp.asarray(traj.resolved, bool),
            "worst_error_time": jnp.asarray(traj.worst_error_time, dtype),
            "refined_ticks": jnp.asarray(traj.refined_ticks, dtype)}
