"""The NumPy/SciPy peer (benchmarks/numpy_peer.py) against the JAX model (issue: Performance 2).

The peer is an independently written plain-NumPy twin of the plant, PID, reference and equilibrium
start. These tests pin that both compute the same thing:

* RHS at random states (attitude, rates, pressures incl. the cavitation region, spool incl.
  saturation, end stops, leakage, external load): relative 1e-10 (observed ~1e-14).
* equilibrium start: the peer's own Newton solve equals ``plant.initial_state``.
* closed loop, 0.2 s of the paper motion, ideal sensors, the PID, the JAX default RolloutConfig
  (RK4, h = 1 ms / substeps; 2 substeps = 0.5 ms when this was written):
  - peer NumPy RK4 at the same step: same scheme, so only round-off differs: attitude within
    1e-11 rad (observed ~1e-16), pressures within 1e-3 Pa (observed ~3e-8 Pa). Also with
    kd != 0 (the filtered derivative active; the hand-set kd is 0) and a high integral gain that
    takes a chamber into the cavitation region. Anti-windup under saturation: PID step test.
  - peer solve_ivp LSODA at rtol 1e-10: differs from the JAX rollout by the JAX RK4 truncation
    error only. Measured at h = 0.5 ms: JAX at h vs JAX at h/8 differ by 1.18e-9 rad, 1.23 Pa,
    1.3e-8 in u, 4.4e-10 m in x1, and LSODA-1e-10 agrees with JAX at h/8 to 3e-13 rad / 3e-4 Pa.
    Bounds: 5e-9 rad, 5 Pa, 5e-8, 2e-9 m (about 4x the measured differences; RK4's error scales
    as h^4, so a default of 4 substeps would pass with 60x margin).
  - peer LSODA at rtol 1e-6 (``default_atol``): measured 1.8e-9 rad / 2.0 Pa / 2.1e-8 / 7e-10 m
    from the JAX rollout, 1.4e-9 rad from the converged solution. Bounds 10x that: 2e-8 rad,
    20 Pa, 2e-7, 1e-8 m (LSODA's global error is not as predictable as a fixed-step scheme's).
"""

import importlib.util
import json
import math
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ups3s_jax as ups
from ups3s_jax.control import PIDGains
from ups3s_jax.plant import PlantState, initial_state, plant_rhs
from ups3s_jax.rollout import RolloutConfig
from ups3s_jax.sensors import SensorConfig
from ups3s_jax.simulation import simulate

ROOT = pathlib.Path(__file__).resolve().parents[1]
PEER_PATH = ROOT / "benchmarks" / "numpy_peer.py"
# independent check values, provenance in tests/data/mechanism_reference_values.md
REFERENCE = ROOT / "tests" / "data" / "mechanism_reference_values.json"

_spec = importlib.util.spec_from_file_location("numpy_peer", PEER_PATH)
peer = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(peer)

P = ups.default_params(jnp.float64)
PRM = peer.prepare(peer.params_from_jax(P))
DURATION = 0.2
SUBSTEPS = RolloutConfig().substeps      # the JAX default plant step 1 ms / SUBSTEPS
# kd != 0 and a high integral gain: the filtered derivative is active and chamber pressures dip to
# a few kPa (the cavitation region of E(P)). (Gains that saturate the valve on the paper motion
# also cavitate a chamber, and at the default RK4 step the pressure then undershoots zero and runs
# away negative in both implementations; anti-windup is checked by test_pid_step_matches_jax.)
STRESS_GAINS = dict(kp=50.0, ki=6000.0, kd=1.0)


def _jax_state(y):
    return PlantState(*[jnp.asarray(y[i:i + 3]) for i in range(0, 18, 3)])


def _flat(state):
    return np.concatenate([np.asarray(f) for f in state])


# --- standalone -------------------------------------------------------------------------------

