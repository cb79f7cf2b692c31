"""Tests of ups3s_jax.sensors: quantisation, noise, ideal config, filtered-derivative velocity."""

import jax

jax.config.update("jax_enable_x64", True)

import math

import jax.numpy as jnp
import numpy as np
import pytest

from ups3s_jax.sensors import (SensorConfig, derivative_filter, derivative_filter_gain,
                               derivative_filter_init, derivative_filter_step, measure_attitude,
                               measure_displacement, quantize)

N = 60000  # noise samples: relative standard error of a std estimate 1/sqrt(2N) = 0.29 %
KEY = jax.random.key(2024)


def test_defaults_follow_spec():
    cfg = SensorConfig()
    assert cfg.displacement_resolution == pytest.approx(0.0002 * 0.45)  # 0.02 % of stroke
    assert cfg.displacement_noise_std == pytest.approx(0.0002 * 0.45 / 3)
    assert cfg.inclinometer_noise_std == pytest.approx(1.67e-3 / 3)
    assert cfg.velocity_filter_cutoff_hz == 50.0
    ideal = SensorConfig.ideal()
    assert ideal[:4] == (0.0, 0.0, 0.0, 0.0)
    # a pytree: five leaves, and it passes through jit
    assert len(jax.tree_util.tree_leaves(cfg)) == 5


def test_quantisation_error_bounded_by_half_step_and_on_grid():
    step = SensorConfig().displacement_resolution
    x = np.random.default_rng(0).uniform(0.0, 0.45, size=(1000, 3))
    cfg = SensorConfig()._replace(displacement_noise_std=0.0)
    xm = np.asarray(measure_displacement(x, KEY, cfg))
    # half a step plus float64 round-off of x / step * step (~ 1e-16 * 0.45)
    assert np.max(np.abs(xm - x)) <= step / 2 + 1e-15
    np.testing.assert_allclose(xm / step, np.round(xm / step), atol=1e-9)
    # the errors fill the whole +-step/2 band (uniform): max close to step/2
    assert np.max(np.abs(xm - x)) > 0.45 * step


def test_quantisation_is_straight_through():
    cfg = SensorConfig()
    x = jnp.array([0.1, 0.2000001, 0.3])
    g = jax.grad(lambda x: jnp.sum(measure_displacement(x, KEY, cfg) * jnp.arange(1.0, 4.0)))(x)
    np.testing.assert_array_equal(g, [1.0, 2.0, 3.0])
    # step 0 is the identity, with an identity (finite) gradient
    np.testing.assert_array_equal(quantize(x, 0.0), x)
    np.testing.assert_array_equal(jax.grad(lambda x: quantize(x, 0.0).sum())(x), 1.0)


