"""The trajectory-level conditioning check (ups3s_jax/conditioning.py, simulation.check_conditioning;
docs/model.md section 6).

A smooth closed loop's mean z_c is a differentiable function of its start, so twins offset by
+-d in yaw move it by +-c d to first order: antisymmetric, and ten times less at d / 10. A loop
that amplifies every perturbation (sample 212 of the PID wider sweep: yaw runs away, valves
saturated for seconds) moves by percents, at the default step and at a 16x finer one alike:
the check must flag it, and a sweep must report the same spread as the single check.
"""

import json
import pathlib
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ups3s_jax as ups
from ups3s_jax.conditioning import (ConditioningCheck, conditioning_line, perturbed_starts,
                                    relative_spread)
from ups3s_jax.simulation import check_conditioning

DATA = pathlib.Path(__file__).parent / "data" / "ill_conditioned_sample.json"


@pytest.mark.parametrize("check, field", [
    (ConditioningCheck(yaw_offsets=()), "yaw_offsets"),
    (ConditioningCheck(yaw_offsets=[1e-5]), "yaw_offsets"),
    (ConditioningCheck(yaw_offsets=(0.0,)), "yaw_offsets[0]"),
    (ConditioningCheck(yaw_offsets=(1e-5, float("nan"))), "yaw_offsets[1]"),
    (ConditioningCheck(yaw_offsets=(1e-2,)), "yaw_offsets[0]"),
    (ConditioningCheck(tolerance=0.0), "tolerance"),
    (ConditioningCheck(tolerance=1.0), "tolerance"),
    (ConditioningCheck(tolerance=True), "tolerance"),
])
def test_a_bad_check_is_refused_by_name(check, field):
    with pytest.raises(ValueError, match=re.escape(f"ConditioningCheck.{field} =")):
        check.check()


def test_perturbed_starts_and_spread():
    state0 = ups.initial_state(jnp.zeros(3), ups.default_params())
    starts = perturbed_starts(state0, (-1e-5, 2e-5))
    assert starts.q.shape == (3, 3)
    np.testing.assert_array_equal(starts.q[:, 2] - state0.q[2], [0.0, -1e-5, 2e-5])
    np.testing.assert_array_equal(starts.q[:, :2], jnp.broadcast_to(state0.q[:2], (3, 2)))
    np.testing.assert_array_equal(starts.pressure_a, jnp.broadcast_to(state0.pressure_a, (3, 3)))
    assert float(relative_spread(2.0, jnp.asarray([2.1, 1.8]))) == pytest.approx(0.1)
    assert float(relative_spread(2.0, jnp.asarray([2.0, jnp.nan]))) == np.inf   # a twin diverged
    assert np.isnan(float(relative_spread(jnp.nan, jnp.asarray([1.0]))))


def test_smooth_loop_twins_are_first_order():
    """Ideal sensors (no quantiser): the twins' deviations are antisymmetric in the offset and
    scale with it (1e-5 against 1e-6 rad: 10x), to the second-order remainder (relative
    ~d * (the deviation's own scale), far below 1e-3), and far inside the tolerance."""
    check = ConditioningCheck(yaw_offsets=(-1e-5, -1e-6, 1e-6, 1e-5))
    r = check_conditioning(ups.default_params(), "pid", duration=1.0, t_start=0.5,
                           sensors=ups.SensorConfig.ideal(), check=check)
    dev = (np.asarray(r["twins"]) - r["zc_mean"]) / r["zc_mean"]
    assert abs(dev[3]) > 1e-7                       # the offset moves the loop at all
    np.testing.assert_allclose(dev[:2], -dev[:1:-1], rtol=1e-3)
    np.testing.assert_allclose(dev[3] / dev[2], 10.0, rtol=1e-2)
    np.testing.assert_allclose(dev[0] / dev[1], 10.0, rtol=1e-2)
    assert r["well_conditioned"] and r["spread"] == pytest.approx(np.max(np.abs(dev)))
    assert "determined" in conditioning_line(r)


