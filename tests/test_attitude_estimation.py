"""Tests of the neural-network attitude estimator (ups3s_jax.control.attitude_estimation).

Training here is tiny (a 16-16 net, 512 samples, 800 Adam steps: a few seconds), so the
assertions are what such a net reliably does, not what the full training reaches (see the module's
``__main__`` for that).
"""

import jax

jax.config.update("jax_enable_x64", True)

import math

import jax.numpy as jnp
import numpy as np
import pytest

import ups3s_jax as ups
from ups3s_jax.control.attitude_estimation import (AttitudeMLP, compare_estimators,
                                                   init_attitude_mlp, mlp_forward_kinematics,
                                                   train_attitude_mlp, workspace_samples)
from ups3s_jax.control import CompoundImpedance
from ups3s_jax.control.base import Measurement, ReferenceSample
from ups3s_jax.kinematics import actuator_displacement

P = ups.default_params()


@pytest.fixture(scope="module")
def tiny():
    net, hist = train_attitude_mlp(jax.random.PRNGKey(0), hidden=(16, 16), n_samples=512,
                                   steps=800, learning_rate=1e-2, return_history=True)
    return net, hist


def _test_set(n=400, seed=7):
    # held out: a different key from training, inside the workspace
    return workspace_samples(jax.random.PRNGKey(seed), n, P)


def test_tiny_training_learns_the_forward_kinematics(tiny):
    net, hist = tiny
    assert isinstance(net, AttitudeMLP)
    assert np.all(np.isfinite(hist)) and hist[-1] < 0.1 * hist[0]
    q, lengths = _test_set()
    err = np.asarray(mlp_forward_kinematics(net, lengths)) - np.asarray(q)
    rms = float(np.sqrt(np.mean(err**2)))
    # Reference points: the best *linear* map (the least-squares start of the skip layer) has
    # RMS ~1.1e-2 rad and max ~4.5e-2 rad on this workspace (the FK's curvature); a 16-16 net
    # after 800 steps reaches RMS ~1e-3 rad. Bounds with ~2x margin for the platform's
    # floating-point differences: RMS < 2.5e-3 rad (4x better than linear), max < 2e-2 rad.
    assert rms < 2.5e-3, rms
    assert np.abs(err).max() < 2e-2, np.abs(err).max()


def test_mlp_shapes_and_batching(tiny):
    net, _ = tiny
    q, lengths = _test_set(5)
    batched = mlp_forward_kinematics(net, lengths)
    one = jax.jit(lambda l: mlp_forward_kinematics(net, l))
    single = jnp.stack([one(l) for l in lengths])
    assert batched.shape == (5, 3)
    np.testing.assert_allclose(batched, single, rtol=0, atol=1e-14)
    # differentiable in the lengths (the compound loop may be differentiated through it)
    jac = jax.jacfwd(lambda l: mlp_forward_kinematics(net, l))(lengths[0])
    assert jac.shape == (3, 3) and np.all(np.isfinite(np.asarray(jac)))


def test_initialisation_is_reproducible():
    a = init_attitude_mlp(jax.random.PRNGKey(3), (8,), P)
    b = init_attitude_mlp(jax.random.PRNGKey(3), (8,), P)
    c = init_attitude_mlp(jax.random.PRNGKey(4), (8,), P)
    la, lb, lc = (jax.tree.leaves(x.weights) for x in (a, b, c))
    assert all(np.array_equal(x, y) for x, y in zip(la, lb))
    assert not all(np.array_equal(x, y) for x, y in zip(la, lc))


def test_compare_estimators(tiny):
    net, _ = tiny
    r = compare_estimators(net, P, grid=(9, 3), repeats=20, loop_length=200)
    assert r["grid"]["n"] == 9 * 9 * 3
    # Newton (8 iterations from home) is exact to round-off over the workspace: quadratic
    # convergence from <= 0.3 rad away reaches 1e-12 rad in 6 iterations (kinematics docstring)
    assert r["newton"]["max_error_rad"] < 1e-10
    # the tiny net: errors of the size asserted in the training test (the grid includes the
    # workspace's corners, where the net is least accurate)
    assert r["mlp"]["rms_error_rad"] < 3e-3 and r["mlp"]["max_error_rad"] < 2e-2
    for name in ("newton", "newton_warm", "mlp"):
        for key in ("per_call_s", "in_loop_s"):
            assert 0 < r[name][key] < 0.1, (name, key, r[name][key])


def test_compound_with_mlp_estimator(tiny):
    net, _ = tiny
    c = CompoundImpedance(estimator="mlp", mlp_params=net)
    assert c.name == "compound_mlp"
    g = c.default_gains()
    q_ref = jnp.asarray([0.1, -0.05, math.pi / 6])
    q = q_ref + jnp.asarray([2e-3, -1e-3, 0.0])
    t = jnp.asarray(0.0)
    m = Measurement(t, actuator_displacement(q, P), q)
    r = ReferenceSample(t, q_ref, jnp.zeros(3), actuator_displacement(q_ref, P), jnp.zeros(3))
    s = c.init(m, r, g)
    s, u = jax.jit(c.step)(s, m, r, g)
    assert np.all(np.isfinite(np.asarray(u))) and np.max(np.abs(np.asarray(u))) <= 1
    # the estimate is the net's (max error 2e-2 rad bound as above, typically ~1e-3 here)
    # (measured x1 + nominal L_min = the true leg lengths here: exact sensors, nominal plant)
    np.testing.assert_allclose(s.q_est, mlp_forward_kinematics(net, ups.leg_lengths(q, P)),
                               atol=1e-12)
    assert np.max(np.abs(np.asarray(s.q_est - q))) < 2e-2
