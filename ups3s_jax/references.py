"""Reference attitude trajectories for the 3UPS/S platform (docs/model.md section 8).

A reference is a :class:`Reference` ``(t, q, qdot)`` sampled at given times (the rollout samples at
1 kHz): ``t`` (N,) s, ``q`` (N, 3) rad = (roll, pitch, yaw) in the convention of
:mod:`ups3s_jax.kinematics`, ``qdot`` (N, 3) rad/s, the *analytic* time derivative of ``q``.

Every generator is a pure JAX function of the time array (and of its parameters), is itself
jitted (the sea state's random draw is left outside the jit, so its PRNG kernel compiles once),
works under ``grad``/``vmap`` and keeps the floating dtype of ``t`` (float32 or float64; integer
times are promoted to the default float). Each sample depends only on its own time, except where a
default is derived from the whole time array (``chirp_motion``'s default duration), and such
defaults are wrapped in ``stop_gradient`` so ``jax.jvp`` in ``t`` still gives ``qdot``.

Generators
  paper_motion       the paper's Section 5 test motion (model.md 8), yaw constant.
  sine_motion        offset + sum of sines per axis.
  chirp_motion       linear chirp f0 -> f1 over a duration (roll and/or pitch).
  smoothed_step      C^2 quintic ramp from the offset to offset + step.
  sea_state_motion   random roll/pitch from a JONSWAP / Pierson-Moskowitz wave spectrum.
  reference_from_function   any q(t), qdot by forward-mode autodiff.

Leg space
  leg_reference      r = l(q_ref) - L_min, rdot = J(q_ref) W(q_ref) qdot_ref (model.md 7).
  check_reference    reject NaN/inf, non-increasing t, or a leg leaving [0, S].
"""

from __future__ import annotations

import functools
import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .kinematics import (angular_velocity_map, check_stroke, leg_jacobian, leg_lengths,
                         min_leg_length)
from .params import Params

__all__ = [
    "Reference",
    "resample",
    "paper_motion",
    "sine_motion",
    "chirp_motion",
    "smoothed_step",
    "jonswap_spectrum",
    "SeaStateComponents",
    "sea_state_components",
    "sea_state_motion",
    "reference_from_function",
    "leg_reference",
    "check_reference",
    "PAPER_AMPLITUDES",
    "PAPER_FREQUENCIES_HZ",
]

HOME_YAW = math.pi / 6
GRAVITY = 9.81

# paper Sec. 5: roll = 0.1222 sin(0.1 2 pi t) + 0.03487 sin(0.4 2 pi t),
#         pitch = 0.0873 sin(0.1 2 pi t) + 0.05234 sin(0.25 2 pi t); yaw constant.
# Rows = harmonic, columns = (roll, pitch, yaw).
PAPER_AMPLITUDES = ((0.1222, 0.0873, 0.0), (0.03487, 0.05234, 0.0))
PAPER_FREQUENCIES_HZ = ((0.1, 0.1, 0.0), (0.4, 0.25, 0.0))


class Reference(NamedTuple):
    """Sampled reference attitude trajectory (a pytree).

    t:    (N,) s, strictly increasing sample times
    q:    (N, 3) rad, reference attitude (roll, pitch, yaw)
    qdot: (N, 3) rad/s, its time derivative (analytic, not a finite difference)
    """

    t: jax.Array
    q: jax.Array
    qdot: jax.Array


# ---------------------------------------------------------------------------------------------
# helpers


def _times(t):
    t = jnp.asarray(t)
    if not jnp.issubdtype(t.dtype, jnp.floating):
        t = t.astype(jnp.result_type(float))
    if t.ndim != 1:
        raise ValueError(f"times must be a 1-D array (N,), got shape {t.shape}")
    return t


def _vec3(x, dtype, name):
    x = jnp.asarray(x, dtype=dtype)
    if x.ndim == 0:
        x = jnp.broadcast_to(x, (3,))
    if x.shape[-1] != 3:
        raise ValueError(f"{name} must have 3 components (roll, pitch, yaw), got shape {x.shape}")
    return x