def _sample_212():
    data = json.loads(DATA.read_text())
    p = ups.default_params().replace(**{k: np.asarray(v) for k, v in data["params"].items()})
    sensors = ups.SensorConfig(**{k: np.float64(v) for k, v in data["sensors"].items()})
    key = jnp.asarray(data["noise_key"], jnp.uint32)
    return p, sensors, key


def test_an_ill_conditioned_loop_is_flagged_at_the_default_and_at_a_finer_step():
    """Sample 212 (1.0e8 Pa, 521 kg, no quantiser) over 10 s: its own 32-substep run moved by
    5 % and 14 % under -1e-5 / +1e-5 rad (docs/model.md section 6); the default's twins move
    it by percents too. The check flags both: the loop, not the step, is sensitive."""
    p, sensors, key = _sample_212()
    default = check_conditioning(p, "pid", duration=10.0, key=key, sensors=sensors)
    assert not default["diverged"]
    assert not default["well_conditioned"] and default["spread"] > 4 * default["tolerance"]
    assert "ILL-CONDITIONED" in conditioning_line(default)
    fine = check_conditioning(p, "pid", duration=10.0, key=key, sensors=sensors,
                              config=ups.RolloutConfig(substeps=32, refine_substeps=0))
    assert not fine["well_conditioned"] and fine["spread"] > 4 * fine["tolerance"]


def test_a_sweep_reports_the_same_spread_as_the_check(tmp_path):
    from ups3s_jax.sweeps import run_sweep
    from ups3s_jax.sweeps.spec import SweepSpec, log_uniform
    spec = SweepSpec(distributions={"bulk_modulus": log_uniform(2e8, 1.4e9)}, n_samples=2,
                     seed=1)
    kw = dict(duration=0.6, t_start=0.3, sensors=ups.SensorConfig.ideal(), chunk_size=2,
              refine_substeps=0)
    res = run_sweep(spec, "pid", conditioning=ConditioningCheck(), out_dir=tmp_path, **kw)
    s = res.summary()
    assert s["conditioning_checked"] and s["n_ill_conditioned"] == 0
    assert json.loads((tmp_path / "config.json").read_text())["conditioning"] == {
        "yaw_offsets_rad": [-1e-5, 1e-5], "tolerance": 5e-3}
    p = ups.default_params().replace(bulk_modulus=np.float64(res.values["bulk_modulus"][1]))
    single = check_conditioning(p, "pid", duration=0.6, t_start=0.3,
                                sensors=ups.SensorConfig.ideal())
    # the same rollouts, batched differently (a sweep's chunk against one sample): equal to
    # round-off
    assert res.metrics["zc_mean_spread"][1] == pytest.approx(single["spread"], rel=1e-6)
    assert res.metrics["zc_mean"][1] == pytest.approx(single["zc_mean"], rel=1e-12)
    from ups3s_jax.sweeps.options import print_summary
    import io
    text = io.StringIO()
    print_summary(res, text)
    assert "conditioning check: every sample well conditioned" in text.getvalue()
    plain = run_sweep(spec, "pid", **kw)
    text = io.StringIO()
    print_summary(plain, text)
    assert "conditioning: not checked" in text.getvalue()
    assert np.all(np.isnan(plain.metrics["zc_mean_spread"]))
    assert plain.metrics["well_conditioned"].all()
    assert plain.summary()["n_ill_conditioned"] is None
    # the checked sweep runs each rollout as the unchecked one does: its metrics, bit for bit
    for k in plain.metrics:
        if k not in ("zc_mean_spread", "well_conditioned"):
            np.testing.assert_array_equal(plain.metrics[k], res.metrics[k], err_msg=k)


def test_cli_simulate_says_whether_mean_zc_is_determined(tmp_path, capsys):
    from ups3s.cli import main

    rc = main(["simulate", "--controller", "pid", "--duration", "1.2", "--ideal-sensors",
               "--conditioning", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert rc == 0
    assert "conditioning: mean z_c determined (twins with start yaw -1e-05, +1e-05 rad" in out
    rc = main(["simulate", "--controller", "pid", "--duration", "0.05", "--conditioning",
               "--out", str(tmp_path)])
    assert rc == 0 and "conditioning: not checked (the run ends before the metric window" in \
        capsys.readouterr().out
