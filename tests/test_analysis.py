"""Linear analysis (ups3s_jax.analysis, docs/analysis.md): the linearisation against central
finite differences, the open-loop modes against the locked-valve hand calculation, and the
gradients of the tuner's differentiable quantities against finite differences."""

import dataclasses
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

import ups3s_jax as ups
from ups3s_jax.analysis import (linearize, linearize_loop, locked_valve_modes, modes,
                                plant_trim)
from ups3s_jax.analysis.frequency import (frequency_response, loop_quantities,
                                          yaw_damping_from_closed, yaw_damping_ratio)
from ups3s_jax.analysis.linearize import PLANT_STATES, _reference_sample
from ups3s_jax.control.base import Measurement
from ups3s_jax.integrate import integrate_fixed
from ups3s_jax.plant import (PlantState, plant_rhs, plant_rhs_components, state_arrays,
                             state_components)


def _pid():
    names = getattr(ups.control, "CONTROLLERS")
    return names["pid"](dt=1e-3)


# FD step per plant state: attitude, rate, pressure, spool, spool rate
_H = np.array([1e-7] * 3 + [1e-6] * 3 + [10.0] * 6 + [1e-8] * 3 + [1e-6] * 3)


def _flat(s):
    return jnp.concatenate(list(s))


def _unflat(x):
    return PlantState(*(x[3 * i:3 * i + 3] for i in range(6)))


def _central_jacobian(f, x0, steps):
    cols = []
    for i, h in enumerate(steps):
        e = jnp.zeros_like(x0).at[i].set(h)
        cols.append((np.asarray(f(x0 + e)) - np.asarray(f(x0 - e))) / (2 * h))
    return np.stack(cols, 1)


def _close_columns(a, b, rtol):
    """Each column of a agrees with b's to rtol of the column's largest entry."""
    scale = np.maximum(np.abs(b).max(0), 1e-300)
    return np.max(np.abs(a - b) / scale)


def test_plant_linearization_matches_central_differences():
    p = ups.default_params()
    sys = linearize(p)
    state, u0 = plant_trim(p)
    assert sys.A.shape == (18, 18) and sys.B.shape == (18, 6) and sys.C.shape == (6, 18)
    assert sys.states == PLANT_STATES
    rates = plant_rhs(state, u0, p)
    assert max(float(jnp.abs(r).max()) for r in rates[1:]) < 1e-6    # a trim: at rest

    f_x = jax.jit(lambda x: _flat(plant_rhs(_unflat(x), u0, p)))
    a_fd = _central_jacobian(f_x, _flat(state), _H)
    assert _close_columns(np.asarray(sys.A), a_fd, 1e-5) < 1e-5

    def f_u(w):
        return _flat(plant_rhs(state, w[:3], p, (jnp.zeros(3), w[3:])))

    b_fd = _central_jacobian(jax.jit(f_u), jnp.concatenate([u0, jnp.zeros(3)]),
                             [1e-7] * 3 + [1e-2] * 3)
    assert _close_columns(np.asarray(sys.B), b_fd, 1e-5) < 1e-5


def test_moving_trim_is_stationary_except_the_attitude():
    p = ups.default_params()
    qdot = jnp.array([0.1, 0.0877, 0.0])
    state, u = plant_trim(p, qdot=qdot)
    rates = plant_rhs(state, u, p)
    np.testing.assert_allclose(rates.q, qdot, atol=1e-12)          # W omega = qdot
    assert float(jnp.abs(rates.omega).max()) < 1e-9
    assert float(jnp.abs(rates.pressure_a).max()) < 1e-3           # Pa/s
    assert float(jnp.abs(rates.pressure_b).max()) < 1e-3
    assert float(jnp.abs(state.spool_position).max()) > 0.01       # the valve passes the flow