def test_peer_module_does_not_import_jax():
    code = ("import sys; sys.path.insert(0, %r); import numpy_peer as m; import numpy as np; "
            "prm = m.default_params(); y = m.equilibrium_state([0, 0, np.pi / 6], prm); "
            "m.rhs(0.0, y, np.zeros(3), prm); m.simulate_rk4(prm, 0.003); "
            "m.simulate_solve_ivp(prm, 0.002); "
            "assert 'jax' not in sys.modules, 'jax imported'" % str(PEER_PATH.parent))
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_params_from_jax_equals_peer_defaults():
    own = peer.default_params()
    conv = peer.params_from_jax(P)
    assert set(own) == set(conv) == set(peer.FIELDS)
    for k in peer.FIELDS:
        np.testing.assert_allclose(conv[k], own[k], rtol=1e-15, atol=0, err_msg=k)
    np.testing.assert_allclose(PRM["_Lmin"], np.asarray(ups.min_leg_length(P)), rtol=1e-15)
    a1, a2 = ups.piston_areas(P)
    np.testing.assert_allclose([PRM["_A1"], PRM["_A2"]], [float(a1), float(a2)], rtol=1e-15)
    # the peer's hand-set PID gains are copied by hand (no JAX import): keep them in step
    from ups3s_jax.control import get_controller
    jg = get_controller("pid").default_gains()
    assert peer.default_pid_gains() == {k: float(getattr(jg, k)) for k in ("kp", "ki", "kd")}


def test_peer_dynamics_matches_reference_values():
    # independent check values (Lagrange formulation, checked against MuJoCo; docs/model.md 3)
    for s in json.loads(REFERENCE.read_text())["states"]:
        q, w, wd = (np.asarray(s[k], float) for k in ("q", "omega", "omegadot"))
        np.testing.assert_allclose(peer.leg_lengths(q, PRM), s["leg_lengths"], atol=1e-9)
        np.testing.assert_allclose(peer.leg_jacobian(q, PRM), s["leg_jacobian"], atol=1e-9)
        h = peer.mass_matrix_and_forces(q, w, PRM)[0]
        np.testing.assert_allclose(h, s["mass_matrix_omega"], atol=1e-9)
        np.testing.assert_allclose(peer.inverse_dynamics(q, w, wd, PRM), s["inverse_dynamics"],
                                   rtol=1e-10, atol=1e-9)


def test_peer_kinematics_matches_jax():
    for q in ([0.0, 0.0, math.pi / 6], [0.13, -0.07, 0.6], [-0.2, 0.18, 0.4]):
        q = np.asarray(q)
        np.testing.assert_allclose(peer.rotation_matrix(q), ups.rotation_matrix(q), atol=1e-15)
        np.testing.assert_allclose(peer.angular_velocity_map(q), ups.angular_velocity_map(q),
                                   atol=1e-15)
        np.testing.assert_allclose(peer.leg_jacobian(q, PRM), ups.leg_jacobian(q, P), atol=1e-14)


# --- RHS --------------------------------------------------------------------------------------

_jit_rhs = jax.jit(plant_rhs)
_jit_initial_state = jax.jit(initial_state)


def _random_states(rng, n, q_spread):
    ys, us = [], []
    for k in range(n):
        q = np.array([0.0, 0.0, math.pi / 6]) + rng.uniform(-q_spread, q_spread, 3)
        w = rng.uniform(-0.5, 0.5, 3)
        if k % 3 == 0:       # cavitation region: E(P) = E' tanh(P / 2e5) far from E'
            pa, pb = rng.uniform(0.0, 6e4, 3), rng.uniform(0.0, 6e4, 3)
        elif k % 3 == 1:     # above supply / around tank (dp of both signs at every land)
            pa, pb = rng.uniform(5e4, 1.5e7, 3), rng.uniform(5e4, 1.5e7, 3)
        else:
            pa, pb = rng.uniform(1e6, 9e6, 3), rng.uniform(1e6, 9e6, 3)
        xv = rng.uniform(-1.2, 1.2, 3) * (1e-3 if k % 4 == 0 else 1.0)   # inside the lap too
        xvd = rng.uniform(-60, 60, 3)
        ys.append(np.concatenate([q, w, pa, pb, xv, xvd]))
        us.append(rng.uniform(-1.6, 1.6, 3))                             # saturates sometimes
    return ys, us


