"""The PID baseline (docs/model.md section 7): saturation, anti-windup and closed-loop tracking."""

import jax
import jax.numpy as jnp
import numpy as np

import ups3s_jax as ups
from ups3s_jax.control import PID, Measurement, PIDGains, ReferenceSample
from ups3s_jax.metrics import error_summary

P = ups.default_params(jnp.float64)


def _sample(x, r, t=0.0):
    z = jnp.zeros(3)
    return (Measurement(jnp.asarray(t), jnp.asarray(x), z),
            ReferenceSample(jnp.asarray(t), z, z, jnp.asarray(r), z))


def test_output_saturates_and_back_calculation_bounds_the_integral():
    pid = PID(dt=1e-3, antiwindup_time=0.05)
    gains = PIDGains(kp=30.0, ki=400.0, kd=0.0)
    m, r = _sample(jnp.full(3, 0.2), jnp.full(3, 0.3))     # 0.1 m error: kp e = 3 >> 1
    state = pid.init(m, r, gains)
    for _ in range(2000):                                   # 2 s held in saturation
        state, u = pid.step(state, m, r, gains)
    np.testing.assert_allclose(u, 1.0)
    # back-calculation equilibrium: ki e + (1 - (kp e + z)) / T_t = 0
    #   => z = 1 - kp e + T_t ki e = 1 - 3 + 2 = 0 (without it z would grow to ki e t = 80)
    np.testing.assert_allclose(state.integral, 1 - 3.0 + 0.05 * 400 * 0.1, atol=1e-6)


def test_proportional_and_integral_action_signs():
    pid = PID(dt=1e-3)
    gains = PIDGains(kp=30.0, ki=400.0, kd=0.0)
    m, r = _sample(jnp.full(3, 0.2), jnp.full(3, 0.201))
    state = pid.init(m, r, gains)
    state, u1 = pid.step(state, m, r, gains)
    state, u2 = pid.step(state, m, r, gains)
    np.testing.assert_allclose(u1, 30.0 * 0.001, rtol=1e-12)   # z = 0 on the first sample
    assert bool(jnp.all(u2 > u1))                               # the integral adds on
    grads = jax.grad(lambda g: pid.step(state, m, r, g)[1].sum())(gains)
    assert all(bool(jnp.isfinite(v)) for v in grads)


def test_pid_tracks_the_paper_motion_on_the_nominal_plant():
    # Measured with the hand-set gains over 10 s from 1 s on: mean z_c 1.3e-3 rad, peak 2.3e-3 rad,
    # yaw peak 2e-3 rad, peak leg force 0.48 kN. Bounds: 2.5x those, well under the paper's PID
    # (mean 0.01, peak 0.02 rad), and a yaw/force bound that a ~10 Hz yaw limit cycle (~9 kN)
    # breaks.
    traj = ups.simulate(P, "pid", duration=3.0)
    s = error_summary(traj, t_start=1.0)
    assert not bool(traj.diverged)
    assert float(s.zc_mean) < 3.2e-3
    assert float(s.zc_peak) < 6e-3
    assert float(s.err_peak[2]) < 5e-3
    assert float(jnp.max(jnp.abs(traj.actuator_force[1000:]))) < 1.5e3
