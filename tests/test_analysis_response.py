"""Step metrics on known first- and second-order responses, and the H1 FRF estimator on a
linear test plant against its exact transfer function (docs/analysis.md sections 4-5)."""

import numpy as np
import pytest

from ups3s_jax.analysis.response import fit_impedance, frf_h1, multisine, step_metrics


def test_step_metrics_first_order():
    tau = 0.05
    t = np.linspace(0, 1.0, 20001)
    y = 2.0 * (1 - np.exp(-t / tau))
    m = step_metrics(t, y, y_final=2.0, target=2.0)
    assert m.rise_time == pytest.approx(tau * np.log(9), rel=1e-3)
    assert m.settling_time == pytest.approx(tau * np.log(50), rel=1e-3)
    assert m.overshoot == 0.0 and m.steady_state_error == 0.0


def test_step_metrics_second_order_and_steady_state_error():
    zeta, wn = 0.3, 2 * np.pi * 2.0
    wd = wn * np.sqrt(1 - zeta**2)
    t = np.linspace(0, 6.0, 60001)
    t_step = 0.5
    tau = np.clip(t - t_step, 0, None)
    gain = 0.9                      # a loop that stops 10 % short of its target
    y = gain * (1 - np.exp(-zeta * wn * tau) * (np.cos(wd * tau) + zeta / np.sqrt(1 - zeta**2)
                                                 * np.sin(wd * tau)))
    m = step_metrics(t, y, t_step=t_step, y_final=gain, target=1.0)
    assert m.overshoot == pytest.approx(np.exp(-np.pi * zeta / np.sqrt(1 - zeta**2)), rel=1e-4)
    assert m.peak_time == pytest.approx(np.pi / wd, abs=2e-4)
    assert m.steady_state_error == pytest.approx(0.1, rel=1e-9)
    # 2 % settling of the envelope: between the envelope bound and one half period less
    env = -np.log(0.02 * np.sqrt(1 - zeta**2)) / (zeta * wn)
    assert env - np.pi / wd < m.settling_time <= env


def test_frf_h1_recovers_a_linear_plant():
    """A discrete second-order plant (a 5 Hz resonance, zeta 0.2) driven by white noise and by a
    multisine: H1 equals the exact transfer function, coherence 1 (no noise)."""
    fs = 1000.0
    wn, zeta = 2 * np.pi * 5.0, 0.2
    r = np.exp(-zeta * wn / fs)
    th = wn * np.sqrt(1 - zeta**2) / fs
    a1, a2 = -2 * r * np.cos(th), r * r
    b0, b1 = 0.3, 0.2

    def plant(u):
        y = np.zeros_like(u)
        for k in range(2, len(u)):
            y[k] = -a1 * y[k - 1] - a2 * y[k - 2] + b0 * u[k - 1] + b1 * u[k - 2]
        return y

    def exact(f):
        z = np.exp(1j * 2 * np.pi * f / fs)
        return (b0 * z**-1 + b1 * z**-2) / (1 + a1 * z**-1 + a2 * z**-2)

    u = np.random.default_rng(1).standard_normal(2**17)
    f, h, coh = frf_h1(u, plant(u), fs, nperseg=4096)
    band = (f > 1) & (f < 100)
    np.testing.assert_allclose(h[band], exact(f[band]), rtol=0.03, atol=0.003 * abs(
        exact(5.0)))
    assert np.min(coh[band]) > 0.97
    # periodic multisine, boxcar segments of one period: exact at the excited bins
    n_p = 2000
    x, _, fk = multisine(n_p, fs, 1.0, 40.0, 1.0, periods=6)
    y = plant(x)
    f2, h2, coh2 = frf_h1(x[n_p:], y[n_p:], fs, nperseg=n_p, overlap=0.0, window="boxcar")
    idx = np.searchsorted(f2, fk)
    np.testing.assert_allclose(h2[idx], exact(fk), rtol=1e-4)   # first period discarded
    assert np.min(coh2[idx]) > 1 - 1e-9


def test_fit_impedance_recovers_a_spring_damper():
    h, c, k = 15.0, 300.0, 2e5
    t = np.linspace(0, 1.0, 10001)
    tau = np.where(t > 0.1, 100.0, 0.0)
    q = np.zeros_like(t)
    qd = np.zeros_like(t)
    dt = t[1] - t[0]
    for i in range(1, len(t)):      # semi-implicit Euler, fine step
        qd[i] = qd[i - 1] + dt * (tau[i - 1] - c * qd[i - 1] - k * q[i - 1]) / h
        q[i] = q[i - 1] + dt * qd[i]
    fit = fit_impedance(t, q, qd, tau, h, t_start=0.12)
    assert fit.stiffness == pytest.approx(k, rel=0.02)
    assert fit.damping == pytest.approx(c, rel=0.05)
    assert fit.r2 > 0.99