@pytest.mark.parametrize("variant", ["default", "stops_leakage_load"])
def test_rhs_matches_jax_plant_rhs(variant):
    rng = np.random.default_rng(0 if variant == "default" else 1)
    if variant == "default":
        p = P
        q_spread = 0.2
    else:
        # short stroke so that the attitudes below drive legs into both end stops, cross-piston
        # leakage, an external wrench and a lateral centre-of-mass offset
        p = P.replace(stroke=jnp.asarray(0.10), internal_leakage=jnp.asarray(1e-12),
                      external_force=jnp.asarray([30.0, -20.0, -150.0]),
                      external_torque=jnp.asarray([5.0, -8.0, 3.0]),
                      platform_com=jnp.asarray([0.02, -0.01, 0.12]))
        q_spread = 0.15
    prm = peer.prepare(peer.params_from_jax(p))
    ys, us = _random_states(rng, 24, q_spread)
    outside = 0
    for y, u in zip(ys, us):
        x1 = peer.displacement(y, prm)
        outside += int(np.any((x1 < 0) | (x1 > prm["stroke"])))
        mine = peer.rhs(0.0, y, u, prm)
        ref = _flat(_jit_rhs(_jax_state(y), jnp.asarray(u), p))
        for name, sl in (("qdot", slice(0, 3)), ("omegadot", slice(3, 6)),
                         ("dP_A", slice(6, 9)), ("dP_B", slice(9, 12)),
                         ("spool rate", slice(12, 15)), ("spool accel", slice(15, 18))):
            scale = np.max(np.abs(ref[sl]))
            np.testing.assert_allclose(mine[sl], ref[sl], rtol=1e-10, atol=1e-13 * scale,
                                       err_msg=f"{variant} {name} at y = {y}, u = {u}")
    if variant != "default":
        assert outside >= 3, "the end-stop variant should put some legs outside the stroke"


# --- equilibrium ------------------------------------------------------------------------------

@pytest.mark.parametrize("q0", [[0.0, 0.0, math.pi / 6], [0.12, -0.08, math.pi / 6 + 0.05]])
def test_equilibrium_state_matches_jax_initial_state(q0):
    mine = peer.equilibrium_state(q0, PRM)
    ref = _flat(_jit_initial_state(jnp.asarray(q0), P))
    np.testing.assert_allclose(mine[:6], ref[:6], atol=1e-15)
    np.testing.assert_allclose(mine[6:12], ref[6:12], rtol=1e-12)         # pressures
    np.testing.assert_allclose(mine[12:], ref[12:], rtol=1e-9, atol=1e-15)  # spool offset
    # at rest: with the valve input held at the spool offset nothing moves
    rate = peer.rhs(0.0, mine, mine[12:15], PRM)
    np.testing.assert_allclose(rate[3:6], 0, atol=1e-12)
    np.testing.assert_allclose(rate[6:12], 0, atol=1e-6)                   # Pa/s
    np.testing.assert_allclose(rate[15:], 0, atol=1e-12)


# --- PID --------------------------------------------------------------------------------------

