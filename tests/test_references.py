"""Tests of ups3s_jax.references: generators, analytic rates, leg references, validation."""

import jax

jax.config.update("jax_enable_x64", True)

import math
import re

import jax.numpy as jnp
import numpy as np
import pytest

from ups3s_jax.kinematics import actuator_displacement
from ups3s_jax.params import default_params
from ups3s_jax.references import (Reference, check_reference, chirp_motion, jonswap_spectrum,
                                  leg_reference, paper_motion, reference_from_function,
                                  sea_state_components, sea_state_motion, sine_motion,
                                  smoothed_step)

P = default_params()
# sample times that avoid the kinks of the step's clip (exactly t_step and t_step + rise)
T = np.linspace(0.0, 3.0, 101) + 0.0013  # one shape (101) for all tests: fewer compiles

GENERATORS = {
    "paper": lambda t: paper_motion(t),
    "paper_yaw0": lambda t: paper_motion(t, yaw=0.1),
    "sine": lambda t: sine_motion(t, [[0.05, 0.04, 0.01], [0.02, 0.0, 0.0]],
                                  [[0.3, 0.5, 0.7], [1.1, 1.0, 1.0]],
                                  phase=[[0.1, 0.2, 0.3], [0.0, 1.0, 2.0]]),
    "chirp_default_T": lambda t: chirp_motion(t),
    "chirp": lambda t: chirp_motion(t, (0.05, 0.03, 0.0), 0.1, 2.0, duration=2.5, t_start=0.2,
                                    phase=(0.0, math.pi / 2, 0.0)),
    "step": lambda t: smoothed_step(t, (0.05, -0.03, 0.02), t_step=0.5, rise_time=0.8),
    "sea": lambda t: sea_state_motion(t, jax.random.key(3)),
    "sea_pm": lambda t: sea_state_motion(t, jax.random.key(4), gamma=1.0, roll_rms=None,
                                         pitch_rms=0.02, n_components=32),
    "from_function": lambda t: reference_from_function(
        t, lambda s: jnp.stack([0.1 * jnp.sin(s), 0.05 * s**2, jnp.cos(s)])),
}


@pytest.mark.parametrize("name", list(GENERATORS))
def test_qdot_matches_autodiff_and_finite_difference(name):
    gen = GENERATORS[name]
    ref = gen(T)
    assert ref.q.shape == (T.shape[0], 3) and ref.qdot.shape == (T.shape[0], 3)
    # each sample depends only on its own time, so a jvp with tangent ones is dq/dt per sample;
    # both sides are analytic in float64: agreement to round-off (1e-11 rad/s, qdot ~ 0.1-1)
    _, dq = jax.jvp(lambda t: gen(t).q, (T,), (np.ones_like(T),))
    np.testing.assert_allclose(ref.qdot, dq, rtol=0, atol=1e-11)
    # central difference, h = 1e-5 s: truncation h^2/6 |q'''| <= 1e-10 * (2 pi f)^3 A ~ 1e-9,
    # round-off 1e-16 / 1e-5 = 1e-11; tolerance 1e-8 rad/s
    h = 1e-5
    if name == "chirp_default_T":  # the default duration is t[-1]: keep it fixed
        gen = lambda t: chirp_motion(t, duration=T[-1])  # noqa: E731
    fd = (np.asarray(gen(T + h).q) - np.asarray(gen(T - h).q)) / (2 * h)
    np.testing.assert_allclose(ref.qdot, fd, rtol=0, atol=1e-8)


@pytest.mark.parametrize("name", ["paper", "sine", "chirp", "step", "sea"])
def test_float32_in_float32_out(name):
    ref = GENERATORS[name](T.astype(np.float32))
    assert ref.t.dtype == ref.q.dtype == ref.qdot.dtype == jnp.float32
    ref64 = GENERATORS[name](T)
    # float32 eps 1.2e-7 times arguments up to ~2 pi f t ~ 20 rad: 1e-5 rad is ample
    np.testing.assert_allclose(ref.q, ref64.q, atol=1e-5)