def _offset(offset, dtype):
    """Default offset: the home attitude (0, 0, pi/6)."""
    if offset is None:
        offset = (0.0, 0.0, HOME_YAW)
    return _vec3(offset, dtype, "offset")


# ---------------------------------------------------------------------------------------------
# deterministic generators


@jax.jit
def sine_motion(t, amplitude, frequency_hz, phase=0.0, offset=None) -> Reference:
    """Sum of sines per axis: q_j(t) = offset_j + sum_k A_kj sin(2 pi f_kj t + phi_kj).

    Args:
      t: (N,) s.
      amplitude: (3,) or (K, 3) rad, one row per harmonic, columns (roll, pitch, yaw).
      frequency_hz: same shape (broadcastable) in Hz.
      phase: scalar, (3,) or (K, 3) rad.
      offset: (3,) rad, default home (0, 0, pi/6).
    Returns: Reference with qdot_j = sum_k A_kj 2 pi f_kj cos(2 pi f_kj t + phi_kj).
    """
    t = _times(t)
    dt = t.dtype
    a = jnp.atleast_2d(jnp.asarray(amplitude, dtype=dt))
    f = jnp.atleast_2d(jnp.asarray(frequency_hz, dtype=dt))
    ph = jnp.asarray(phase, dtype=dt)
    a, f, ph = jnp.broadcast_arrays(a, f, ph)
    if a.shape[-1] != 3:
        raise ValueError(f"amplitude/frequency must have 3 columns, got shape {a.shape}")
    w = 2 * jnp.pi * f                                              # (K, 3) rad/s
    arg = w[None] * t[:, None, None] + ph[None]                     # (N, K, 3)
    q = _offset(offset, dt) + jnp.sum(a[None] * jnp.sin(arg), axis=1)
    qdot = jnp.sum((a * w)[None] * jnp.cos(arg), axis=1)
    return Reference(t, q, qdot)


@jax.jit
def paper_motion(t, yaw=HOME_YAW) -> Reference:
    """The test motion of the paper (Section 5; docs/model.md 8).

    roll  q1 = 0.1222 sin(0.1 2 pi t) + 0.03487 sin(0.4 2 pi t)
    pitch q2 = 0.0873 sin(0.1 2 pi t) + 0.05234 sin(0.25 2 pi t)
    yaw   q3 = yaw (default pi/6, the home yaw)

    Args: t (N,) s; yaw rad. Returns: Reference, qdot analytic. The motion starts at q_home at full
    speed (qdot(0) = (0.100, 0.0877, 0) rad/s), so a plant at rest has a transient (model.md 8).
    Peak speeds |qdot| ~ 0.16 rad/s roll, 0.14 rad/s pitch; period 20 s.
    """
    t = _times(t)
    return sine_motion(t, PAPER_AMPLITUDES, PAPER_FREQUENCIES_HZ, 0.0,
                       offset=jnp.stack([jnp.zeros((), t.dtype), jnp.zeros((), t.dtype),
                                         jnp.asarray(yaw, t.dtype)]))


