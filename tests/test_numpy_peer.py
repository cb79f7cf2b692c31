"""The NumPy/SciPy peer (benchmarks/numpy_peer.py) against the JAX model (issue: Performance, item 2).

The peer is an independently written plain-NumPy twin of the plant, PID, reference and equilibrium
start. These tests pin that both compute the same thing:

* RHS at random states (attitude, rates, pressures incl. the cavitation region, spool incl.
  saturation, end stops, leakage, external load): relative 1e-10 (observed ~1e-14).
* equilibrium start: the peer's own Newton solve equals ``plant.initial_state``.
* closed loop, 0.2 s of the paper motion, ideal sensors, the PID:
  - peer NumPy RK4 at the JAX rollout's step (1 ms / 4): same scheme, so only round-off differs:
    attitude within 1e-11 rad (observed ~2e-16), pressures within 1e-3 Pa (observed ~1e-7 Pa).
    Also with integral-heavy gains that saturate the valve (anti-windup active) and kd != 0
    (the filtered derivative active).
  - peer solve_ivp LSODA at rtol 1e-10: differs from the JAX rollout by the JAX RK4 truncation
    error only. Measured: JAX at h = 0.25 ms vs h = 0.0625 ms differ by 1.4e-10 rad / 0.13 Pa,
    and LSODA-1e-10 agrees with JAX at h = 0.0625 ms to 6e-13 rad / 6e-4 Pa. Bounds: 1e-9 rad,
    2 Pa, valve input 3e-8, displacement 5e-10 m (about 7x the measured differences).
  - peer LSODA at rtol 1e-6 (the default atol of ``default_atol``): its own error dominates,
    measured 6.4e-9 rad / 2.3 Pa / 5.5e-8 in u. Bounds: 5e-8 rad (1.7e-6 of the 0.03 rad motion),
    25 Pa (5e-6 of the 5 MPa pressures), u 5e-7, x1 1e-8 m.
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
REFERENCE = ROOT.parent / "shared" / "reference_values.json"

_spec = importlib.util.spec_from_file_location("numpy_peer", PEER_PATH)
peer = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(peer)

P = ups.default_params(jnp.float64)
PRM = peer.prepare(peer.params_from_jax(P))
DURATION = 0.2
SUBSTEPS = 4                      # RolloutConfig default: plant step 1 ms / 4
STRESS_GAINS = dict(kp=120.0, ki=20000.0, kd=0.5)   # saturates ~30 % of the samples in 0.2 s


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
    np.testing.assert_allclose(PRM["_Lmin"], float(ups.min_leg_length(P)), rtol=1e-15)
    a1, a2 = ups.piston_areas(P)
    np.testing.assert_allclose([PRM["_A1"], PRM["_A2"]], [float(a1), float(a2)], rtol=1e-15)


def test_peer_dynamics_matches_reference_values():
    # independent check values (Lagrange formulation, checked against MuJoCo), SPEC 2
    if not REFERENCE.exists():
        pytest.skip(f"{REFERENCE} not found (shared/ must sit beside the checkout)")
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
        if k % 3 == 0:       # cavitation region: E(P) = E' tanh(P / 2e4) far from E'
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


def test_rk4_peer_matches_jax_rollout_saturating_gains(jax_runs):
    ref = jax_runs["stress"]
    assert np.mean(np.abs(ref["valve_input"]) >= 1.0) > 0.1      # anti-windup is active
    mine = peer.simulate_rk4(PRM, DURATION, STRESS_GAINS, dt_plant=1e-3 / SUBSTEPS,
                             y0=jax_runs["y0"])
    _compare(mine, ref, q_tol=1e-10, p_tol=1e-2, u_tol=1e-10, x_tol=1e-11)


def test_lsoda_tight_matches_jax_rollout(jax_runs):
    mine = peer.simulate_solve_ivp(PRM, DURATION, peer.default_pid_gains(), y0=jax_runs["y0"],
                                   method="LSODA", rtol=1e-10)
    _compare(mine, jax_runs["default"], q_tol=1e-9, p_tol=2.0, u_tol=3e-8, x_tol=5e-10)


def test_lsoda_default_tolerance_matches_jax_rollout(jax_runs):
    mine = peer.simulate_solve_ivp(PRM, DURATION, peer.default_pid_gains(), y0=jax_runs["y0"],
                                   method="LSODA", rtol=1e-6)
    _compare(mine, jax_runs["default"], q_tol=5e-8, p_tol=25.0, u_tol=5e-7, x_tol=1e-8)