def test_paper_motion_values_by_hand():
    ref = paper_motion(np.array([0.0, 2.5]))
    two_pi = 2 * math.pi
    np.testing.assert_allclose(ref.q[0], [0.0, 0.0, math.pi / 6], atol=1e-15)
    np.testing.assert_allclose(
        ref.qdot[0], [0.1222 * 0.1 * two_pi + 0.03487 * 0.4 * two_pi,
                      0.0873 * 0.1 * two_pi + 0.05234 * 0.25 * two_pi, 0.0], atol=1e-14)
    # t = 2.5 s: sin(pi/2) = 1, sin(2 pi) = 0, sin(5 pi / 4) = -1/sqrt(2)
    np.testing.assert_allclose(ref.q[1], [0.1222, 0.0873 - 0.05234 / math.sqrt(2), math.pi / 6],
                               atol=1e-14)


def test_smoothed_step_is_c2_and_reaches_target():
    t = np.linspace(0.0, 2.0, 2001)
    ref = smoothed_step(t, (0.1, 0.0, -0.05), t_step=0.5, rise_time=0.5)
    np.testing.assert_allclose(ref.q[0], [0.0, 0.0, math.pi / 6], atol=1e-15)
    np.testing.assert_allclose(ref.q[-1], [0.1, 0.0, math.pi / 6 - 0.05], atol=1e-15)
    # peak rate 1.875 step / rise at the midpoint (t = 0.75 s, sample 750)
    np.testing.assert_allclose(ref.qdot[750, 0], 1.875 * 0.1 / 0.5, rtol=1e-12)
    # second derivative (by autodiff of qdot in t) is continuous: ~0 at both ends of the ramp
    qddot = jax.vmap(jax.grad(lambda s: smoothed_step(s[None], (0.1, 0, 0), 0.5, 0.5).qdot[0, 0]))
    acc = qddot(np.array([0.5 + 1e-9, 1.0 - 1e-9]))
    # quintic: step 60 tau (1-tau)(1-2tau) / rise^2 ~ 5e-8 at tau = 2e-9; a C^1-only (cubic)
    # ramp would give step 6 / rise^2 = 2.4 rad/s^2 here
    np.testing.assert_allclose(acc, 0.0, atol=1e-6)


def test_paper_motion_within_stroke_and_scaled_rejected():
    # one full period (20 s) at 5 Hz: 12 samples per period of the fastest (0.4 Hz) harmonic;
    # the x5 case leaves the stroke by up to 0.09 m, far more than the sampling can hide
    t = np.linspace(0.0, 20.0, 101)
    ref = paper_motion(t)
    assert check_reference(ref, P) is ref
    scale = np.array([5.0, 5.0, 1.0])
    big = Reference(ref.t, np.asarray(ref.q) * scale, np.asarray(ref.qdot) * scale)
    x1 = np.asarray(jax.jit(jax.vmap(lambda q: actuator_displacement(q, P)))(big.q))
    bad = (x1 < 0) | (x1 > float(P.stroke))
    k, leg = np.argwhere(bad)[0]
    with pytest.raises(ValueError) as err:
        check_reference(big, P)
    msg = str(err.value)
    assert f"leg {leg + 1}" in msg and f"t = {float(t[k]):.4f} s" in msg, msg
    assert re.search(r"\d\.\d+ m (below 0|above the stroke)", msg), msg


def test_check_reference_rejects_nan_and_non_increasing_time():
    ref = Reference(*(np.array(x) for x in paper_motion(np.linspace(0.0, 1.0, 11))))
    q = ref.q.copy()
    q[4, 1] = np.nan
    with pytest.raises(ValueError, match=r"q has 1 non-finite.*sample 4 \(t = 0.4000 s\)"):
        check_reference(ref._replace(q=q), P)
    qdot = ref.qdot.copy()
    qdot[2, 0] = np.inf
    with pytest.raises(ValueError, match="qdot has 1 non-finite"):
        check_reference(ref._replace(qdot=qdot), P)
    t = ref.t.copy()
    t[6] = t[5]
    with pytest.raises(ValueError, match=r"strictly increasing.*t\[6\]"):
        check_reference(ref._replace(t=t), P)
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        check_reference(ref._replace(q=ref.q[:, :2]), P)