@jax.jit
def chirp_motion(t, amplitude=(0.05, 0.05, 0.0), f0_hz=0.05, f1_hz=1.0, duration=None,
                 t_start=0.0, phase=0.0, offset=None) -> Reference:
    """Linear chirp: q_j = offset_j + A_j sin(phi(tau) + phase_j), tau = t - t_start,
    phi(tau) = 2 pi (f0 tau + (f1 - f0) tau^2 / (2 T)); instantaneous frequency f0 + (f1-f0) tau/T.

    Args:
      t: (N,) s.
      amplitude: (3,) rad per axis (roll, pitch, yaw); default roll and pitch 0.05 rad, yaw 0.
        Angle amplitude is constant, so the angular speed grows with frequency (A 2 pi f1 at the
        end: 0.31 rad/s with the defaults, about 2x the paper motion's peak).
      f0_hz, f1_hz: start / end frequency, Hz.
      duration: T, s, over which the frequency sweeps f0 -> f1; default t[-1] - t_start (taken
        under ``stop_gradient``). The sweep is defined (and keeps rising) outside [0, T] too.
      t_start: s, time at which the sweep starts (phase 0).
      phase: scalar or (3,) rad, e.g. (0, pi/2, 0) for a conical roll/pitch motion.
      offset: (3,) rad, default home.
    Returns: Reference, qdot_j = A_j cos(phi + phase_j) 2 pi (f0 + (f1 - f0) tau / T).
    """
    t = _times(t)
    dt = t.dtype
    a = _vec3(amplitude, dt, "amplitude")
    ph = _vec3(phase, dt, "phase")
    t0 = jnp.asarray(t_start, dt)
    if duration is None:
        duration = jax.lax.stop_gradient(t[-1]) - t0
    T = jnp.asarray(duration, dt)
    f0 = jnp.asarray(f0_hz, dt)
    f1 = jnp.asarray(f1_hz, dt)
    tau = (t - t0)[:, None]
    phi = 2 * jnp.pi * (f0 * tau + (f1 - f0) * tau**2 / (2 * T))
    phidot = 2 * jnp.pi * (f0 + (f1 - f0) * tau / T)
    q = _offset(offset, dt) + a * jnp.sin(phi + ph)
    qdot = a * jnp.cos(phi + ph) * phidot
    return Reference(t, q, qdot)


@jax.jit
def smoothed_step(t, step, t_step=0.5, rise_time=0.2, offset=None) -> Reference:
    """C^2-smooth step from ``offset`` to ``offset + step``, a quintic ramp.

    q = offset + step s(tau), tau = clip((t - t_step) / rise_time, 0, 1),
    s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 (s, s', s'' are 0 at tau = 0 and s' = s'' = 0 at tau = 1,
    so q is twice continuously differentiable), qdot = step 30 tau^2 (1 - tau)^2 / rise_time.
    The peak rate is 1.875 |step| / rise_time at the midpoint.

    Args: t (N,) s; step (3,) rad; t_step s (start of the ramp); rise_time s (> 0);
    offset (3,) rad (default home).
    """
    t = _times(t)
    dt = t.dtype
    st = _vec3(step, dt, "step")
    rise = jnp.asarray(rise_time, dt)
    tau = jnp.clip((t - jnp.asarray(t_step, dt)) / rise, 0.0, 1.0)[:, None]
    s = tau**3 * (10 - 15 * tau + 6 * tau**2)
    sdot = 30 * tau**2 * (1 - tau) ** 2 / rise
    return Reference(t, _offset(offset, dt) + st * s, st * sdot)


@functools.partial(jax.jit, static_argnames=("q_fn",))
def reference_from_function(t, q_fn: Callable) -> Reference:
    """Reference from any scalar-time function ``q_fn(t_scalar) -> (3,)`` rad; qdot by ``jax.jvp``.

    Args: t (N,) s; q_fn differentiable in t. Returns: Reference (vmapped over samples).
    """
    t = _times(t)

    def one(ti):
        return jax.jvp(q_fn, (ti,), (jnp.ones_like(ti),))

    q, qdot = jax.vmap(one)(t)
    return Reference(t, q, qdot)


# ---------------------------------------------------------------------------------------------
# sea state


@jax.jit
def jonswap_spectrum(omega, significant_wave_height=2.0, peak_period=8.0, gamma=3.3):
    """JONSWAP wave-elevation spectrum S(omega), m^2 s/rad (DNV-RP-C205 form).

    S(w) = A_g (5/16) Hs^2 wp^4 w^-5 exp(-5/4 (w/wp)^-4) gamma^exp(-(w - wp)^2 / (2 sigma^2 wp^2)),
    wp = 2 pi / Tp, sigma = 0.07 (w <= wp) or 0.09 (w > wp), A_g = 1 - 0.287 ln(gamma).
    gamma = 1 gives the Pierson-Moskowitz spectrum (A_g = 1), whose integral is exactly Hs^2/16;
    for gamma = 3.3 the normalisation A_g holds it within ~1-2 %.

    Args: omega (...,) rad/s (> 0); Hs m; Tp s; gamma (-). Returns: (...,) m^2 s/rad.
    """
    w = jnp.asarray(omega)
    hs = jnp.asarray(significant_wave_height, w.dtype)
    wp = 2 * jnp.pi / jnp.asarray(peak_period, w.dtype)
    g = jnp.asarray(gamma, w.dtype)
    sigma = jnp.where(w <= wp, 0.07, 0.09).astype(w.dtype)
    a_g = 1 - 0.287 * jnp.log(g)
    pm = 5.0 / 16.0 * hs**2 * wp**4 * w**-5 * jnp.exp(-1.25 * (w / wp) ** -4)
    return a_g * pm * g ** jnp.exp(-((w - wp) ** 2) / (2 * sigma**2 * wp**2))


