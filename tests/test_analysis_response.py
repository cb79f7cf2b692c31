"""Step metrics on known first- and second-order responses, and the H1 FRF estimator on a
linear test plant against its exact transfer function (docs/analysis.md sections 4-5)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ups3s_jax.analysis.response import (dynamic_stiffness_model, fit_impedance, frf_h1,
                                         identify_dynamic_stiffness, multisine, step_metrics)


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

    @jax.jit
    def simulate(u):
        """The plant in JAX (lax.scan over the difference equation, float64)."""
        def tick(c, uk):
            y1, y2, u1, u2 = c
            y = -a1 * y1 - a2 * y2 + b0 * u1 + b1 * u2
            return (y, y1, uk, u1), y

        z = jnp.zeros((), u.dtype)
        return jax.lax.scan(tick, (z, z, z, z), u)[1]

    def plant(u):
        return np.asarray(simulate(jnp.asarray(u)))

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


def test_identify_dynamic_stiffness_recovers_the_servo_impedance():
    """Synthetic dynamic stiffnesses of the servo model (dynamic_stiffness_model): a leaky
    integral stiffness (k_i 2e7 N m/(rad s), leak 0.11 1/s: static 1.8e8 N m/rad) on the oil's
    1e6 N m/rad, friction 1.6e4 N m s/rad and inertia 15 kg m^2, as the impedance laws realise
    it; and with a double integral (a PID). The fit recovers every parameter; the K-and-C
    reading gets the static value right but its C (negative: the stiffness falls with
    frequency) describes K(jw) only far below the leak's corner."""
    f = np.concatenate([[0.0], np.logspace(-3, np.log10(400.0), 400)])
    h = 15.0
    true = (0.11, 0.0, 2e7, 1e6, 1.6e4)
    k = dynamic_stiffness_model(f, *true, h)
    ds = identify_dynamic_stiffness(f, k, h)
    assert ds.static_stiffness == pytest.approx(1e6 + 2e7 / 0.11, rel=1e-12)
    assert ds.integral_stiffness == 0.0
    assert ds.low_frequency_damping < 0            # Im K ~ -(k_i / a^2) w at w << a
    assert 1e-3 < ds.kc_band_hz < 0.11 / (2 * np.pi)
    got = ds.model
    np.testing.assert_allclose([got.leak, got.k_i, got.k_inf, got.c], [0.11, 2e7, 1e6, 1.6e4],
                               rtol=1e-5)
    assert abs(got.k_ii) < 1e-3 * 2e7 and got.err_fit < 1e-6 and got.err_20hz < 1e-6
    assert got.static == pytest.approx(ds.static_stiffness, rel=1e-4)
    pid = (0.11, 1.7e8, 1.2e7, 1e6, 1.6e4)
    ds2 = identify_dynamic_stiffness(f[1:], dynamic_stiffness_model(f[1:], *pid, h), h)
    assert ds2.static_stiffness == np.inf and ds2.model.static == np.inf
    assert ds2.integral_stiffness == pytest.approx(1.7e8 / 0.11, rel=1e-2)
    np.testing.assert_allclose(ds2.model[:5], pid, rtol=1e-5)
    # a plain spring-damper is described by the K-and-C reading at every frequency
    jw = 1j * 2 * np.pi * f
    ds3 = identify_dynamic_stiffness(f, 5e5 + 300.0 * jw + h * jw**2, h)
    assert ds3.static_stiffness == pytest.approx(5e5)
    assert ds3.low_frequency_damping == pytest.approx(300.0, rel=1e-9)
    assert ds3.kc_band_hz == pytest.approx(f[-1])
