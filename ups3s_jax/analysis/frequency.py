"""Frequency responses, loop margins and bandwidth of linearised systems (docs/analysis.md
section 3), and the differentiable quantities for the tuner.

Done in JAX by hand rather than with python-control: the systems are small (18 plant states,
~33 in closed loop), a frequency response is one complex solve per frequency
(``C (zI - A)^-1 B + D``, z = e^{j w T}, or jw for a continuous system), and written in JAX it
is differentiable, so the tuner can use margins and bandwidth as constraints; python-control
would add a dependency and stop the gradient. (It is used in one test, when installed, as an
independent check of :func:`frequency_response`.)

Loop broken at the valve input. With the controller's step linearised (``LoopParts``), the
controller maps the measurement y = (x1, attitude) to u: u = K(z) y (+ reference terms), and the
ZOH plant maps u to y: y = P(z) u. The loop transfer at the valve input, in the negative-feedback
convention (closed loop stable iff det(I + L) has no zeros outside the unit circle, given a
stable open loop), is L(z) = -K(z) P(z) (3 x 3). Margins are given two ways:

  loop at a time   l_i(z): the loop broken at valve i with the other two closed,
                   l_i = -(M_ii + M_io (I - M_oo)^-1 M_oi), M = K P; classical gain margin
                   (1/|l_i| at its -180 degree crossing) and phase margin (180 deg + arg l_i at
                   |l_i| = 1) from a dense grid.
  all valves       :func:`gain_margin`: the factor k on all three valve commands at once at
                   which the sampled-data loop loses stability (spectral radius of the closed-
                   loop matrix reaches 1); exact for the linearisation, differentiable.

Differentiable quantities (for tuning constraints; all take (p, controller, gains) and return a
scalar, work under jit / jvp / grad with respect to the gains and the plant parameters;
``equilibrium=False`` linearises at the plant's static trim with the settled controller instead
of the closed loop's own equilibrium: one linearisation instead of the equilibrium's Newton
passes, so a gradient takes fewer second derivatives of the plant; values within ~1e-3 relative
at home, see ``linearize_loop``):

  :func:`yaw_damping_ratio`  damping ratio of the closed-loop yaw mode
  :func:`gain_margin`        simultaneous gain margin (ratio; 20 log10 for dB)
  :func:`bandwidth`          -3 dB bandwidth of reference -> attitude (Hz)
  :func:`loop_quantities`    the three from one linearisation (use it when you need several)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..params import Params
from .linearize import LoopParts, StateSpace, linearize_loop

__all__ = ["frequency_response", "reference_response", "loop_transfer", "loop_at_a_time",
           "classical_margins", "closed_loop_matrix", "spectral_radius", "gain_margin",
           "gain_margin_from_parts", "bandwidth", "bandwidth_from_closed", "yaw_damping_ratio",
           "loop_quantities",
           "yaw_damping_from_closed", "YAW_BAND_HZ"]

YAW_BAND_HZ = (4.0, 30.0)


def frequency_response(sys: StateSpace, freq_hz):
    """Complex frequency response H (F, p, m) of ``sys`` at ``freq_hz`` (F,) Hz:
    C (sI - A)^-1 B + D with s = j 2 pi f (continuous) or z = exp(j 2 pi f dt) (discrete)."""
    f = jnp.asarray(freq_hz)
    w = 2 * jnp.pi * f
    s = jnp.exp(1j * w * sys.dt) if sys.discrete else 1j * w
    n = sys.A.shape[0]
    eye = jnp.eye(n, dtype=jnp.result_type(sys.A.dtype, jnp.complex64))

    def one(si):
        return sys.C @ jnp.linalg.solve(si * eye - sys.A, sys.B.astype(eye.dtype)) + sys.D

    return jax.vmap(one)(s)


def reference_response(closed: StateSpace, freq_hz, outputs=("roll", "pitch", "yaw")):
    """Closed-loop response from the reference attitude to ``outputs`` (F, len(outputs), 3).

    The rollout's reference sample carries q_ref and qdot_ref (leg references follow from them),
    so for a sinusoidal reference q_ref = a e^{j w t}, qdot_ref = j w q_ref: T = H_q + j w H_qdot.
    """
    h = frequency_response(closed.select(outputs=outputs), freq_hz)
    iq = closed.index("inputs", ("q_ref_roll", "q_ref_pitch", "q_ref_yaw"))
    iv = closed.index("inputs", ("qdot_ref_roll", "qdot_ref_pitch", "qdot_ref_yaw"))
    jw = 1j * 2 * jnp.pi * jnp.asarray(freq_hz)
    return h[:, :, jnp.asarray(iq)] + jw[:, None, None] * h[:, :, jnp.asarray(iv)]


def loop_transfer(parts: LoopParts, freq_hz):
    """L = -K P at the valve input, (F, 3, 3) complex (module docstring)."""
    plant = frequency_response(parts.plant_d.select(inputs=("u1", "u2", "u3")), freq_hz)
    ctrl = frequency_response(parts.controller.select(
        inputs=("x1_1", "x1_2", "x1_3", "att_roll", "att_pitch", "att_yaw")), freq_hz)
    return -jnp.einsum("fij,fjk->fik", ctrl, plant)


def loop_at_a_time(L):
    """l_i (F, 3): loop i broken, the other two closed, from L = -K P (F, 3, 3)."""
    m = -L
    out = []
    for i in range(3):
        o = [j for j in range(3) if j != i]
        m_oo = m[:, o][:, :, o]
        m_io = m[:, i, o]
        m_oi = m[:, o, i]
        eye = jnp.eye(2, dtype=m.dtype)
        inner = jnp.linalg.solve(eye - m_oo, m_oi[..., None])[..., 0]
        out.append(-(m[:, i, i] + jnp.sum(m_io * inner, -1)))
    return jnp.stack(out, -1)


def classical_margins(freq_hz, l) -> dict:
    """Gain and phase margin of a SISO loop l (F,) sampled at ascending ``freq_hz`` (numpy).

    Returns dict: gain_margin (ratio, at the lowest frequency where the phase crosses -180 deg
    going down; inf if it never does), gain_margin_db, phase_crossover_hz, phase_margin_deg
    (180 + phase at the lowest |l| = 1 crossing going down; inf if |l| never crosses 1),
    gain_crossover_hz. Linear interpolation between grid points (use a dense grid)."""
    f = np.asarray(freq_hz, float)
    l = np.asarray(l)
    mag = np.abs(l)
    ph = np.unwrap(np.angle(l))
    # bring the low-frequency phase into (-360, 0] degrees
    ph = ph - 2 * np.pi * np.ceil(ph[0] / (2 * np.pi))
    out = dict(gain_margin=np.inf, gain_margin_db=np.inf, phase_crossover_hz=np.nan,
               phase_margin_deg=np.inf, gain_crossover_hz=np.nan)
    for k in range(len(f) - 1):
        for target in (-np.pi, -3 * np.pi):
            if (ph[k] - target) * (ph[k + 1] - target) <= 0 and ph[k] != ph[k + 1]:
                a = (target - ph[k]) / (ph[k + 1] - ph[k])
                g = np.exp(np.log(mag[k]) + a * (np.log(mag[k + 1]) - np.log(mag[k])))
                if not np.isfinite(out["phase_crossover_hz"]):
                    out.update(gain_margin=1 / g, gain_margin_db=-20 * np.log10(g),
                               phase_crossover_hz=float(f[k] + a * (f[k + 1] - f[k])))
        if np.isnan(out["gain_crossover_hz"]) and mag[k] >= 1 > mag[k + 1]:
            a = np.log(mag[k]) / (np.log(mag[k]) - np.log(mag[k + 1]))
            phase = ph[k] + a * (ph[k + 1] - ph[k])
            pm = float(np.degrees(phase + np.pi))
            out.update(phase_margin_deg=pm % 360 if pm > 360 else pm,
                       gain_crossover_hz=float(f[k] + a * (f[k + 1] - f[k])))
    return out


# ---------------------------------------------------------------------------------------------
# simultaneous gain margin


def closed_loop_matrix(parts: LoopParts, k=1.0):
    """The closed-loop matrix with the valve commands scaled by ``k`` (k = 1: the closed loop's
    A)."""
    ad, bd, c = parts.plant_d.A, parts.plant_d.B, parts.plant_d.C
    bdu = bd[:, :3]
    ny = 6
    ac = parts.controller.A
    bcy = parts.controller.B[:, :ny]
    cc = parts.controller.C
    dcy = parts.controller.D[:, :ny]
    return jnp.block([[ad + k * (bdu @ dcy @ c), k * (bdu @ cc)], [bcy @ c, ac]])


def spectral_radius(a):
    """max |eig(a)| (differentiable where the largest-modulus eigenvalue is simple or a
    conjugate pair)."""
    return jnp.max(jnp.abs(jnp.linalg.eigvals(a)))


def gain_margin_from_parts(parts: LoopParts, k_max: float = 1e3, iterations: int = 60):
    """Simultaneous gain margin of a linearised loop: the smallest k > 1 with
    spectral_radius(closed_loop_matrix(parts, k)) = 1 (k_max if none below it), NaN if the
    loop is unstable at k = 1.

    Found by bisection in log k under ``stop_gradient``; the derivative is the implicit one,
    dk/dtheta = -(d rho / d theta) / (d rho / d k), supplied by one Newton step with the slope
    held constant (its value only removes the bisection's last digits).
    """
    sg = jax.lax.stop_gradient
    parts_c = jax.tree.map(sg, parts)

    def rho(k, pts):
        return spectral_radius(closed_loop_matrix(pts, k))

    def excess(logk):
        return rho(jnp.exp(logk), parts_c) - 1.0

    lo, hi = jnp.asarray(0.0), jnp.log(jnp.asarray(k_max))
    stable_hi = excess(hi) < 0

    def body(_, b):
        lo, hi = b
        mid = 0.5 * (lo + hi)
        up = excess(mid) < 0
        return jnp.where(up, mid, lo), jnp.where(up, hi, mid)

    lo, hi = jax.lax.fori_loop(0, iterations, body, (lo, hi))
    k_star = jnp.exp(0.5 * (lo + hi))
    r, slope = jax.jvp(lambda k: rho(k, parts_c), (k_star,), (jnp.ones_like(k_star),))
    k = k_star - (rho(k_star, parts) - 1.0) / sg(slope)
    k = jnp.where(stable_hi, jnp.asarray(k_max, k.dtype), k)
    return jnp.where(rho(1.0, parts_c) < 1.0, k, jnp.nan)


# ---------------------------------------------------------------------------------------------
# bandwidth and yaw damping


def _axis_magnitude2(closed: StateSpace, axis: int, f):
    t = reference_response(closed, jnp.reshape(f, (1,)))[0, axis, axis]
    return jnp.real(t * jnp.conj(t))


def bandwidth_from_closed(closed: StateSpace, axis: int = 0, f_min: float = 0.01,
                          points: int = 400, iterations: int = 40):
    """-3 dB bandwidth (Hz) of reference -> attitude on ``axis`` (0 roll, 1 pitch, 2 yaw): the
    lowest frequency where |T_ii| falls to |T_ii(f_min)| / sqrt(2). Grid (log-spaced from f_min
    to the Nyquist frequency) and bisection under ``stop_gradient``, implicit derivative
    (-(df/dtheta)/(df/dfreq), f = |T|^2 - |T0|^2 / 2) by one Newton step. NaN if |T| never falls
    that low below Nyquist."""
    sg = jax.lax.stop_gradient
    cl = jax.tree.map(sg, closed)
    nyq = 0.5 / closed.dt
    grid = jnp.logspace(jnp.log10(f_min), jnp.log10(0.99 * nyq), points)
    t = reference_response(cl, grid)[:, axis, axis]
    mag2 = jnp.real(t * jnp.conj(t))
    target = 0.5 * mag2[0]
    below = mag2 < target
    idx = jnp.argmax(below)
    found = jnp.any(below)
    lo = jnp.log(grid[jnp.maximum(idx - 1, 0)])
    hi = jnp.log(grid[idx])

    def body(_, b):
        lo, hi = b
        mid = 0.5 * (lo + hi)
        down = _axis_magnitude2(cl, axis, jnp.exp(mid)) < target
        return jnp.where(down, lo, mid), jnp.where(down, mid, hi)

    lo, hi = jax.lax.fori_loop(0, iterations, body, (lo, hi))
    f_star = jnp.exp(0.5 * (lo + hi))

    def resid(f, c):
        return _axis_magnitude2(c, axis, f) - 0.5 * _axis_magnitude2(c, axis, jnp.asarray(f_min))

    _, slope = jax.jvp(lambda f: resid(f, cl), (f_star,), (jnp.ones_like(f_star),))
    f_out = f_star - resid(f_star, closed) / sg(slope)
    return jnp.where(found, f_out, jnp.nan)


def yaw_damping_from_closed(closed: StateSpace, band_hz=YAW_BAND_HZ):
    """Damping ratio of the yaw mode of a linearised closed loop: among the poles with
    natural frequency in ``band_hz`` and Im s > 0, the one with the largest participation of the
    yaw states (yaw, omega_z); zeta = -Re s / |s|, s = log(z) / T. The selection is made under
    ``stop_gradient``; the value is differentiable where that eigenvalue is simple. NaN if no
    oscillatory pole lies in the band."""
    sg = jax.lax.stop_gradient
    a_c = sg(closed.A)
    lam, vec = jnp.linalg.eig(a_c)
    left = jnp.linalg.inv(vec)
    part = jnp.abs(vec * left.T)
    part = part / jnp.sum(part, 0, keepdims=True)
    iy = jnp.asarray(closed.index("states", ("yaw", "omega_z")))
    yaw_share = jnp.sum(part[iy], 0)
    s = jnp.log(lam) / closed.dt if closed.discrete else lam
    f = jnp.abs(s) / (2 * jnp.pi)
    ok = (jnp.imag(s) > 0) & (f >= band_hz[0]) & (f <= band_hz[1])
    score = jnp.where(ok, yaw_share, -1.0)
    chosen = lam[jnp.argmax(score)]
    lam_d = jnp.linalg.eigvals(closed.A)
    sel = lam_d[jnp.argmin(jnp.abs(sg(lam_d) - chosen))]
    s_sel = jnp.log(sel) / closed.dt if closed.discrete else sel
    zeta = -jnp.real(s_sel) / jnp.abs(s_sel)
    return jnp.where(jnp.any(ok), zeta, jnp.nan)


# ---------------------------------------------------------------------------------------------
# (p, controller, gains) entry points for the tuner


def _parts(p: Params, controller, gains, q=None, equilibrium=True):
    return linearize_loop(p, controller, gains, q, equilibrium=equilibrium)


def loop_quantities(p: Params, controller, gains=None, q=None, band_hz=YAW_BAND_HZ,
                    k_max: float = 1e3, axis: int = 0, equilibrium: bool = True):
    """(yaw damping ratio, simultaneous gain margin, bandwidth (Hz) on ``axis``) of the
    linearised sampled-data loop at the static equilibrium at ``q`` (default home), from one
    linearisation (cheaper than the three functions below, which each linearise). A jnp (3,)
    array, differentiable in the gains and in ``p``."""
    gains = controller.default_gains() if gains is None else gains
    parts = _parts(p, controller, gains, q, equilibrium)
    return jnp.stack([yaw_damping_from_closed(parts.closed, band_hz),
                      gain_margin_from_parts(parts, k_max),
                      bandwidth_from_closed(parts.closed, axis)])


def yaw_damping_ratio(p: Params, controller, gains=None, q=None, band_hz=YAW_BAND_HZ,
                      equilibrium: bool = True):
    """Damping ratio (-) of the closed-loop yaw mode (the soft ~10 Hz hydraulic mode in which
    all three legs move together) of ``controller`` with ``gains`` on plant ``p``, linearised at
    the static equilibrium at ``q`` (default home) as a sampled-data loop
    (:func:`linearize_loop`); see :func:`yaw_damping_from_closed`. Differentiable in the gains
    and in ``p`` where the mode's eigenvalue is simple; NaN if no oscillatory pole lies in
    ``band_hz``. Note: at rest the linearisation sees the smoothed Coulomb friction's full slope
    F_c / v_c (docs/analysis.md), which damps the mode more than while the legs move."""
    gains = controller.default_gains() if gains is None else gains
    return yaw_damping_from_closed(_parts(p, controller, gains, q, equilibrium).closed, band_hz)


def gain_margin(p: Params, controller, gains=None, q=None, k_max: float = 1e3,
                equilibrium: bool = True):
    """Simultaneous gain margin (ratio, > 1 for a stable loop; 20 log10 of it in dB) of the
    linearised sampled-data loop at ``q`` (default home): the factor on all three valve commands
    at which it loses stability. See :func:`gain_margin_from_parts`. Differentiable."""
    gains = controller.default_gains() if gains is None else gains
    return gain_margin_from_parts(_parts(p, controller, gains, q, equilibrium), k_max)


def bandwidth(p: Params, controller, gains=None, q=None, axis: int = 0,
              equilibrium: bool = True):
    """-3 dB bandwidth (Hz) of reference attitude -> attitude on ``axis`` (0 roll, 1 pitch,
    2 yaw) of the linearised sampled-data loop at ``q`` (default home). See
    :func:`bandwidth_from_closed`. Differentiable."""
    gains = controller.default_gains() if gains is None else gains
    return bandwidth_from_closed(_parts(p, controller, gains, q, equilibrium).closed, axis)
