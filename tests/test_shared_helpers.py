"""The helpers that several layers share: the plant-uncertainty table (robust tuning and the
standard sweep), the windowed statistics (metrics, sweeps, tuning loss) and the run from rest."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ups3s_jax as ups
from ups3s_jax.metrics import window_mask, window_stats
from ups3s_jax.sweeps import uncertainty
from ups3s_jax.sweeps.standard import standard_distributions
from tuning.robust import PlantSampler, sample_plants


def test_one_uncertainty_table_serves_robust_tuning_and_the_standard_sweep():
    assert standard_distributions() == uncertainty.distributions()
    assert PlantSampler().distributions() == uncertainty.distributions("load")
    assert uncertainty.distributions()["bulk_modulus"].kind == "log_uniform"
    # the draw is the table's: log-uniform puts ln 2 / ln 7 = 36 % of the bulk moduli below 4e8
    plants = sample_plants(jax.random.PRNGKey(1), 2000, ups.default_params())
    bm = np.asarray(plants.bulk_modulus)
    assert 2e8 <= bm.min() and bm.max() <= 1.4e9
    assert abs(np.mean(bm < 4e8) - np.log(2) / np.log(7)) < 0.04
    com = np.asarray(plants.platform_com)
    assert np.all(np.abs(com[:, :2]) <= 0.05) and np.all((com[:, 2] >= 0.05) & (com[:, 2] <= 0.15))
    # the sweep draws the same law for the same target
    spec = ups.sweeps.SweepSpec(distributions=uncertainty.distributions("load"), n_samples=2000)
    vals = ups.sweeps.sample_points(spec, np.arange(2000), ups.default_params(),
                                    ups.SensorConfig())["values"]
    assert abs(np.mean(vals["bulk_modulus"] < 4e8) - np.log(2) / np.log(7)) < 0.04


def test_window_stats_against_numpy():
    rng = np.random.default_rng(0)
    t = np.arange(50) * 0.1
    x = rng.normal(size=(50, 3))
    x[:5] = np.nan                                  # garbage outside the window must not leak
    mask = window_mask(jnp.asarray(t), 0.5, 4.0)
    s = window_stats(jnp.asarray(x), mask)
    inside = (t >= 0.5) & (t <= 4.0)
    assert int(s.count[0]) == inside.sum()
    np.testing.assert_allclose(s.mean, x[inside].mean(0), rtol=1e-14)
    np.testing.assert_allclose(s.peak, x[inside].max(0), rtol=1e-14)
    np.testing.assert_allclose(s.rms, np.sqrt((x[inside] ** 2).mean(0)), rtol=1e-14)
    empty = window_stats(jnp.asarray(x), window_mask(jnp.asarray(t), 99.0))
    assert np.all(np.isnan(empty.mean)) and np.all(np.isnan(empty.peak))
    assert float(window_stats(jnp.asarray(x[:, 0]), window_mask(jnp.asarray(t), 99.0),
                              empty=0.0).mean) == 0.0
    g = jax.grad(lambda y: window_stats(y, mask).mean.sum())(jnp.asarray(np.nan_to_num(x)))
    np.testing.assert_allclose(g, np.broadcast_to(np.where(inside[:, None], 1.0 / inside.sum(), 0.0), (50, 3)))


def test_run_from_rest_starts_in_equilibrium_at_the_first_reference_attitude():
    p = ups.default_params()
    ref = ups.paper_motion(ups.control_times(0.005))
    refs = ups.reference_samples(ref, p)
    config = ups.RolloutConfig(plant=ups.PlantConfig(ideal_valve=True))
    ctrl = ups.control.get_controller("pid")
    traj = jax.jit(ups.rollout.run_from_rest, static_argnames=("controller", "config"))(
        p, ctrl, ctrl.default_gains(), refs, jax.random.PRNGKey(0), ups.SensorConfig.ideal(),
        config=config)
    rest = ups.initial_state(ref.q[0], p, config.plant)
    np.testing.assert_array_equal(traj.q[0], rest.q)
    np.testing.assert_array_equal(traj.omega[0], np.zeros(3))
    np.testing.assert_array_equal(traj.pressure_a[0], rest.pressure_a)
