"""The full plant and the rollout engine (issue: plant and rollout)."""

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ups3s_jax as ups
from ups3s_jax import hydraulics as hyd
from ups3s_jax.control import PID
from ups3s_jax.plant import PlantConfig, initial_state, plant_rhs
from ups3s_jax.references import paper_motion, sine_motion
from ups3s_jax.rollout import RolloutConfig, Trajectory
from ups3s_jax.sensors import SensorConfig
from ups3s_jax.simulation import compiled_rollout, control_times, simulate
from ups3s_jax.validation import open_loop_fixed_step, open_loop_radau, open_loop_test_input

P = ups.default_params(jnp.float64)
IDEAL = SensorConfig.ideal()


def test_initial_state_is_static_equilibrium_at_any_attitude():
    # solved, not guessed: every rate vanishes with the valve held at the solved spool position
    for q0 in ([0.0, 0.0, np.pi / 6], [0.12, -0.08, np.pi / 6 + 0.05], [-0.15, 0.1, 0.45]):
        state = initial_state(jnp.asarray(q0), P)
        rates = plant_rhs(state, state.spool_position, P)
        assert float(jnp.max(jnp.abs(rates.omega))) < 1e-9          # rad/s^2
        # pressure rates relative to their scale E'/V * (valve flow ~ 1e-6 m^3/s) ~ 1e7 Pa/s
        assert float(jnp.max(jnp.abs(rates.pressure_a))) < 1e-3
        assert float(jnp.max(jnp.abs(rates.pressure_b))) < 1e-3
        assert float(jnp.max(jnp.abs(rates.spool_velocity))) < 1e-9
        assert bool(jnp.all(state.pressure_a > P.tank_pressure))
        assert bool(jnp.all(state.pressure_a < P.supply_pressure))


def test_valve_input_outside_range_is_saturated():
    state = initial_state(ups.home_attitude(P), P)
    over = plant_rhs(state, jnp.array([2.0, -5.0, 1.0]), P)
    at = plant_rhs(state, jnp.array([1.0, -1.0, 1.0]), P)
    np.testing.assert_array_equal(over.spool_velocity, at.spool_velocity)


def test_fixed_step_agrees_with_stiff_radau_reference():
    # Open-loop valve sequence crossing zero opening, 60 ms; Radau at rtol 1e-9 restarted at every
    # sample. benchmarks/integrator_study.py measured RK4 at the rollout's step (5e-4 s) within
    # 2.6e-8 rad and 47 Pa of Radau over 10 s at every bulk modulus; allow 2x that.
    n = 60
    state0 = initial_state(ups.home_attitude(P), P)
    u = open_loop_test_input(jnp.arange(n) * 1e-3, state0.spool_position, amplitude=0.2)
    fixed = jax.jit(open_loop_fixed_step, static_argnames=("substeps", "config"))(
        P, state0, u, substeps=RolloutConfig().substeps)
    stiff = open_loop_radau(P, state0, u)
    assert float(jnp.max(jnp.abs(fixed.q - stiff.q))) < 5e-8
    # pressures: 10 MPa scale; 100 Pa is 1e-5 relative
    assert float(jnp.max(jnp.abs(fixed.pressure_a - stiff.pressure_a))) < 100.0
    assert float(jnp.max(jnp.abs(fixed.pressure_b - stiff.pressure_b))) < 100.0
    assert float(jnp.max(jnp.abs(fixed.q[-1] - fixed.q[0]))) > 1e-4   # it did move


# measured 2026-12-18 (max |attitude| rad, max |pressure| Pa deviation from Radau over the 60 ms)
DEV_DEFAULT = (3.4e-11, 0.051)
DEV_ETD = (5.6e-10, 0.94)


def test_closed_loop_default_and_etdrk4_agree_with_radau_at_soft_oil():
    # issue 14's stiff-reference check, short: PID, paper motion, ideal sensors, E' = 1e8 Pa (the
    # softest modulus of the wider sweeps), 60 ms; the controller of the Radau run sees the Radau
    # state (validation.closed_loop_radau). Bounds: 3x the deviations measured here (default and
    # ETDRK4 at one step per tick); the 2 s runs are in docs/model.md section 6.
    from ups3s_jax.integrate import ETDRK4
    from ups3s_jax.rollout import reference_samples, run_closed_loop
    from ups3s_jax.validation import closed_loop_radau
    p = P.replace(bulk_modulus=jnp.asarray(1e8))
    pid = ups.control.get_controller("pid")
    ref = paper_motion(control_times(0.06, 1e-3))
    refs = reference_samples(ref, p)
    state0 = initial_state(ref.q[0], p)
    stiff, _ = closed_loop_radau(p, pid, pid.default_gains(), refs, state0)
    run = jax.jit(run_closed_loop, static_argnames=("controller", "config"))
    for config, tol_q, tol_p in ((RolloutConfig(), 3 * DEV_DEFAULT[0], 3 * DEV_DEFAULT[1]),
                                 (RolloutConfig(solver=ETDRK4(), substeps=1), 3 * DEV_ETD[0],
                                  3 * DEV_ETD[1])):
        tr = run(p, pid, pid.default_gains(), refs, state0, jax.random.PRNGKey(0), IDEAL, config)
        dq = float(np.max(np.abs(np.asarray(tr.q) - stiff.q)))
        dp = max(float(np.max(np.abs(np.asarray(tr.pressure_a) - stiff.pressure_a))),
                 float(np.max(np.abs(np.asarray(tr.pressure_b) - stiff.pressure_b))))
        assert bool(tr.resolved)
        assert dq < tol_q and dp < tol_p, (config.solver, dq, dp)


