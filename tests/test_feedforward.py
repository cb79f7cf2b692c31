"""The 65-parameter controller family compound_ff (ups3s_jax/control/feedforward.py): registry,
gains file, default free set, and the law itself on single control samples (no rollout is
compiled here; the tuning benchmark runs it in closed loop)."""

import json
import math

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import ups3s_jax as ups  # noqa: E402
from ups3s_jax.control import (CONTROLLERS, CompoundImpedance, FeedforwardCompound,  # noqa: E402
                               Measurement, ReferenceSample, get_controller, load_gains,
                               save_gains)
from ups3s_jax.dynamics import inverse_dynamics  # noqa: E402
from ups3s_jax.kinematics import angular_velocity_map  # noqa: E402
from ups3s_jax.rollout import reference_samples  # noqa: E402
from ups3s_jax.references import paper_motion  # noqa: E402


def test_registered_and_a_gains_file_round_trips(tmp_path):
    ctrl = CONTROLLERS["compound_ff"](dt=1e-3)
    assert ctrl == get_controller("compound_ff") and ctrl.name == "compound_ff"
    g = ctrl.default_gains()._replace(ff_gain=jnp.array([0.9, 1.0, 1.1]))
    path = save_gains(tmp_path / "ff.json", ctrl, g)
    back = load_gains(path, ctrl)
    for f in g._fields:
        np.testing.assert_array_equal(np.asarray(getattr(back, f)), np.asarray(getattr(g, f)))
    data = json.loads(path.read_text())
    data["gains"]["W1"] = [[0.0] * 9] * 3                    # wrong shape: named, refused
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match="W1"):
        load_gains(path, ctrl)


def test_default_free_set_holds_all_65_parameters():
    from tuning.problem import make_problem

    problem = make_problem("compound_ff", horizon=0.4, sensors="ideal")
    names = problem.space.names
    assert problem.space.size == 65 >= 50 and len(set(names)) == 65
    assert {"K1", "K", "ff_gain[2]", "W1[35]", "b1[3]", "W2[11]", "b2[2]"} <= set(names)
    # the network weights are signed (linear), the gains positive (log); theta round-trips
    kinds = {e.name: e.kind for e in problem.space.entries}
    assert kinds["W1[0]"] == "linear" and kinds["K1"] == "log" and kinds["ff_gain[0]"] == "log"
    g = problem.space.to_gains(jnp.asarray(problem.space.theta0) + 0.01)
    np.testing.assert_allclose(problem.space.from_gains(g), problem.space.theta0 + 0.01,
                               atol=1e-12)
    assert np.asarray(g.W1).shape == (4, 9)


def _sample(k=700):
    p = ups.default_params()
    ref = paper_motion(jnp.arange(0, 2.0, 1e-3))
    refs = reference_samples(ref, p)
    prev = jax.tree.map(lambda a: a[k - 1], refs)
    now = jax.tree.map(lambda a: a[k], refs)
    return p, prev, now


def test_feedforward_opening_moves_the_piston_at_the_reference_rate():
    # Eq. 37: F = A1 Ps - K_A x2^2 / u^2 (extending; A2 Ps + F on retraction). The feedforward
    # opening at the inverse-dynamics force must give back x2 = rdot for each leg.
    ctrl = get_controller("compound_ff")
    nom = ctrl.nominal_model
    p, prev, ref = _sample()
    g = ctrl.default_gains()
    omega = angular_velocity_map(ref.q) @ ref.qdot
    omegadot = (omega - angular_velocity_map(prev.q) @ prev.qdot) / 1e-3
    u_ff, u_mlp = ctrl.feedforward(ref, omegadot, jnp.zeros(3), g)
    np.testing.assert_array_equal(np.asarray(u_mlp), 0.0)       # hand-set network output 0
    force = np.asarray(inverse_dynamics(ref.q, omega, omegadot, p))
    rdot = np.asarray(ref.velocity)
    assert np.all(np.abs(rdot) > 5e-3)                # away from the direction switch
    d = np.where(rdot > 0, nom.A1 * nom.Ps - force, nom.A2 * nom.Ps + force)
    x2 = np.asarray(u_ff) * np.sqrt(d / nom.K_A)
    # the two directions are blended by sigmoid(rdot / s_v): the other side's weight is
    # < exp(-|rdot| / s_v), and its opening differs by < 2x
    rtol = 2 * math.exp(-float(np.min(np.abs(rdot))) / ctrl.speed_smoothing)
    np.testing.assert_allclose(x2, rdot, rtol=rtol)
    assert rtol < 1e-3
    # the central strut carries the weight: the legs' share is small (tens of newtons) next to
    # A1 Ps (12.7 kN), so the opening is ~rdot sqrt(K_A / (A Ps)): about 0.246 per 0.1 m/s out
    assert np.all(np.abs(force) < 0.05 * nom.A2 * nom.Ps)


def test_without_feedforward_and_network_it_is_the_compound_law():
    ff = get_controller("compound_ff")
    comp = CompoundImpedance(dt=1e-3)
    p, prev, ref = _sample()
    x1 = ref.displacement - jnp.array([1e-3, -2e-3, 5e-4])
    meas = Measurement(ref.t, x1, ref.q)
    g_ff = ff.default_gains()._replace(ff_gain=jnp.zeros(3))
    g_c = comp.default_gains()
    s_ff = ff.init(meas, prev, g_ff)
    s_c = comp.init(meas, prev, g_c)
    (_, u_ff), (_, u_c) = ff.step(s_ff, meas, ref, g_ff), comp.step(s_c, meas, ref, g_c)
    np.testing.assert_allclose(np.asarray(u_ff), np.asarray(u_c), rtol=1e-12, atol=1e-15)
    # with the feedforward on, the opening moves in the direction of the reference rate
    g_on = ff.default_gains()
    _, u_on = ff.step(ff.init(meas, prev, g_on), meas, ref, g_on)
    delta = np.asarray(u_on) - np.asarray(u_c)
    assert np.all(np.sign(delta) == np.sign(np.asarray(ref.velocity)))
    assert math.isfinite(float(jnp.sum(u_on)))