class SeaStateComponents(NamedTuple):
    """Harmonic components of a sea-state motion (roll row 0, pitch row 1).

    omega:     (K,) rad/s, component frequencies (bin midpoints, spacing d_omega)
    amplitude: (2, K) rad, angle amplitude of each component (after the RMS scaling)
    phase:     (2, K) rad, uniform random phases in [0, 2 pi)
    """

    omega: jax.Array
    amplitude: jax.Array
    phase: jax.Array


@functools.partial(jax.jit, static_argnames=("n_components", "dtype"))
def _sea_state_spectrum(significant_wave_height, peak_period, gamma, roll_rms, pitch_rms,
                        n_components, band, dtype):
    """(omega (K,), amplitude (2, K)) of the sea state (deterministic part)."""
    k = int(n_components)
    wp = 2 * jnp.pi / jnp.asarray(peak_period, dtype)
    w_lo, w_hi = band[0] * wp, band[1] * wp
    dw = (w_hi - w_lo) / k
    omega = w_lo + (jnp.arange(k, dtype=dtype) + 0.5) * dw
    s_eta = jonswap_spectrum(omega, significant_wave_height, peak_period, gamma)
    # response: wave slope, |H(w)| = k_wave = w^2 / g (deep water), S_theta = |H|^2 S_eta
    slope_amp = jnp.sqrt(2 * s_eta * dw) * omega**2 / GRAVITY              # (K,) rad
    slope_rms = jnp.sqrt(jnp.sum(slope_amp**2) / 2)
    scales = []
    for rms in (roll_rms, pitch_rms):
        scales.append(jnp.ones((), dtype) if rms is None
                      else jnp.asarray(rms, dtype) / slope_rms)
    amplitude = jnp.stack(scales)[:, None] * slope_amp[None, :]
    return omega, amplitude.astype(dtype)


def sea_state_components(key, significant_wave_height=2.0, peak_period=8.0, gamma=3.3,
                         roll_rms=0.04, pitch_rms=0.03, n_components=64, band=(0.5, 3.0),
                         dtype=None) -> SeaStateComponents:
    """Frequencies, amplitudes and random phases of :func:`sea_state_motion` (see there).

    Pure JAX (jit-able by the caller). The phases are drawn outside the internal ``jit`` so that
    the PRNG kernel compiles once per process, not once per caller."""
    if dtype is None:
        dtype = jnp.result_type(float)
    dtype = jnp.dtype(dtype)
    k = int(n_components)
    omega, amplitude = _sea_state_spectrum(significant_wave_height, peak_period, gamma,
                                           roll_rms, pitch_rms, k, tuple(band), dtype)
    # drawn in float32 whatever the dtype, so a key gives the same sea in float32 and float64
    phase = jax.random.uniform(key, (2, k), dtype=jnp.float32, minval=0.0,
                               maxval=2 * jnp.pi).astype(dtype)
    return SeaStateComponents(omega, amplitude, phase)


@jax.jit
def _harmonic_sum(t, omega, amplitude, phase, yaw):
    arg = omega[None, None, :] * t[:, None, None] + phase[None]             # (N, 2, K)
    rp = jnp.sum(amplitude[None] * jnp.cos(arg), axis=-1)                  # (N, 2)
    rpdot = -jnp.sum((amplitude * omega)[None] * jnp.sin(arg), axis=-1)
    yaw_col = jnp.full((t.shape[0], 1), yaw, dtype=t.dtype)
    q = jnp.concatenate([rp, yaw_col], axis=1)
    qdot = jnp.concatenate([rpdot, jnp.zeros_like(yaw_col)], axis=1)
    return Reference(t, q, qdot)