def _short_pid(p, duration=0.3, config=RolloutConfig(), gains=None):
    return simulate(p, "pid", gains=gains, duration=duration, sensors=IDEAL, config=config)


def test_full_and_reduced_models_agree_and_differ_more_at_low_bulk_modulus():
    # Singular perturbation: the pressure dynamics are fast when E'/V is large, so the reduced
    # model (Eq. 16-18) approaches the full one as E' grows. Paper motion, PID, 1 s. The reduced
    # model is the stiffer one for RK4 (its force-velocity slope ~ A1^2 x2 / (K_Q x_v)^2 grows
    # as the valve closes), so it gets 16 substeps; measured: at 4 its own step error (~3e-3
    # rad in yaw) would hide the model difference at high E'.
    reduced = RolloutConfig(substeps=16, plant=PlantConfig(model="reduced"))
    diffs = []
    for modulus in (2e8, 7e8, 1.4e9):
        p = P.replace(bulk_modulus=jnp.asarray(modulus))
        full = _short_pid(p, 1.0)
        red = _short_pid(p, 1.0, reduced)
        assert not bool(full.diverged) and not bool(red.diverged)
        diffs.append(float(jnp.max(jnp.abs(full.q - red.q))))
    assert diffs[0] > diffs[1] > diffs[2]
    # and agree at the nominal modulus to a small fraction of the 0.15 rad motion (measured 8e-4)
    assert diffs[1] < 2e-3


def _open_loop_loss(p, inputs, state0):
    traj = open_loop_fixed_step(p, state0, inputs, substeps=2)
    roll_pitch = traj.q[:, :2] - state0.q[:2]
    return jnp.sum(roll_pitch**2) * 1e4 + jnp.mean(traj.pressure_a) * 1e-7


def _check_every_leaf_gradient():
    # 30 ms open loop with the valve input crossing zero (and the pressure drops near zero in the
    # lap region). Every leaf's gradient must be finite; jax.grad must agree with central finite
    # differences (relative step 1e-5: truncation ~1e-10, round-off ~1e-16/1e-5 relative).
    assert P.bulk_modulus.dtype == jnp.float64
    n = 30
    state0 = initial_state(ups.home_attitude(P), P)
    u = open_loop_test_input(jnp.arange(n) * 1e-3, state0.spool_position, amplitude=0.3)
    loss = jax.jit(_open_loop_loss)
    grad_p, grad_u = jax.jit(jax.grad(_open_loop_loss, argnums=(0, 1)))(P, u, state0)
    for name, g in zip(P.__dataclass_fields__, jax.tree.leaves(grad_p)):
        assert bool(jnp.all(jnp.isfinite(g))), name
    assert bool(jnp.all(jnp.isfinite(grad_u)))
    for name in ("bulk_modulus", "platform_mass", "valve_flow_gain", "viscous_friction",
                 "supply_pressure"):
        value = getattr(P, name)
        h = 1e-5 * value
        fd = (loss(P.replace(**{name: value + h}), u, state0)
              - loss(P.replace(**{name: value - h}), u, state0)) / (2 * h)
        np.testing.assert_allclose(getattr(grad_p, name), fd, rtol=1e-5, err_msg=name)
    for k, i in ((3, 0), (15, 1), (25, 2)):
        e = jnp.zeros_like(u).at[k, i].set(1e-6)
        fd = (loss(P, u + e, state0) - loss(P, u - e, state0)) / 2e-6
        np.testing.assert_allclose(grad_u[k, i], fd, rtol=1e-5)


def test_rollout_gradients_finite_for_every_leaf_and_match_finite_differences():
    # Run in a child process with UPS3S_XLA_DEFAULTS=0 (ups3s_jax/runtime.py): the
    # small-while-loop option compiles each loop as one function, which for the reverse pass of
    # this all-leaves gradient made XLA's compile 2.3x longer (measured side by side, same load:
    # 188 s against 81 s), the largest single cost of the suite. The option changes how loops
    # are compiled, not the arithmetic, so the check is the same one.
    import subprocess
    import sys
    from pathlib import Path

    from ups3s_jax.runtime import SMALL_WHILE_LOOP_OPTION

    root = Path(__file__).resolve().parents[1]
    # this process's import of ups3s_jax appended the option to XLA_FLAGS: take it out again
    flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split()
                     if SMALL_WHILE_LOOP_OPTION not in f)
    env = {**os.environ, "UPS3S_XLA_DEFAULTS": "0", "XLA_FLAGS": flags, "PYTHONPATH": str(root)}
    code = ("import sys, jax; jax.config.update('jax_enable_x64', True); "
            "sys.path.insert(0, 'tests'); import test_plant; "
            "from ups3s_jax.runtime import xla_status; print(xla_status()); "
            "test_plant._check_every_leaf_gradient(); print('every-leaf gradient ok')")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=root, env=env, timeout=900)
    assert proc.returncode == 0 and "every-leaf gradient ok" in proc.stdout \
        and "opted out" in proc.stdout and SMALL_WHILE_LOOP_OPTION not in proc.stdout, \
        proc.stdout[-3000:] + proc.stderr[-3000:]