def test_pid_step_matches_jax():
    # random references and measurements large enough to saturate the valve half of the time, so
    # the back-calculation anti-windup and the filtered derivative are both exercised
    from ups3s_jax.control import PID
    from ups3s_jax.control.base import Measurement, ReferenceSample
    rng = np.random.default_rng(3)
    gains = dict(kp=80.0, ki=900.0, kd=2.0)
    pid = PID(dt=1e-3)
    jg = _pid_gains(gains)
    x = 0.225 + 1e-3 * rng.standard_normal(3)
    zero = jnp.zeros(3)

    def meas(x):
        return Measurement(jnp.asarray(0.0), jnp.asarray(x), zero)

    def ref(r, rdot):
        return ReferenceSample(jnp.asarray(0.0), zero, zero, jnp.asarray(r), jnp.asarray(rdot))

    r0 = x + 0.0
    jstate = pid.init(meas(x), ref(r0, zero), jg)
    mine = peer.pid_init(x)
    step = jax.jit(pid.step)
    saturated = 0
    for k in range(60):
        x = x + 2e-4 * rng.standard_normal(3)
        r = 0.225 + 0.03 * rng.standard_normal(3)
        rdot = 0.05 * rng.standard_normal(3)
        jstate, ju = step(jstate, meas(x), ref(r, rdot), jg)
        mine, u = peer.pid_step(mine, x, r, rdot, gains)
        saturated += int(np.sum(np.abs(u) >= 1.0))
        np.testing.assert_allclose(u, ju, rtol=1e-13, atol=1e-14)
        np.testing.assert_allclose(mine["integral"], jstate.integral, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(mine["velocity"], jstate.derivative.velocity, rtol=1e-12,
                                   atol=1e-14)
    assert 20 < saturated < 160


def test_peer_reference_matches_jax():
    from ups3s_jax.references import leg_reference, paper_motion
    t = np.arange(0, 3000, 37) * 1e-3
    ref = paper_motion(jnp.asarray(t))
    q, qdot = peer.paper_reference(t)
    np.testing.assert_allclose(q, ref.q, atol=1e-15)
    np.testing.assert_allclose(qdot, ref.qdot, atol=1e-15)
    r, rdot = peer.leg_reference(q, qdot, PRM)
    jr, jrdot = leg_reference(ref, P)
    np.testing.assert_allclose(r, jr, atol=1e-14)
    np.testing.assert_allclose(rdot, jrdot, atol=1e-15)


# --- closed loop ------------------------------------------------------------------------------

def _pid_gains(g):
    return PIDGains(kp=jnp.asarray(g["kp"]), ki=jnp.asarray(g["ki"]), kd=jnp.asarray(g["kd"]))


@pytest.fixture(scope="module")
def jax_runs():
    cfg = RolloutConfig(substeps=SUBSTEPS)
    out = {}
    for name, g in (("default", peer.default_pid_gains()), ("stress", STRESS_GAINS)):
        traj = simulate(P, "pid", gains=_pid_gains(g), duration=DURATION,
                        sensors=SensorConfig.ideal(), config=cfg)
        out[name] = {k: np.asarray(getattr(traj, k)) for k in
                     ("t", "q", "pressure_a", "pressure_b", "valve_input", "displacement")}
    # simulate() starts at rest in equilibrium at q_ref(0) = home
    y0 = _flat(_jit_initial_state(jnp.asarray([0.0, 0.0, math.pi / 6]), P))
    out["y0"] = y0
    return out


def _compare(mine, ref, q_tol, p_tol, u_tol, x_tol):
    assert mine["t"].shape == ref["t"].shape
    np.testing.assert_allclose(mine["t"], ref["t"], atol=1e-15)
    np.testing.assert_allclose(mine["q"], ref["q"], rtol=0, atol=q_tol)
    np.testing.assert_allclose(mine["pressure_a"], ref["pressure_a"], rtol=0, atol=p_tol)
    np.testing.assert_allclose(mine["pressure_b"], ref["pressure_b"], rtol=0, atol=p_tol)
    np.testing.assert_allclose(mine["valve_input"], ref["valve_input"], rtol=0, atol=u_tol)
    np.testing.assert_allclose(mine["displacement"], ref["displacement"], rtol=0, atol=x_tol)


def test_rk4_peer_matches_jax_rollout_same_step(jax_runs):
    ref = jax_runs["default"]
    # the trajectory actually moves (the comparison is not trivially of a resting plant)
    assert np.ptp(ref["q"][:, 0]) > 0.02 and np.ptp(ref["pressure_a"]) > 1e6
    # the peer starts from its own Newton equilibrium (equal to JAX's to ~1e-9 Pa, see above)
    mine = peer.simulate_rk4(PRM, DURATION, peer.default_pid_gains(), dt_plant=1e-3 / SUBSTEPS)
    _compare(mine, ref, q_tol=1e-11, p_tol=1e-3, u_tol=1e-11, x_tol=1e-12)


def test_rk4_peer_matches_jax_rollout_stress_gains(jax_runs):
    ref = jax_runs["stress"]
    assert min(ref["pressure_a"].min(), ref["pressure_b"].min()) < 2e5    # cavitation region
    mine = peer.simulate_rk4(PRM, DURATION, STRESS_GAINS, dt_plant=1e-3 / SUBSTEPS,
                             y0=jax_runs["y0"])
    _compare(mine, ref, q_tol=1e-10, p_tol=1e-2, u_tol=1e-10, x_tol=1e-11)


def test_lsoda_tight_matches_jax_rollout(jax_runs):
    mine = peer.simulate_solve_ivp(PRM, DURATION, peer.default_pid_gains(), y0=jax_runs["y0"],
                                   method="LSODA", rtol=1e-10)
    _compare(mine, jax_runs["default"], q_tol=5e-9, p_tol=5.0, u_tol=5e-8, x_tol=2e-9)


def test_lsoda_default_tolerance_matches_jax_rollout(jax_runs):
    mine = peer.simulate_solve_ivp(PRM, DURATION, peer.default_pid_gains(), y0=jax_runs["y0"],
                                   method="LSODA", rtol=1e-6)
    _compare(mine, jax_runs["default"], q_tol=2e-8, p_tol=20.0, u_tol=2e-7, x_tol=1e-8)
