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
           "ImpedanceFit", "DynamicStiffness", "ServoImpedance", "dynamic_stiffness_model",
           "identify_dynamic_stiffness", "fit_servo_impedance"]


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


def frf_h1(u, y, fs: float, nperseg: int, overlap: float = 0.5, window: str = "hann",
           detrend: str = "constant"):
    """H1 frequency-response estimate from input u (N,) to outputs y (N,) or (N, ny).

    Segments of ``nperseg`` samples with fractional ``overlap``, each detrended (``detrend``
    "constant": mean removed; "linear": least-squares line removed, for a drifting output such
    as an open-loop integrating plant) and windowed ("hann" or "boxcar": use boxcar with a
    periodic excitation whose period is the segment), auto and cross spectra averaged:  H1 = S_yu / S_uu,  coherence =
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
    if detrend not in ("constant", "linear"):
        raise ValueError(f"frf_h1: detrend = {detrend!r} is not allowed: 'constant' or 'linear'")
    tt = np.arange(nperseg) - 0.5 * (nperseg - 1)

    def remove(a):
        a = a - a.mean(0)
        if detrend == "linear":
            slope = (tt @ a) / (tt @ tt) if a.ndim == 1 else (tt @ a) / (tt @ tt)
            a = a - (np.outer(tt, slope) if a.ndim == 2 else tt * slope)
        return a

    step = max(1, int(round(nperseg * (1 - overlap))))
    starts = range(0, n - nperseg + 1, step)
    suu = 0.0
    syu = 0.0
    syy = 0.0
    for s in starts:
        us = u[s:s + nperseg]
        ys = y2[s:s + nperseg]
        uf = np.fft.rfft(remove(us) * w)
        yf = np.fft.rfft(remove(ys) * w[:, None], axis=0)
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


class ServoImpedance(NamedTuple):
    """The fitted model of :func:`dynamic_stiffness_model` (SI): leak a (1/s), k_ii
    (N m/(rad s^2)), k_i (N m/(rad s)), k_inf (N m/rad), c (N m s/rad); err_fit, err_20hz: the
    largest relative misfit |model - K| / |K| up to the fit band and up to 20 Hz."""

    leak: float
    k_ii: float
    k_i: float
    k_inf: float
    c: float
    err_fit: float
    err_20hz: float

    @property
    def double_integral(self) -> bool:
        """Whether the fit has a double integral: k_ii above 1 % of a k_i (the two terms'
        ratio at s = a; a smaller k_ii is fit noise, below what the data resolves)."""
        return abs(self.k_ii) > 0.01 * abs(self.leak * self.k_i) or self.leak == 0.0

    @property
    def static(self) -> float:
        """K(0) of the model: k_inf + k_i / a, or inf with a double integral (or a = 0)."""
        if self.double_integral:
            return np.inf
        return self.k_inf + self.k_i / self.leak


class DynamicStiffness(NamedTuple):
    """The realised impedance of one axis from its dynamic stiffness K(jw) = tau / q (N m/rad,
    complex), e.g. 1 / (the closed loop's torque -> attitude response).

    The K-and-C reading: static_stiffness K(0) (N m/rad; inf where an integral removes the
    static deflection); integral_stiffness K_I of a K_I / (jw) term, -lim w Im K(jw) (0 when it
    is below 1 % of |K| at the lowest frequency); low_frequency_damping C = Im(K(jw) - K_I / (jw))
    / w at the lowest frequency (N m s/rad); kc_band_hz: the highest frequency up to which
    K_I / (jw) + K(0) + jw C - w^2 H (H the axis's inertia) stays within ``tol`` of K(jw).
    model: the :class:`ServoImpedance` fit (:func:`dynamic_stiffness_model`); inertia: H.
    """

    static_stiffness: float
    integral_stiffness: float
    low_frequency_damping: float
    kc_band_hz: float
    model: ServoImpedance
    inertia: float


def dynamic_stiffness_model(f, leak, k_ii, k_i, k_inf, c, inertia):
    """K(s) = k_ii / (s (s + a)) + k_i / (s + a) + k_inf + c s + H s^2 at s = j 2 pi f: the
    dynamic stiffness of a valve-controlled axis. k_inf and c are the passive oil column and
    friction (the locked-valve stiffness and the friction slope at rest); k_i / (s + a) is the
    servo's stiffness: a position error opens the valve, the flow integrates into a force
    (k_i / s), leaking away through the valve's centre with rate a, so that the static
    stiffness is k_i / a; a PID's integral adds the double-integral term k_ii."""
    s = 1j * 2 * np.pi * np.asarray(f, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        double = k_ii / (s * (s + leak)) if k_ii != 0 else 0.0
        single = k_i / (s + leak) if k_i != 0 else 0.0
        return double + single + k_inf + c * s + inertia * s**2


def identify_dynamic_stiffness(f, k_dyn, inertia: float, tol: float = 0.1,
                               f_fit_hz: float = 5.0) -> DynamicStiffness:
    """Identify :class:`DynamicStiffness` from K(jw) sampled at ascending ``f`` (Hz; f[0] may be
    0, the DC value; use a log grid from ~1e-3 Hz to beyond 20 Hz).

    The K-and-C reading (static stiffness at 0 Hz, damping from Im K at the lowest frequency)
    is checked against the data (``kc_band_hz``). The model of :func:`dynamic_stiffness_model`
    is fitted by least squares with relative weights over 0 < f <= ``f_fit_hz``: linear in
    (k_ii, k_i, k_inf, c) for a given leak a; a from a log grid (and 0) refined by a bounded
    scalar search (scipy)."""
    f = np.asarray(f, float)
    k = np.asarray(k_dyn, complex)
    pos = f > 0
    w = 2 * np.pi * f
    w1, k1 = w[pos][:2], k[pos][:2]
    # integral term: -w Im K -> K_I at w -> 0 (two lowest frequencies, extrapolated in w^2)
    ki_est = -w1 * k1.imag
    k_i = float(ki_est[0] - (ki_est[1] - ki_est[0]) * w1[0] ** 2 / (w1[1] ** 2 - w1[0] ** 2))
    if abs(k_i) / w1[0] < 0.01 * abs(k1[0]):
        k_i = 0.0
    rest = k[pos] - (k_i / (1j * w[pos]) if k_i else 0.0)      # the integral term removed
    if k_i:
        static = np.inf
    elif f[0] == 0 and np.isfinite(k[0]):
        static = float(k[0].real)
    else:
        static = float(rest[0].real)
    k_static_part = float(rest[0].real)
    c = float(rest[0].imag / w[pos][0])
    model = k_i / (1j * w[pos]) + k_static_part + 1j * w[pos] * c - inertia * w[pos] ** 2
    rel = np.abs(model - k[pos]) / np.abs(k[pos])
    bad = np.where(rel > tol)[0]
    band = float(f[pos][bad[0] - 1]) if bad.size and bad[0] > 0 else (
        0.0 if bad.size else float(f[pos][-1]))
    return DynamicStiffness(static, k_i, c, band, fit_servo_impedance(f, k, inertia, f_fit_hz),
                            float(inertia))


def fit_servo_impedance(f, k_dyn, inertia: float, f_fit_hz: float = 5.0) -> ServoImpedance:
    """Least-squares fit of :func:`dynamic_stiffness_model` (H given) to K(jw) at the
    frequencies 0 < f <= ``f_fit_hz`` (relative weights); see
    :func:`identify_dynamic_stiffness`."""
    from scipy.optimize import minimize_scalar  # noqa: PLC0415

    f = np.asarray(f, float)
    k = np.asarray(k_dyn, complex)
    m = (f > 0) & (f <= f_fit_hz)
    if m.sum() < 6:
        raise ValueError(f"fit_servo_impedance: {int(m.sum())} frequencies in (0, {f_fit_hz}] "
                         "Hz; at least 6 are needed")
    s = 1j * 2 * np.pi * f[m]
    target = k[m] - inertia * s**2
    wt = 1 / np.abs(k[m])

    def solve(a):
        basis = np.stack([1 / (s * (s + a)), 1 / (s + a), np.ones_like(s), s], 1) * wt[:, None]
        lhs = np.concatenate([basis.real, basis.imag])
        rhs = np.concatenate([(target * wt).real, (target * wt).imag])
        coef, *_ = np.linalg.lstsq(lhs, rhs, rcond=None)
        return coef, float(np.sum((lhs @ coef - rhs) ** 2))

    grid = np.concatenate([[0.0], np.logspace(-4, 3, 141)])
    costs = [solve(a)[1] for a in grid]
    i = int(np.argmin(costs))
    a = 0.0
    if i > 0:
        lo, hi = np.log(grid[max(i - 1, 1)]), np.log(grid[min(i + 1, grid.size - 1)])
        a = float(np.exp(minimize_scalar(lambda g: solve(np.exp(g))[1], bounds=(lo, hi),
                                         method="bounded", options=dict(xatol=1e-10)).x))
    coef, _ = solve(a)

    def err(fmax):
        mm = (f > 0) & (f <= fmax)
        fit = dynamic_stiffness_model(f[mm], a, *coef, inertia)
        return float(np.max(np.abs(fit - k[mm]) / np.abs(k[mm])))

    return ServoImpedance(a, *(float(x) for x in coef), err(f_fit_hz), err(20.0))
