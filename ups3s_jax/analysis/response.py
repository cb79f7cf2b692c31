"""Time-domain metrics and measured frequency responses (docs/analysis.md sections 4-5).

- :func:`step_metrics`: rise time (10-90 %), overshoot, settling time (2 % band), steady-state
  error of a sampled step response (numpy).
- :func:`frf_h1`: Welch-style H1 estimate of a frequency response, H1 = S_yu / S_uu, with the
  magnitude-squared coherence |S_yu|^2 / (S_uu S_yy) (numpy).
- :func:`multisine`: a periodic random-phase multisine on exact FFT bins (no leakage when the
  estimator's segment is one period).
- :func:`fit_impedance`: the apparent stiffness and damping of a platform axis from a measured
  torque response, least squares on H qddot + C qdot + K q = tau.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["StepMetrics", "step_metrics", "frf_h1", "multisine", "fit_impedance",
           "ImpedanceFit"]


class StepMetrics(NamedTuple):
    """Metrics of a step response (units of t and y).

    rise_time: s from 10 % to 90 % of the final change (first crossings); overshoot: peak
    excursion beyond the final value as a fraction of the final change (0 if none);
    peak_time: s to the peak; settling_time: s after the step of the last sample outside
    +-band x |final change| around the final value; steady_state_error: (target - final) /
    |target change| (0 when no target is given: the final value is then the target).
    """

    rise_time: float
    overshoot: float
    peak_time: float
    settling_time: float
    steady_state_error: float


def step_metrics(t, y, t_step: float = 0.0, y_initial=None, y_final=None, target=None,
                 band: float = 0.02, final_window: float = 0.1) -> StepMetrics:
    """Metrics of the response y (N,) at times t (N,) s to a step applied at ``t_step``.

    y_initial: value before the step (default y at t_step); y_final: the settled value (default
    the mean over the last ``final_window`` fraction of the record); target: the commanded
    final value (for the steady-state error; default y_final).
    """
    t = np.asarray(t, float)
    y = np.asarray(y, float)
    if t.shape != y.shape or t.ndim != 1:
        raise ValueError(f"step_metrics: t and y must be 1-D of equal length, got {t.shape} "
                         f"and {y.shape}")
    after = t >= t_step
    if after.sum() < 3:
        raise ValueError(f"step_metrics: t_step = {t_step} s leaves fewer than 3 samples")
    ta, ya = t[after], y[after]
    y0 = float(ya[0] if y_initial is None else y_initial)
    if y_final is None:
        k = max(1, int(final_window * len(ya)))
        y_final = float(np.mean(ya[-k:]))
    change = y_final - y0
    if change == 0:
        raise ValueError("step_metrics: the response has no net change (final = initial)")
    x = (ya - y0) / change                       # normalised: 0 -> 1

    def first_crossing(level):
        idx = np.argmax(x >= level)
        if x[idx] < level:
            return np.nan
        if idx == 0:
            return ta[0]
        a = (level - x[idx - 1]) / (x[idx] - x[idx - 1])
        return ta[idx - 1] + a * (ta[idx] - ta[idx - 1])

    rise = first_crossing(0.9) - first_crossing(0.1)
    ipk = int(np.argmax(x))
    overshoot = max(0.0, float(x[ipk] - 1.0))
    outside = np.abs(x - 1.0) > band
    if outside.any():
        last = int(np.where(outside)[0][-1])
        settling = (ta[last + 1] if last + 1 < len(ta) else np.inf) - t_step
    else:
        settling = 0.0
    if target is None:
        sse = 0.0
    else:
        sse = float((target - y_final) / abs(target - y0))
    return StepMetrics(float(rise), overshoot, float(ta[ipk] - t_step), float(settling), sse)


def frf_h1(u, y, fs: float, nperseg: int, overlap: float = 0.5, window: str = "hann"):
    """H1 frequency-response estimate from input u (N,) to outputs y (N,) or (N, ny).

    Segments of ``nperseg`` samples with fractional ``overlap``, each detrended (mean removed)
    and windowed ("hann" or "boxcar": use boxcar with a periodic excitation whose period is the
    segment), auto and cross spectra averaged:  H1 = S_yu / S_uu,  coherence =
    |S_yu|^2 / (S_uu S_yy). Returns (f (F,) Hz, H (F,) or (F, ny) complex, coherence same shape).
    """
    u = np.asarray(u, float)
    y = np.asarray(y, float)
    squeeze = y.ndim == 1
    y2 = y[:, None] if squeeze else y
    n = u.shape[0]
    if y2.shape[0] != n:
        raise ValueError(f"frf_h1: u has {n} samples, y {y2.shape[0]}")
    if not 2 <= nperseg <= n:
        raise ValueError(f"frf_h1: nperseg = {nperseg} is not allowed: must be in [2, {n}]")
    if not 0 <= overlap < 1:
        raise ValueError(f"frf_h1: overlap = {overlap} is not allowed: must be in [0, 1)")
    if window == "hann":
        w = 0.5 - 0.5 * np.cos(2 * np.pi * np.arange(nperseg) / nperseg)
    elif window == "boxcar":
        w = np.ones(nperseg)
    else:
        raise ValueError(f"frf_h1: window = {window!r} is not allowed: 'hann' or 'boxcar'")
    step = max(1, int(round(nperseg * (1 - overlap))))
    starts = range(0, n - nperseg + 1, step)
    suu = 0.0
    syu = 0.0
    syy = 0.0
    for s in starts:
        us = u[s:s + nperseg]
        ys = y2[s:s + nperseg]
        uf = np.fft.rfft((us - us.mean()) * w)
        yf = np.fft.rfft((ys - ys.mean(0)) * w[:, None], axis=0)
        suu = suu + np.abs(uf) ** 2
        syu = syu + yf * np.conj(uf)[:, None]
        syy = syy + np.abs(yf) ** 2
    f = np.fft.rfftfreq(nperseg, 1.0 / fs)
    with np.errstate(divide="ignore", invalid="ignore"):
        h = syu / suu[:, None]
        coh = np.abs(syu) ** 2 / (suu[:, None] * syy)
    if squeeze:
        h, coh = h[:, 0], coh[:, 0]
    return f, h, coh


def multisine(n_period: int, fs: float, f_min: float, f_max: float, amplitude: float,
              periods: int, seed: int = 0):
    """A random-phase multisine, periodic in ``n_period`` samples, every FFT bin from f_min to
    f_max Hz (bin spacing fs / n_period) with equal amplitude, scaled to peak ``amplitude``.

    Returns (signal (periods * n_period,), its time derivative (same), excited frequencies (K,)
    Hz). Deterministic for a given seed.
    """
    df = fs / n_period
    k = np.arange(int(np.ceil(f_min / df)), int(np.floor(f_max / df)) + 1)
    if k.size == 0:
        raise ValueError(f"multisine: no bin between {f_min} and {f_max} Hz at {df} Hz spacing")
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 2 * np.pi, k.size)
    t = np.arange(n_period * periods) / fs
    arg = 2 * np.pi * (k[None, :] * df) * t[:, None] + phase[None, :]
    x = np.sin(arg).sum(1)
    xd = (2 * np.pi * k * df * np.cos(arg)).sum(1)
    scale = amplitude / np.abs(x).max()
    return x * scale, xd * scale, k * df


class ImpedanceFit(NamedTuple):
    """Apparent impedance of one axis: stiffness N m/rad, damping N m s/rad, the inertia used
    (kg m^2) and the R^2 of the fit."""

    stiffness: float
    damping: float
    inertia: float
    r2: float


def fit_impedance(t, q, qdot, torque, inertia: float, t_start: float = 0.0) -> ImpedanceFit:
    """Least squares of tau - H qddot = K q + C qdot on samples with t >= t_start.

    q (N,) rad deflection from the equilibrium, qdot (N,) rad/s, torque (N,) N m applied on that
    axis; qddot by central differences of qdot; ``inertia`` the axis's H entry."""
    t, q, qd, tau = (np.asarray(a, float) for a in (t, q, qdot, torque))
    qdd = np.gradient(qd, t)
    m = t >= t_start
    rhs = tau[m] - inertia * qdd[m]
    a = np.stack([q[m], qd[m]], 1)
    coef, *_ = np.linalg.lstsq(a, rhs, rcond=None)
    res = rhs - a @ coef
    r2 = 1.0 - float(res @ res) / float(((rhs - rhs.mean()) ** 2).sum() or 1.0)
    return ImpedanceFit(float(coef[0]), float(coef[1]), float(inertia), r2)
