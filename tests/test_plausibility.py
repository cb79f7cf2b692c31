"""Implausible inputs are refused with a message that names the cause (issue 17, classes 5 and 8;
wrong types and implausible parameters: tests/test_fields.py)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ups3s_jax as ups
import ups3s_jax.sweeps as sw
from ups3s_jax.plant import check_equilibrium, static_force_range
from ups3s_jax.references import resample
from ups3s_jax.runtime import result_settings

P = ups.default_params()


def test_reference_sampled_off_the_control_period_is_refused_and_resample_fixes_it():
    coarse = ups.paper_motion(jnp.arange(0.0, 2.0, 0.1))
    with pytest.raises(ValueError, match=r"sampled every 0.1 s .* control period dt = 0.001 s: its "
                                         r"20 samples would run as 0.02 s of physics labelled 2 s"
                                         r".*resample\(reference, 0.001\)"):
        ups.simulate(P, "pid", reference=coarse)
    fine = resample(coarse, 1e-3)
    assert fine.t.shape == (1901,) and float(fine.t[-1]) == pytest.approx(1.9)
    ups.check_reference(fine, P, dt=1e-3)
    # linear interpolation between 0.1 s samples of the paper motion: within 3e-4 rad
    assert float(jnp.max(jnp.abs(ups.paper_motion(fine.t).q - fine.q))) < 3e-4
    # float32 times carry their own round-off (~1e-6 s at 20 s): not a wrong spacing
    ups.check_reference(ups.paper_motion(ups.control_times(20.0, dtype=jnp.float32)),
                        ups.default_params(jnp.float32), dt=1e-3)


def test_a_duration_that_cannot_fit_in_memory_says_how_much_it_needs():
    with pytest.raises(ValueError, match=r"duration = 1e\+07 s is not allowed here: "
                                         r"10,000,000,000 control steps .* needs about 8 TB "
                                         r"\(800 B per step.*Use at most about"):
        ups.control_times(1e7)
    with pytest.raises(ValueError, match="needs about"):
        ups.simulate(P, "pid", duration=1e7)
    need = ups.simulation.rollout_memory(1000, jnp.float32)
    assert need["trajectory"] == 1000 * 40 * 4
    # a sweep holds a chunk of rollouts at once: the chunk is checked before anything runs
    limit = ups.simulation._memory_limit()[0]
    chunk = int(2 * limit / (800 * 200))               # twice what fits, of 0.2 s rollouts
    with pytest.raises(ValueError, match=rf"a batch of {chunk} rollouts of 0.2 s .* Use a "
                                         r"chunk_size of at most"):
        sw.run_sweep(sw.SweepSpec(grid={"bulk_modulus": [7e8]}), "pid", duration=0.2,
                     t_start=0.1, chunk_size=chunk)


def test_unreachable_leg_lengths_are_flagged_without_breaking_the_gradient():
    bad = jnp.array([1.0, 1.0, 1.0])           # home is 1.18 m: no attitude shortens all three
    with pytest.raises(ValueError, match=r"forward_kinematics did not converge: .* "
                                         r"\|l\(q\) - lengths\| = 0.182 m"):
        ups.forward_kinematics(bad, P)
    q, res = jax.jit(lambda l: ups.forward_kinematics(l, P, with_residual=True))(bad)
    assert float(jnp.max(jnp.abs(res))) > 0.1
    good = jnp.array([1.3, 1.1, 1.2])
    q, res = ups.forward_kinematics(good, P, with_residual=True)
    assert float(jnp.max(jnp.abs(res))) < 1e-12
    # implicit-function gradient, jit and vmap unchanged: dq/dl = (J W)^{-1}
    dq = jax.jit(jax.jacobian(lambda l: ups.forward_kinematics(l, P)))(good)
    jw = ups.leg_jacobian(q, P) @ ups.angular_velocity_map(q)
    np.testing.assert_allclose(dq @ jw, np.eye(3), atol=1e-10)
    batch = jax.jit(jax.vmap(lambda l: ups.forward_kinematics(l, P)))(jnp.stack([good, good]))
    np.testing.assert_allclose(batch[1], q, atol=1e-14)


def test_a_load_no_actuator_can_hold_names_the_missing_equilibrium():
    lo, hi = (float(x) for x in static_force_range(P))
    assert lo == pytest.approx(-7609, abs=1) and hi == pytest.approx(12615, abs=1)
    heavy = P.replace(external_torque=jnp.array([0.0, 0.0, 2000.0]))
    with pytest.raises(ValueError, match=r"no static equilibrium within the actuators' force .* "
                                         r"needs leg 1 -8127 N, leg 2 -8127 N, leg 3 -8127 N"):
        ups.simulate(heavy, "pid", duration=0.01)
    # 1500 N m needs -6.1 kN per leg: inside the range, and the start is a real rest state
    held = P.replace(external_torque=jnp.array([0.0, 0.0, 1500.0]))
    check_equilibrium(ups.home_attitude(held), held)
    assert np.all(np.isfinite(np.asarray(ups.initial_state(ups.home_attitude(held), held).pressure_a)))


def test_metric_window_outside_the_run_is_refused():
    for t_start in (-3.0, 99.0, float("nan")):
        with pytest.raises(ValueError, match=r"t_start = .* s is not allowed: the metric window "
                                             r"must start within the run \(0 \.\. 0.199 s\)"):
            sw.run_sweep(sw.SweepSpec(grid={"bulk_modulus": [7e8]}), "pid", duration=0.2,
                         t_start=t_start)


def test_sweep_refuses_before_announcing_its_compile(tmp_path, capsys):
    # every sweep input is checked before "compiling ..." is said (hardening probe)
    from ups3s.cli import main

    rc = main(["sweep", "--n-samples", "2", "--duration", "0.2", "--t-start", "-3",
               "--no-progress", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 1 and "compiling" not in err, err
    assert err.strip().endswith("t_start = -3.0 s is not allowed: the metric window must start "
                                "within the run (0 .. 0.199 s)"), err
    with pytest.raises(ValueError, match=r"seed = -1 is not allowed: must be an integer >= 0"):
        sw.SweepSpec(n_samples=2, seed=-1)


def test_the_xla_setting_is_part_of_the_sweep_fingerprint(tmp_path, monkeypatch):
    flags = "--foo --xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1"
    assert result_settings({"XLA_FLAGS": flags}) == {
        "xla_backend_extra_options": "xla_cpu_small_while_loop_byte_threshold=1"}
    assert result_settings({}) == {"xla_backend_extra_options": None}
    spec = sw.SweepSpec(grid={"bulk_modulus": [7e8]})
    # max_chunks=0: plan and store the sweep, compute nothing
    sw.run_sweep(spec, "pid", duration=0.2, t_start=0.1, out_dir=tmp_path, max_chunks=0)
    monkeypatch.setenv("XLA_FLAGS", flags)
    with pytest.raises(ValueError, match=r"different sweep .*xla"):
        sw.run_sweep(spec, "pid", duration=0.2, t_start=0.1, out_dir=tmp_path, max_chunks=0)


def test_the_command_line_refuses_bad_simulate_inputs_before_announcing_a_run(tmp_path, capsys):
    # the checks of simulate run before "compiling ..." and the progress bar, so the message
    # is one line of its own (it was glued to the bar's line; found by the hardening probe)
    from ups3s.cli import main

    for extra, text in ((["--duration", "0"], "duration = 0.0 is not allowed: must be a finite "
                                               "number > 0 s"),
                        (["--set", "external_torque=0,0,2000"], "no static equilibrium")):
        rc = main(["simulate", "--controller", "pid", *extra, "--out", str(tmp_path)])
        err = capsys.readouterr().err
        assert rc == 1 and "compiling" not in err and "ETA" not in err, err
        assert err.startswith("ups3s simulate: ") and text in err
        assert len(err.strip().splitlines()) == 1, err


def test_a_batch_of_plants_in_simulate_and_empty_or_nan_grid_axes_are_refused():
    # found by the hardening probe: a (2,) bulk modulus broadcast into a TypeError inside the
    # rollout, and an empty or NaN grid axis was accepted
    batched = P.replace(bulk_modulus=jnp.array([1e9, 2e9]))
    with pytest.raises(ValueError, match=r"Params.bulk_modulus has shape \(2,\): simulate runs "
                                         r"one plant, whose bulk_modulus has shape \(\)"):
        ups.simulate(batched, "pid", duration=0.01)
    for axis, text in (([], "non-empty"), ([float("nan")], "must be finite")):
        with pytest.raises(ValueError, match=rf"grid of 'bulk_modulus': grid values .*{text}"):
            sw.SweepSpec(grid={"bulk_modulus": axis})