def sea_state_motion(t, key, significant_wave_height=2.0, peak_period=8.0, gamma=3.3,
                     roll_rms=0.04, pitch_rms=0.03, n_components=64, band=(0.5, 3.0),
                     yaw=HOME_YAW) -> Reference:
    """Random ship-like roll and pitch from a wave spectrum, reproducible for a given PRNG key.

    Model (random-phase superposition):
      theta_j(t) = sum_k a_jk cos(w_k t + phi_jk),  j = roll, pitch;  yaw constant.
    - w_k: ``n_components`` bin midpoints of [band[0] wp, band[1] wp], wp = 2 pi / Tp.
    - wave elevation amplitudes sqrt(2 S(w_k) dw) from :func:`jonswap_spectrum` (gamma = 3.3
      JONSWAP; gamma = 1 Pierson-Moskowitz).
    - response ("RAO-like"): the deck follows the local wave slope, |H(w)| = w^2 / g (deep-water
      wave number), so the angle spectrum is (w^2/g)^2 S(w) (peaks slightly above wp). The angle is
      then scaled so that its theoretical RMS, sqrt(sum_k a_jk^2 / 2), equals ``roll_rms`` /
      ``pitch_rms``. With ``None`` the unscaled wave slope is used (then Hs sets the size; else Hs
      cancels and only the spectrum's shape matters).
    - roll and pitch get independent phases (two realisations of the same spectrum: a
      short-crested sea), drawn uniformly from ``jax.random.uniform(key, (2, K))`` in float32
      (then cast), so a key gives the same sea in float32 and float64.
    The time RMS over a window T approaches the requested value as T grows (cross terms decay
    ~ 1 / (dw T)). The signal repeats after 2 pi / dw (205 s with the defaults: Tp = 8 s, K = 64);
    raise ``n_components`` for longer runs. With the default RMS (0.04, 0.03) rad the 4-sigma
    peaks are about the paper motion's peaks; ``check_reference`` guards the stroke.

    Args:
      t: (N,) s; key: jax PRNG key; significant_wave_height Hs m; peak_period Tp s; gamma (-);
      roll_rms, pitch_rms rad or None; n_components K (int, static under an outer jit);
      band: (lo, hi) multiples of wp; yaw rad.
    Returns: Reference, qdot_j = -sum_k a_jk w_k sin(w_k t + phi_jk) (analytic).
    """
    t = _times(t)
    c = sea_state_components(key, significant_wave_height, peak_period, gamma, roll_rms,
                             pitch_rms, n_components, band, dtype=t.dtype)
    return _harmonic_sum(t, c.omega, c.amplitude, c.phase, jnp.asarray(yaw, t.dtype))


def resample(ref: Reference, dt: float) -> Reference:
    """The reference at t0, t0 + dt, ... <= t_end (the control period's grid), q and qdot
    linearly interpolated per axis (concrete arrays; dt > 0 s). A reference sampled coarser
    than the control period must be resampled before a rollout (:func:`check_reference`)."""
    if not (isinstance(dt, (int, float)) and np.isfinite(dt) and dt > 0):
        raise ValueError(f"resample: dt = {dt!r} is not allowed: must be a finite number > 0 s")
    t = np.asarray(ref.t, np.float64)
    q, qdot = np.asarray(ref.q, np.float64), np.asarray(ref.qdot, np.float64)
    n = int(np.floor((t[-1] - t[0]) / dt * (1 + 1e-12))) + 1
    grid = t[0] + np.arange(n) * dt
    dtype = jnp.asarray(ref.t).dtype

    def interp(a):
        return jnp.asarray(np.stack([np.interp(grid, t, a[:, k]) for k in range(3)], -1), dtype)

    return Reference(jnp.asarray(grid, dtype), interp(q), interp(qdot))