def test_closed_loop_matches_central_differences_of_the_sampled_loop():
    """The discrete closed loop (exact ZOH of the linearised plant composed with the jacfwd of
    the controller step) against central differences of the *nonlinear* one-tick map: the plant
    integrated over the period by 64 RK4 steps with the command held, then the controller."""
    p = ups.default_params()
    ctrl = _pid()
    # strongly typed float64 gains, as ``ups3s analyze`` builds them (Case.build), so that the
    # end-to-end test below reuses this compiled linearisation
    gains = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), ctrl.default_gains())
    parts = linearize_loop(p, ctrl, gains)
    closed = parts.closed
    n = 18
    xc0 = closed.x0[n:]
    state, _ = plant_trim(p)
    ref = _reference_sample(jnp.zeros(()), state.q, jnp.zeros(3), p)
    _, unravel = ravel_pytree(jax.tree.map(jnp.asarray, ctrl.init(
        Measurement(jnp.zeros(()), closed.y0[:3], closed.y0[3:6]), ref, gains)))

    def tick(z):
        x, xc = _unflat(z[:n]), unravel(z[n:])
        y = jnp.concatenate([ups.actuator_displacement(x.q, p), x.q])
        xc_new, u = ctrl.step(xc, Measurement(jnp.zeros(()), y[:3], y[3:]), ref, gains)
        rhs = lambda s: plant_rhs_components(s, u, p)  # noqa: E731
        x_new = state_arrays(integrate_fixed(rhs, state_components(x), 1e-3, 64))
        return jnp.concatenate([_flat(x_new), ravel_pytree(xc_new)[0]])

    steps = np.concatenate([_H, np.full(closed.A.shape[0] - n, 1e-8)])
    a_fd = _central_jacobian(jax.jit(tick), closed.x0, steps)
    assert _close_columns(np.asarray(closed.A), a_fd, 1e-4) < 1e-4
    # the point is the closed loop's equilibrium (the Newton passes of linearize_loop): the
    # plant at rest under the controller's command, the controller state a fixed point, the
    # PID's integral holding the trim spool offset
    x_star = _unflat(closed.x0[:n])
    rates = plant_rhs(x_star, closed.y0[6:9], p)
    assert float(jnp.abs(rates.omega).max()) < 1e-9
    assert float(jnp.abs(jnp.concatenate([rates.pressure_a, rates.pressure_b])).max()) < 1e-3
    assert float(jnp.abs(rates.spool_position).max()) < 1e-9
    assert float(jnp.abs(rates.spool_velocity).max()) < 1e-6
    np.testing.assert_allclose(np.asarray(tick(closed.x0))[n:], np.asarray(xc0), rtol=0,
                               atol=1e-12 * float(jnp.abs(xc0).max()))
    np.testing.assert_allclose(np.asarray(parts.input_mismatch), 0.0, atol=1e-15)
    np.testing.assert_allclose(np.asarray(closed.y0[6:9]), np.asarray(state.spool_position),
                               rtol=1e-6)


def test_open_loop_modes_match_the_locked_valve_hand_calculation():
    """Without Coulomb friction (whose smoothed slope F_c / v_c at rest is a 7.7e4 N s/m damper,
    docs/analysis.md) the open-loop oscillatory modes are the locked-valve modes: stiffness
    J^T diag(E'(A1^2/V_A + A2^2/V_B)) J against the mass matrix H."""
    p = ups.default_params().replace(coulomb_friction=jnp.zeros(()))
    hand, _ = locked_valve_modes(p)
    osc = [m for m in modes(linearize(p)) if m.s.imag > 1.0 and m.label != "spool"]
    assert len(osc) == 3
    got = np.array(sorted(m.frequency_hz for m in osc))
    np.testing.assert_allclose(got, hand, rtol=2e-3)
    assert 9.5 < hand[0] < 11.0 and 40.0 < hand[1] < 46.0          # ~10 Hz yaw, ~43 Hz
    labels = [m.label for m in sorted(osc, key=lambda m: m.frequency_hz)]
    assert labels[0] == "yaw" and set(labels[1:]) <= {"roll", "pitch", "roll/pitch"}
    assert all(0 < m.damping < 0.1 for m in osc)                  # viscous friction only
    spool = [m for m in modes(linearize(p)) if m.label == "spool"]
    np.testing.assert_allclose([m.frequency_hz for m in spool], 60.0, rtol=1e-6)
    # a stiffer oil raises the hand calculation and the linearisation alike (sqrt E')
    p2 = p.replace(bulk_modulus=jnp.full((), 1.4e9))
    got2 = sorted(m.frequency_hz for m in modes(linearize(p2))
                  if m.s.imag > 1.0 and m.label != "spool")
    np.testing.assert_allclose(got2, locked_valve_modes(p2)[0], rtol=2e-3)
    assert got2[0] / got[0] == pytest.approx(np.sqrt(2.0), rel=1e-2)


def test_frequency_response_against_python_control():
    control = pytest.importorskip("control")
    p = ups.default_params()
    sys = linearize(p).select(inputs=("u1",), outputs=("x1_1", "yaw"))
    f = np.array([0.5, 5.0, 40.0])
    h = np.asarray(frequency_response(sys, f))
    ref = control.ss(np.asarray(sys.A), np.asarray(sys.B), np.asarray(sys.C),
                     np.asarray(sys.D))
    resp = ref(1j * 2 * np.pi * f)                # (outputs, inputs, F)
    np.testing.assert_allclose(h, np.moveaxis(resp, -1, 0), rtol=1e-8)