def test_leg_reference_rate_is_derivative_of_displacement():
    t = T
    h = 1e-6
    for gen in (GENERATORS["paper"], GENERATORS["sea"], GENERATORS["chirp"]):
        r, rdot = leg_reference(gen(t), P)
        assert r.shape == rdot.shape == (T.shape[0], 3)
        rp = np.asarray(leg_reference(gen(t + h), P)[0])
        rm = np.asarray(leg_reference(gen(t - h), P)[0])
        # truncation h^2/6 |r'''| ~ 1e-13, round-off 1e-16 / 1e-6 = 1e-10: tolerance 1e-9 m/s
        np.testing.assert_allclose(rdot, (rp - rm) / (2 * h), rtol=0, atol=1e-9)
    # home is mid-stroke: r = S/2 at t = 0 for the paper motion
    r, _ = leg_reference(paper_motion(np.zeros(1)), P)
    np.testing.assert_allclose(r[0], float(P.stroke) / 2, atol=1e-12)


def test_sea_state_reproducible_and_key_dependent():
    t = np.linspace(0.0, 60.0, 101)
    def sea(seed):
        return Reference(*(np.asarray(x) for x in sea_state_motion(t, jax.random.key(seed))))
    a, b, c = sea(7), sea(7), sea(8)
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(a.qdot, b.qdot)
    assert np.max(np.abs(a.q[:, :2] - c.q[:, :2])) > 0.02  # ~ 2 x RMS 0.04 rad apart
    np.testing.assert_array_equal(a.q[:, 2], math.pi / 6)
    np.testing.assert_array_equal(a.qdot[:, 2], 0.0)
    # roll and pitch are independent realisations, not copies
    assert abs(np.corrcoef(a.q[:, 0], a.q[:, 1])[0, 1]) < 0.9
    # float32 and float64 draw the same phases for the same key
    a32 = sea_state_motion(t.astype(np.float32), jax.random.key(7))
    np.testing.assert_allclose(a32.q, a.q, atol=1e-5)  # float32 phase arguments up to ~150 rad
    check_reference(a, P)  # the defaults stay within the stroke


def test_sea_state_rms_matches_request():
    roll_rms, pitch_rms = 0.05, 0.02
    comp = sea_state_components(jax.random.key(11), roll_rms=roll_rms, pitch_rms=pitch_rms)
    # theoretical RMS sqrt(sum a^2 / 2) is exact by construction
    np.testing.assert_allclose(np.sqrt(np.sum(np.asarray(comp.amplitude) ** 2, axis=1) / 2),
                               [roll_rms, pitch_rms], rtol=1e-12)
    # time RMS over one repetition period 2 pi / d_omega (204.8 s): the difference-frequency
    # cross terms vanish; the remaining sum-frequency terms left a spread of 0.17 % (max 0.9 %)
    # over 200 keys, so 2 % is a safe bound for any key
    period = 2 * math.pi / float(comp.omega[1] - comp.omega[0])
    t = np.arange(0.0, period, 0.05)
    ref = sea_state_motion(t, jax.random.key(11), roll_rms=roll_rms, pitch_rms=pitch_rms)
    rms = np.sqrt(np.mean(np.asarray(ref.q)[:, :2] ** 2, axis=0))
    np.testing.assert_allclose(rms, [roll_rms, pitch_rms], rtol=0.02)


def test_jonswap_spectrum_integral_and_peak():
    w = np.linspace(0.05, 20.0, 200001)
    hs, tp = 2.5, 9.0
    for gamma, tol in ((1.0, 1e-4), (3.3, 0.01)):
        s = np.asarray(jonswap_spectrum(w, hs, tp, gamma))
        # m0 = Hs^2 / 16: exact for Pierson-Moskowitz (tail beyond the grid < 1e-5 of it);
        # the JONSWAP normalisation 1 - 0.287 ln(gamma) is an approximation (0.24 % here)
        np.testing.assert_allclose(np.trapezoid(s, w), hs**2 / 16, rtol=tol)
        # the peak is at wp = 2 pi / Tp (grid spacing 1e-4 rad/s)
        np.testing.assert_allclose(w[np.argmax(s)], 2 * math.pi / tp, atol=2e-4)


def test_generators_jit():
    t = np.linspace(0.0, 1.0, 11)
    f = jax.jit(lambda t, key: sea_state_motion(t, key).q + paper_motion(t).q
                + chirp_motion(t).q + smoothed_step(t, jnp.ones(3) * 0.01).q)
    assert jnp.all(jnp.isfinite(f(t, jax.random.key(0))))