def test_displacement_noise_std_as_configured():
    std = 3e-5
    cfg = SensorConfig()._replace(displacement_resolution=0.0, displacement_noise_std=std)
    x = np.full((N // 3, 3), 0.2)
    e = np.asarray(measure_displacement(x, KEY, cfg)) - 0.2
    # 5 standard errors: std estimate rel. error 1/sqrt(2N), mean std/sqrt(N)
    np.testing.assert_allclose(e.std(), std, rtol=5 / math.sqrt(2 * N))
    assert abs(e.mean()) < 5 * std / math.sqrt(N)
    # independent legs: correlation between legs ~ N(0, 1/sqrt(N/3)) = 0.007
    assert abs(np.corrcoef(e[:, 0], e[:, 1])[0, 1]) < 5 / math.sqrt(N / 3)
    # reproducible for a key, different for another
    np.testing.assert_array_equal(measure_displacement(x, KEY, cfg) - 0.2, e)
    assert not np.array_equal(measure_displacement(x, jax.random.key(1), cfg) - 0.2, e)


def test_noise_then_quantisation_stays_on_grid():
    cfg = SensorConfig()
    x = np.full((N // 3, 3), 0.2)
    xm = np.asarray(measure_displacement(x, KEY, cfg))
    step = cfg.displacement_resolution
    np.testing.assert_allclose(xm / step, np.round(xm / step), atol=1e-9)
    # noise std 1/3 step spreads readings over several levels; total error std is
    # sqrt(std^2 + step^2/12) = 3.9e-5 m within 10 % (the uniform-quantisation-noise model is
    # only approximate when the noise std is below a step)
    np.testing.assert_allclose((xm - 0.2).std(), math.sqrt(3e-5**2 + step**2 / 12), rtol=0.1)


def test_inclinometer_noise_on_roll_and_pitch_only():
    cfg = SensorConfig()
    q = np.broadcast_to(np.array([0.01, -0.02, math.pi / 6]), (N // 3, 3))
    qm = np.asarray(measure_attitude(q, KEY, cfg))
    np.testing.assert_array_equal(qm[:, 2], math.pi / 6)  # inclinometers do not see yaw
    e = qm[:, :2] - np.array([0.01, -0.02])  # 2 N / 3 samples
    np.testing.assert_allclose(e.std(), 1.67e-3 / 3, rtol=5 / math.sqrt(4 * N / 3))
    assert np.all(np.abs(e.mean(0)) < 5 * (1.67e-3 / 3) / math.sqrt(N / 3))


def test_ideal_config_is_exact_and_key_none_is_noiseless():
    x = jnp.array([[0.0, 0.123456789, 0.45], [0.2, 0.2, 0.2]])
    q = jnp.array([0.0123, -0.0456, 0.5236])
    ideal = SensorConfig.ideal()
    np.testing.assert_array_equal(measure_displacement(x, KEY, ideal), x)
    np.testing.assert_array_equal(measure_attitude(q, KEY, ideal), q)
    # key=None: no noise, but quantisation still applies with the default resolution
    np.testing.assert_array_equal(measure_attitude(q, None, SensorConfig()), q)
    xm = measure_displacement(x, None, SensorConfig())
    assert np.max(np.abs(np.asarray(xm) - np.asarray(x))) <= 4.5e-5 + 1e-15


def test_measurements_jit_with_config_as_pytree():
    f = jax.jit(lambda x, k, c: measure_displacement(x, k, c))
    x = jnp.linspace(0.0, 0.45, 3)
    np.testing.assert_array_equal(f(x, KEY, SensorConfig.ideal()), x)
    np.testing.assert_array_equal(f(x, KEY, SensorConfig()), measure_displacement(x, KEY))
    np.testing.assert_array_equal(measure_displacement(x.astype(jnp.float32), KEY).dtype,
                                  jnp.float32)


DT = 1e-3  # the control rate, 1 kHz


def test_derivative_filter_recovers_ramp_slope():
    slope = np.array([0.05, -0.02, 0.0])
    t = np.arange(300) * DT
    xs = 0.2 + t[:, None] * slope
    v = np.asarray(derivative_filter(xs, DT, 50.0, x0=xs[0] - slope * DT))
    # backward difference is exact on a ramp, the low-pass has unity DC gain: the error decays
    # as a^k, a = exp(-2 pi 50 / 1000) = 0.73; after 200 steps a^200 = 5e-28, so round-off rules
    np.testing.assert_allclose(v[200:], np.broadcast_to(slope, v[200:].shape), atol=1e-10)
    # first step: v_1 = (1 - a) slope
    a = math.exp(-2 * math.pi * 50.0 * DT)
    np.testing.assert_allclose(v[0], (1 - a) * slope, atol=1e-12)
    # the single-step form agrees with the scan
    s = derivative_filter_init(xs[0] - slope * DT)
    s, v0 = derivative_filter_step(s, xs[0], DT, 50.0)
    np.testing.assert_allclose(v0, v[0], atol=1e-15)


def _steady_state_gain(f_hz, cutoff_hz, n_steps=1000, fit_from=500):
    t = np.arange(n_steps) * DT
    xs = 0.01 * np.sin(2 * math.pi * f_hz * t)
    v = np.asarray(derivative_filter(jnp.asarray(xs[:, None]), DT, cutoff_hz))[:, 0]
    # least-squares fit v = c cos + s sin over a whole number of periods after the transient
    tt = t[fit_from:]
    basis = np.stack([np.cos(2 * math.pi * f_hz * tt), np.sin(2 * math.pi * f_hz * tt)], 1)
    coef, *_ = np.linalg.lstsq(basis, v[fit_from:], rcond=None)
    return np.hypot(*coef) / (0.01 * 2 * math.pi * f_hz)


def test_derivative_filter_gain_at_cutoff():
    g = _steady_state_gain(50.0, 50.0)
    # exact discrete gain: the transient a^500 ~ 1e-68 is gone and the fit spans 25 periods,
    # so the simulated and analytic gains agree to round-off
    np.testing.assert_allclose(g, derivative_filter_gain(50.0, DT, 50.0), rtol=1e-9)
    # and that is the continuous -3 dB point, 1/sqrt(2), to within the discretisation
    # (backward difference sinc(w dt / 2) and pole matching partly cancel: 2e-5 at 1 kHz)
    np.testing.assert_allclose(g, 1 / math.sqrt(2), rtol=1e-4)
    # well below the cutoff the estimate is the derivative (|1/(1 + j f/fc)| = 0.9998 at 1 Hz)
    np.testing.assert_allclose(_steady_state_gain(1.0, 50.0), 1 / math.hypot(1, 1 / 50),
                               rtol=1e-3)


def test_infinite_cutoff_is_backward_difference():
    xs = jnp.asarray(np.random.default_rng(1).normal(size=(20, 3)))
    v = np.asarray(derivative_filter(xs, DT, math.inf))
    np.testing.assert_allclose(v[1:], np.diff(np.asarray(xs), axis=0) / DT, rtol=1e-12)
    np.testing.assert_array_equal(v[0], 0.0)