def test_differentiable_quantities_gradients_match_finite_differences():
    """yaw damping, all-valves gain margin and yaw bandwidth (one linearisation,
    ``loop_quantities``; at the plant trim, ``equilibrium=False``, the tuner's cheap path):
    forward and reverse mode against central differences in kp."""
    p = ups.default_params()
    ctrl = _pid()
    g0 = ctrl.default_gains()

    @jax.jit
    def quantities(kp):
        return loop_quantities(p, ctrl, g0._replace(kp=kp), axis=2, equilibrium=False)

    kp = jnp.asarray(30.0)
    vals = np.asarray(quantities(kp))
    assert 0.05 < vals[0] < 1.0 and vals[1] > 1.0 and 0.1 < vals[2] < 100.0
    grad = np.asarray(jax.jacfwd(quantities)(kp))
    h = 1e-3
    fd = (np.asarray(quantities(kp + h)) - np.asarray(quantities(kp - h))) / (2 * h)
    np.testing.assert_allclose(grad, fd, rtol=1e-4)
    assert np.all(np.abs(grad) > 0)
    # reverse mode through the eigenvalues (the tuner may use either mode), on the loop matrix
    parts = linearize_loop(p, ctrl, g0, equilibrium=False)
    zeta = lambda a: yaw_damping_from_closed(dataclasses.replace(parts.closed, A=a))  # noqa
    direction = jnp.asarray(np.random.default_rng(0).standard_normal(parts.closed.A.shape))
    fwd = jax.jvp(zeta, (parts.closed.A,), (direction,))[1]
    rev = jnp.sum(jax.grad(zeta)(parts.closed.A) * direction)
    np.testing.assert_allclose(float(rev), float(fwd), rtol=1e-8)
    assert float(yaw_damping_ratio(p, ctrl, g0, equilibrium=False)) == pytest.approx(
        float(zeta(parts.closed.A)), rel=1e-12)


def test_ups3s_analyze_end_to_end(tmp_path, capsys):
    """``ups3s analyze`` in-process with short options (the hand-set PID, linear sections only):
    exit status 0, the summary's tables on stdout, every file it lists written, and the
    realised-impedance row of the PID (integral action: infinite static stiffness). A wrong
    case or section is one line naming it and the allowed values, before any computation."""
    from ups3s.cli import main

    out = tmp_path / "analysis"
    rc = main(["analyze", "--cases", "pid hand-set", "--sections", "cases", "--no-rollouts",
               "--out", str(out)])
    captured = capsys.readouterr()
    assert rc == 0
    listed = [line.strip() for line in captured.out.splitlines() if line.startswith("  ")
              and str(out) in line]
    names = {pathlib.Path(x).name for x in listed}
    for name in ("tables.md", "modes_home.md", "analysis.json", "bode_open_loop.png",
                 "bode_open_loop.csv", "bode_closed_loop_roll.png", "bode_closed_loop.csv",
                 "dynamic_stiffness_pid_hand_set_roll.csv"):
        assert name in names
    for x in listed:
        assert pathlib.Path(x).stat().st_size > 0
    assert "| pid hand-set | roll |" in captured.out and "Margins" in captured.out
    assert "analyze [" in captured.err and "tasks" in captured.err      # the progress bar
    res = json.loads((out / "analysis.json").read_text())
    imp = res["cases"]["pid hand-set"]["realised_impedance"]["roll"]
    assert imp["static_stiffness"] == float("inf") and imp["integral_stiffness"] > 0
    gm = res["cases"]["pid hand-set"]["simultaneous_gain_margin"]
    assert 1.5 < gm < 20
    # provenance: the record in analysis.json, and a line in every markdown table naming it
    prov = res["provenance"]
    assert prov["cases"]["pid hand-set"]["gains"] and prov["code_version"]["ups3s"]
    for name in ("tables.md", "modes_home.md"):
        assert "analysis.json's provenance" in (out / name).read_text()
    assert main(["analyze", "--cases", "nonsense", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "'nonsense' is not allowed" in err and "pid hand-set" in err
    assert main(["analyze", "--sections", "cases,bode", "--out", str(out)]) == 1
    assert "'bode' is not allowed" in capsys.readouterr().err