def test_simulate_pid_paper_motion_returns_full_trajectory():
    traj = _short_pid(P, 0.5)
    n = 500
    assert traj.t.shape == (n,) and traj.q.shape == (n, 3)
    for field in ("omega", "q_ref", "leg_lengths", "displacement", "displacement_ref",
                  "pressure_a", "pressure_b", "valve_input", "actuator_force", "spool_position"):
        assert getattr(traj, field).shape == (n, 3), field
    assert not bool(traj.diverged) and float(traj.first_bad_time) == np.inf
    np.testing.assert_allclose(traj.q[0], paper_motion(traj.t[:1]).q[0], atol=1e-12)
    # the plant starts at rest while the reference moves at full speed; within 0.5 s the PID has
    # caught up to well under the motion's 0.15 rad amplitude
    err = jnp.abs(traj.q[-100:, :2] - traj.q_ref[-100:, :2])
    assert float(jnp.max(err)) < 0.01
    # a second call with the same shapes reuses the compiled rollout
    size = compiled_rollout._cache_size()
    _short_pid(P.replace(bulk_modulus=jnp.asarray(9e8)), 0.5)
    assert compiled_rollout._cache_size() == size


def test_simulate_with_progress_runs_in_parts_and_gives_the_one_shot_rollout(monkeypatch):
    # simulate(progress=...) runs the ticks in equal parts carrying the plant and controller
    # state between them (one compiled program for all parts); 300 ticks in 7 parts of 43 pad
    # the last part by one tick. Prototype sensors: the pre-drawn noise is cut into parts too.
    from ups3s_jax import simulation

    monkeypatch.setattr(simulation, "PROGRESS_PARTS", 7)
    key = jax.random.PRNGKey(3)
    calls = []
    one_shot = simulate(P, "pid", duration=0.3, key=key)
    size = simulation._parts_ticks._cache_size()
    in_parts = simulate(P, "pid", duration=0.3, key=key,
                        progress=lambda done, total: calls.append((done, total)))
    assert simulation._parts_ticks._cache_size() == size + 1
    assert calls == [(min(43 * i, 300), 300) for i in range(1, 8)]
    for field in Trajectory._fields:
        a, b = np.asarray(getattr(one_shot, field)), np.asarray(getattr(in_parts, field))
        assert a.shape == b.shape, field
        scale = np.max(np.abs(a[np.isfinite(a)]), initial=0.0)
        # identical but for the derived leg forces (1e-14: another fusion of the same sums)
        np.testing.assert_allclose(b, a, rtol=1e-13, atol=1e-13 * scale, err_msg=field)


def test_reference_leaving_the_stroke_is_rejected_before_simulation():
    t = control_times(2.0)
    big = sine_motion(t, amplitude=(0.9, 0.0, 0.0), frequency_hz=(0.5, 0.5, 0.5))
    with pytest.raises(ValueError, match=r"leg \d out of its stroke at t = .* s"):
        simulate(P, "pid", reference=big)


@dataclasses.dataclass(frozen=True)
class _NanAfter(PID):
    """The PID, whose valve input turns NaN from t_bad on (a controller fault)."""

    t_bad: float = 0.05

    @property
    def name(self):
        return "nan-after"

    def step(self, state, measurement, ref, gains):
        state, u = super().step(state, measurement, ref, gains)
        return state, jnp.where(measurement.t >= self.t_bad, jnp.nan, u)


def test_non_finite_state_marks_trajectory_diverged_with_first_bad_time():
    faulty = _NanAfter(t_bad=0.05)
    traj = simulate(P, faulty, duration=0.1, sensors=IDEAL)
    assert bool(traj.diverged)
    # u_k at t_k = 0.050 is NaN; the state first turns NaN at the next sample
    np.testing.assert_allclose(float(traj.first_bad_time), 0.051, atol=1e-9)


def test_invalid_parameters_are_rejected_by_simulate():
    with pytest.raises(ValueError, match="bulk_modulus"):
        simulate(P.replace(bulk_modulus=jnp.asarray(-1.0)), "pid", duration=0.01)
    with pytest.raises(ValueError, match="duration"):
        simulate(P, "pid", duration=-1.0)
    with pytest.raises(ValueError, match="model"):
        simulate(P, "pid", duration=0.01, config=RolloutConfig(plant=PlantConfig(model="stiff")))
    with pytest.raises(ValueError, match="controller"):
        simulate(P, "lqr", duration=0.01)