# ---------------------------------------------------------------------------------------------
# leg space


@jax.jit
def leg_reference(ref: Reference, p: Params):
    """Actuator displacement reference and its rate (model.md 7), vmapped over the samples.

    r_i(t) = l_i(q_ref(t)) - L_min,   rdot = J(q_ref) W(q_ref) qdot_ref   (ldot = J omega, Eq. 7).

    Args: ref with q (N, 3) rad, qdot (N, 3) rad/s; p Params.
    Returns: (r (N, 3) m, rdot (N, 3) m/s). The stroke is [0, S]; home is S/2.
    """
    l_min = min_leg_length(p)

    def one(q, qdot):
        rdot = leg_jacobian(q, p) @ (angular_velocity_map(q) @ qdot)
        return leg_lengths(q, p) - l_min, rdot

    return jax.vmap(one)(jnp.asarray(ref.q), jnp.asarray(ref.qdot))


def check_reference(ref: Reference, p: Params, what: str = "reference",
                    dt: float | None = None) -> Reference:
    """Validate a (concrete) reference; raise ``ValueError`` with a clear message, else return it.

    Rejects: wrong shapes (t (N,), q and qdot (N, 3), N >= 1); NaN/inf in t, q or qdot (names the
    field, first sample and time); non-increasing t (names the first offending index and times);
    with ``dt`` (the control period, s): samples spaced other than dt, since the rollout takes one
    reference sample per control tick (a reference every 0.1 s would run as 1 ms of physics per
    sample; the message names the spacing and :func:`resample`); any leg leaving [0, S] (via
    :func:`ups3s_jax.kinematics.check_stroke`: names the leg, the time, the displacement and the
    excess).
    """
    t = np.asarray(ref.t)
    q = np.asarray(ref.q)
    qdot = np.asarray(ref.qdot)
    n = t.shape[0] if t.ndim == 1 else -1
    if t.ndim != 1 or n < 1:
        raise ValueError(f"{what}: t must be a non-empty 1-D array (N,), got shape {t.shape}")
    for name, arr in (("q", q), ("qdot", qdot)):
        if arr.shape != (n, 3):
            raise ValueError(f"{what}: {name} must have shape (N, 3) = ({n}, 3), got {arr.shape}")
    for name, arr in (("t", t), ("q", q), ("qdot", qdot)):
        bad = ~np.isfinite(arr)
        if bad.any():
            k = int(np.argwhere(bad)[0][0])
            tk = f"t = {t[k]:.4f} s" if np.isfinite(t[k]) else "t non-finite"
            raise ValueError(f"{what}: {name} has {int(bad.sum())} non-finite (NaN/inf) "
                             f"value(s); the first at sample {k} ({tk})")
    if n > 1:
        steps = np.diff(t)
        if np.any(steps <= 0):
            k = int(np.argmax(steps <= 0))
            raise ValueError(f"{what}: t must be strictly increasing, but t[{k + 1}] = "
                             f"{t[k + 1]:.6g} s <= t[{k}] = {t[k]:.6g} s")
        if dt is not None:
            # the times' own round-off (float32 t: ~1e-6 s at 20 s) is not a wrong spacing
            tol = 1e-6 * dt + 8 * np.finfo(t.dtype).eps * float(np.max(np.abs(t)))
            off = np.abs(steps - dt) > tol
            if np.any(off):
                k = int(np.argmax(off))
                raise ValueError(
                    f"{what}: sampled every {np.median(steps):.6g} s (t[{k + 1}] - t[{k}] = "
                    f"{steps[k]:.6g} s), but the rollout takes one reference sample per control "
                    f"period dt = {dt:g} s: its {n} samples would run as {n * dt:.6g} s of "
                    f"physics labelled {t[-1] - t[0] + np.median(steps):.6g} s. Resample it "
                    f"first: ups3s_jax.references.resample(reference, {dt:g})")
    r, _ = leg_reference(Reference(jnp.asarray(t), jnp.asarray(q), jnp.asarray(qdot)), p)
    check_stroke(np.asarray(r), t, p, what=what)
    return ref
