"""Tests of the gradient-based gain tuning (tuning/).

Cost: every test that runs a rollout shares ONE compiled tuner step (module fixture ``tuner``:
PID, 0.3 s of paper motion, ideal sensors, 2 starts vmapped), so the file compiles the rollout's
forward-mode gradient once (~25 s CPU) and then runs steps of ~0.1-0.5 s. Everything else is
cheap (parameter maps, configs, pure loss functions). The compound-controller gradient check
compiles a second, bigger rollout (~20 s on this machine since the component-form plant).
"""

import json
import math

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from ups3s_jax.control import get_controller  # noqa: E402
from ups3s_jax.rollout import Trajectory  # noqa: E402

from tuning.config import TuneConfig, config_from_dict, load_config  # noqa: E402
from tuning.loss import LossConfig, trajectory_loss  # noqa: E402
from tuning.optimize import OptimizerConfig, Tuner, make_optimizer  # noqa: E402
from tuning.params import GainSpace  # noqa: E402
from tuning.problem import aggregate_terms, make_problem  # noqa: E402
from tuning.report import write_gains  # noqa: E402
from tuning.robust import PlantSampler, sample_plants, take_plant, validation_plants  # noqa: E402

TOTAL_STEPS = 5


@pytest.fixture(scope="module")
def tuner():
    # window from 0.1 s so that 200 of the 300 samples count; ideal sensors: smooth loss
    problem = make_problem("pid", horizon=0.3, sensors="ideal", loss=LossConfig(t_start=0.1))
    return Tuner(problem, total_steps=TOTAL_STEPS, n_starts=2, seed=0)


@pytest.fixture(scope="module")
def uninterrupted(tuner):
    return tuner.run()


def _loss_and_grad(tuner, theta_row, start=0):
    """Loss and gradient at theta_row for start ``start``, through the one compiled step."""
    state = tuner.init_state()
    theta = state.theta.at[start].set(jnp.asarray(theta_row))
    _, info = tuner.step(state._replace(theta=theta))
    return float(info.loss[start]), np.asarray(info.grad[start])


# --------------------------------------------------------------------------- gradient


def test_gradient_matches_central_differences(tuner):
    # Forward-mode JVPs are exact derivatives up to rounding. Central differences with step h in
    # log-gain units have truncation error ~ h^2/6 |f'''| (~1e-9 relative for h = 1e-4 when the
    # third log-derivative is of the order of f) and rounding ~ eps |f| / h ~ 1e-12 relative.
    # The PID's clip (a kink) could add an O(h) error if the valve saturates exactly during the
    # window; a bound of 1e-6 relative leaves a factor ~1000 over the smooth estimate.
    theta0 = np.asarray(tuner.starts[0])
    loss0, grad = _loss_and_grad(tuner, theta0)
    assert math.isfinite(loss0) and np.all(np.isfinite(grad))
    h = 1e-4
    fd = []
    for i in range(theta0.size):
        e = np.zeros_like(theta0)
        e[i] = h
        fd.append((_loss_and_grad(tuner, theta0 + e)[0] - _loss_and_grad(tuner, theta0 - e)[0])
                  / (2 * h))
    fd = np.asarray(fd)
    assert np.all(np.abs(grad) > 1e-3 * abs(loss0))        # a real, non-trivial gradient
    np.testing.assert_allclose(grad, fd, rtol=1e-6)


def test_compound_gradient_matches_central_differences():
    problem = make_problem("compound", horizon=0.2, sensors="ideal",
                           loss=LossConfig(t_start=0.05))
    theta0 = jnp.asarray(problem.space.theta0)
    key = jax.random.PRNGKey(0)
    loss0, grad, _ = problem.value_and_grad_fn(theta0, key)
    h = 1e-4
    for i in range(theta0.size):
        e = jnp.zeros_like(theta0).at[i].set(h)
        lp = problem.value_and_grad_fn(theta0 + e, key)[0]
        lm = problem.value_and_grad_fn(theta0 - e, key)[0]
        fd = float((lp - lm) / (2 * h))
        # the smooth impedance law has no kink: same bound as the PID test, plus an absolute
        # floor for gains that barely act in 0.2 s (v_max: its smooth min is idle)
        assert abs(float(grad[i]) - fd) <= 1e-6 * abs(fd) + 1e-8 * abs(float(loss0)), \
            (problem.space.names[i], float(grad[i]), fd)


# --------------------------------------------------------------------------- optimiser


def test_short_run_lowers_the_loss(uninterrupted):
    # On 0.3 s the start transient dominates the loss and the hand-set PID (chosen on 6 s runs
    # for yaw quietness) is too soft for it: 5 Adam steps at lr 0.1 (log units) raise kp, ki by
    # ~30-40 %, which lowers this loss by ~40-50 % (deterministic: ideal sensors, float64). A
    # margin of 20 % is far above rounding and well below the drop.
    hist = uninterrupted.history
    hand_set = hist["loss"][0, 0]
    assert np.all(hist["ok"]) and np.all(uninterrupted.n_skipped == 0)
    assert np.all(uninterrupted.n_backtracked == 0)
    assert hist["best_loss"][-1, 0] < 0.8 * hand_set
    assert uninterrupted.best_loss <= hist["best_loss"][-1, 0]
    assert uninterrupted.steps == TOTAL_STEPS
    # multi-start: two starts, the reported best is the lowest of the two
    assert hist["loss"].shape == (TOTAL_STEPS, 2)
    lo, _, hi = uninterrupted.spread["best_loss"]
    assert lo == uninterrupted.best_loss and hi >= lo


def test_resume_is_bit_identical(tuner, uninterrupted, tmp_path):
    path = tmp_path / "ckpt.npz"
    first = tuner.run(steps=2, checkpoint=path, checkpoint_every=1)
    assert first.steps == 2
    # continue from the file only (nothing carried over in memory)
    resumed = tuner.resume(path)
    assert resumed.steps == TOTAL_STEPS
    a = jax.tree.leaves(jax.device_get(uninterrupted.state))
    b = jax.tree.leaves(jax.device_get(resumed.state))
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert np.asarray(x).dtype == np.asarray(y).dtype
        assert np.array_equal(np.asarray(x), np.asarray(y))
    assert set(uninterrupted.history) == set(resumed.history)
    for k in uninterrupted.history:
        assert np.array_equal(uninterrupted.history[k], resumed.history[k], equal_nan=True), k
    assert resumed.best_loss == uninterrupted.best_loss
    # a fresh Tuner with the same settings reads the checkpoint; other settings are refused
    same = Tuner(tuner.problem, total_steps=TOTAL_STEPS, n_starts=2, seed=0)
    state, _ = same.load_checkpoint(path)
    assert np.array_equal(np.asarray(state.theta), np.asarray(resumed.state.theta))
    other = Tuner(tuner.problem, total_steps=TOTAL_STEPS + 1, n_starts=2, seed=0)
    with pytest.raises(ValueError, match="total_steps"):
        other.load_checkpoint(path)
    # a damaged checkpoint (truncated, empty, not an npz) is refused by name, not a traceback
    for damage in (path.read_bytes()[:200], b"", b"pickled? no"):
        path.write_bytes(damage)
        with pytest.raises(ValueError, match=r"checkpoint .*ckpt.npz: damaged or not a tuning "
                                             r"checkpoint"):
            same.load_checkpoint(path)


def test_non_finite_step_is_skipped_and_counted(tuner):
    state = tuner.init_state()
    # start 1 at kp = ki = exp(800) = inf (float64 overflows): its loss or gradient is not finite
    bad = state._replace(theta=state.theta.at[1].set(800.0))
    new, info = tuner.step(bad)
    ok = np.asarray(info.ok)
    assert ok.tolist() == [True, False]
    assert not (np.isfinite(info.loss[1]) and np.all(np.isfinite(info.grad[1])))
    assert np.asarray(new.n_skipped).tolist() == [0, 1]
    assert np.asarray(info.finite).tolist() == [True, False]
    # the skipped update is not applied: the optimiser state (Adam moments, count) is unchanged
    for x, y in zip(jax.tree.leaves(new.opt_state), jax.tree.leaves(bad.opt_state)):
        assert np.array_equal(np.asarray(x)[1], np.asarray(y)[1])
    # default policy "backtrack": back to the best evaluated point (here, never evaluated: its
    # start) with the step size halved; best loss untouched
    assert np.array_equal(np.asarray(new.theta[1]), np.asarray(bad.best_theta[1]))
    assert np.asarray(new.lr_scale).tolist() == [1.0, 0.5]
    assert np.asarray(new.n_backtracked).tolist() == [0, 1]
    assert np.isinf(float(new.best_loss[1]))
    # ... and the other start moved on
    assert not np.array_equal(np.asarray(new.theta[0]), np.asarray(bad.theta[0]))
    assert np.isfinite(float(new.best_loss[0]))


def test_diverged_rollout_gives_nan_loss_not_an_average():
    n = 50
    t = jnp.arange(n) * 1e-3
    z3 = jnp.zeros((n, 3))
    q_ref = jnp.tile(jnp.array([0.0, 0.0, math.pi / 6]), (n, 1))
    traj = Trajectory(t, q_ref + 1e-3, z3, q_ref, z3, z3, z3, z3, z3, z3, z3, z3, z3, z3,
                      jnp.asarray(False), jnp.asarray(jnp.inf))
    loss, terms = trajectory_loss(traj, LossConfig(t_start=0.0))
    assert np.isfinite(loss) and not bool(terms.diverged)
    loss_d, terms_d = trajectory_loss(traj._replace(diverged=jnp.asarray(True)),
                                      LossConfig(t_start=0.0))
    assert np.isnan(loss_d) and bool(terms_d.diverged)
    # in a batch of plant samples one diverged sample makes the aggregate NaN (mean and CVaR)
    both = jax.tree.map(lambda a, b: jnp.stack([a, b]), terms, terms_d)
    for risk in ("mean", "cvar", "geomean", "trimmed"):
        agg, t_agg = aggregate_terms(jnp.stack([loss, loss_d]), both, risk)
        assert np.isnan(agg) and bool(t_agg.diverged)
    # CVaR of finite samples: the mean of the worst ceil(alpha n)
    ok = jax.tree.map(lambda a: jnp.stack([a] * 4), terms)
    agg, _ = aggregate_terms(jnp.array([1.0, 4.0, 2.0, 3.0]), ok, "cvar", 0.5)
    assert float(agg) == 3.5
    # trimmed mean: the worst floor(alpha n) left out (a diverged one still fails the batch,
    # above), at least one sample kept; the left-out sample gets no gradient
    x4 = jnp.array([1.0, 40.0, 2.0, 3.0])
    for alpha, want in ((0.25, 2.0), (0.3, 2.0), (0.2, 11.5), (1.0, 1.0)):
        agg, _ = aggregate_terms(x4, ok, "trimmed", alpha)
        assert float(agg) == pytest.approx(want), alpha
    g = jax.grad(lambda v: aggregate_terms(v, ok, "trimmed", 0.25)[0])(x4)
    np.testing.assert_allclose(np.asarray(g), [1 / 3, 0.0, 1 / 3, 1 / 3])
    # geometric mean: exp of the mean log loss, in the loss's units; its gradient weighs each
    # sample by 1 / its loss (d agg / d l_i = agg / (n l_i))
    x = jnp.array([1.0, 4.0, 2.0, 8.0])
    agg, _ = aggregate_terms(x, ok, "geomean")
    assert float(agg) == pytest.approx(64.0 ** 0.25)
    g = jax.grad(lambda v: aggregate_terms(v, ok, "geomean")[0])(x)
    np.testing.assert_allclose(np.asarray(g), float(agg) / (4 * np.asarray(x)), rtol=1e-12)


def _yaw_trajectory(yaw_error, dt=1e-3):
    n = yaw_error.shape[0]
    t = jnp.arange(n) * dt
    z3 = jnp.zeros((n, 3))
    q_ref = jnp.tile(jnp.array([0.0, 0.0, math.pi / 6]), (n, 1))
    q = q_ref.at[:, 2].add(yaw_error)
    return Trajectory(t, q, z3, q_ref, z3, z3, z3, z3, z3, z3, z3, z3, z3, z3,
                      jnp.asarray(False), jnp.asarray(jnp.inf))


def test_yaw_rate_term_penalises_the_10hz_yaw_mode_not_the_slow_excursion():
    # E_yaw = A sin(2 pi f t) over whole periods: mean((dE/dt)^2) = (2 pi f A)^2 / 2, so the term
    # is that over r^2. The first ups3s tune runs traded the hand-set compound gains' slow yaw
    # excursion (~8e-3 rad, ~0.25 Hz) for a 2e-3 rad oscillation at the ~10 Hz yaw mode; the
    # yaw error term alone favours the oscillation (4e-6/2 < 6.4e-5/2), the rate term must not.
    t = jnp.arange(4000) * 1e-3                      # 4 s: whole periods of 0.25 Hz and 10 Hz
    cfg = LossConfig(t_start=0.0)
    slow = trajectory_loss(_yaw_trajectory(8e-3 * jnp.sin(2 * math.pi * 0.25 * t)), cfg)[1]
    fast = trajectory_loss(_yaw_trajectory(2e-3 * jnp.sin(2 * math.pi * 10.0 * t)), cfg)[1]
    assert float(fast.yaw) < float(slow.yaw)
    for amp, f, terms in ((8e-3, 0.25, slow), (2e-3, 10.0, fast)):
        expected = (2 * math.pi * f * amp) ** 2 / 2 / cfg.yaw_rate_scale**2
        # finite differences at 1 kHz: the 10 Hz sine's difference quotient is low by
        # sinc(pi f dt)^2 ~ 1 - 3e-4; 1e-3 covers that and the window's end effects
        np.testing.assert_allclose(float(terms.yaw_rate), expected, rtol=1e-3)
        np.testing.assert_allclose(float(terms.yaw_rate_rms),
                                   2 * math.pi * f * amp / math.sqrt(2), rtol=1e-3)
    # (2 pi f A)^2 ratio: (10 x 2e-3)^2 / (0.25 x 8e-3)^2 = 100
    np.testing.assert_allclose(float(fast.yaw_rate) / float(slow.yaw_rate), 100.0, rtol=2e-3)
    # the rate scale prices a 10 Hz oscillation as the yaw term does, so with the default weights
    # the rate term costs it w_yaw_rate / w_yaw = 10x what the yaw term alone does
    np.testing.assert_allclose(cfg.w_yaw_rate * float(fast.yaw_rate),
                               10.0 * cfg.w_yaw * float(fast.yaw), rtol=2e-3)


def test_robust_comparison_counts_diverged_samples_and_excludes_them():
    # a stand-in problem whose "rollout" on plant sample (level, bad) has z_c = level from 1 s on
    # and is flagged diverged when bad: statistics over the good samples, the bad ones counted
    from tuning.report import robust_comparison

    class FakeProblem:
        @staticmethod
        def rollout_gains(gains, plant, key):
            level, bad = plant
            n = 2000
            t = jnp.arange(n) * 1e-3
            z3 = jnp.zeros((n, 3))
            q_ref = jnp.tile(jnp.array([0.0, 0.0, math.pi / 6]), (n, 1))
            q = q_ref.at[:, 0].add(gains * level / math.sqrt(2)).at[:, 1].add(
                gains * level / math.sqrt(2))
            return Trajectory(t, q, z3, q_ref, z3, z3, z3, z3, z3, z3, z3, z3, z3, z3,
                              bad, jnp.where(bad, 0.5, jnp.inf))

    levels = jnp.array([1e-3, 2e-3, 3e-3, 4e-3, 50e-3])
    bad = jnp.array([False, False, False, False, True])
    stats = robust_comparison(FakeProblem(), {"g": 1.0}, (levels, bad), refine_substeps=0)["g"]
    assert stats["n_diverged"] == 1 and stats["diverged"] == [4] and stats["n"] == 5
    np.testing.assert_allclose(stats["mean"], 2.5e-3, rtol=1e-9)     # the diverged 5e-2 excluded
    np.testing.assert_allclose(stats["worst"], 4e-3, rtol=1e-9)
    np.testing.assert_allclose(stats["p95"], np.percentile([1e-3, 2e-3, 3e-3, 4e-3], 95), rtol=1e-9)
    assert stats["per_sample"][4] == math.inf


def test_robust_comparison_reruns_unresolved_samples_finer():
    # a stand-in problem: plant sample (level, low) has z_c = level at the problem's step and a
    # chamber minimum of `low` Pa; at a finer step (with_config) z_c = level / 2 and no cavitation.
    # Samples below -10 kPa (and the diverged one) are rerun finer and reported with those values.
    from tuning.report import format_robust_table, robust_comparison
    from ups3s_jax.rollout import RolloutConfig

    class FakeProblem:
        def __init__(self, config=RolloutConfig()):
            self.config = config

        def with_config(self, config):
            return FakeProblem(config)

        def rollout_gains(self, gains, plant, key):
            level, low, bad, flagged = plant
            fine = self.config.substeps > 2
            level = level / 2 if fine else level
            low = jnp.where(fine, 1e5, low)
            bad = bad & (not fine)
            n = 2000
            t = jnp.arange(n) * 1e-3
            z3 = jnp.zeros((n, 3))
            q_ref = jnp.tile(jnp.array([0.0, 0.0, math.pi / 6]), (n, 1))
            q = q_ref.at[:, 0].add(gains * level)
            pressure = jnp.full((n, 3), 2e6).at[5, 1].set(low)
            # the accuracy diagnostic: sample `flagged` is not resolved at the coarse step
            resolved = ~(flagged & (not fine)) & ~bad
            return Trajectory(t, q, z3, q_ref, z3, z3, z3, z3, z3, pressure, pressure + 1e5, z3,
                              z3, z3, bad, jnp.where(bad, 0.5, jnp.inf), jnp.zeros(n),
                              resolved, 0.0, 0)

    levels = jnp.array([1e-3, 2e-3, 3e-3, 4e-3, 5e-3])
    lows = jnp.array([1e5, -2e4, 1e5, -9e3, 1e5])     # sample 1 below -10 kPa, sample 3 above it
    bad = jnp.array([False, False, True, False, False])  # sample 2 diverged at the coarse step
    flagged = jnp.array([False, False, False, False, True])  # the diagnostic flags sample 4
    plants = (levels, lows, bad, flagged)
    stats = robust_comparison(FakeProblem(), {"g": 1.0}, plants)["g"]
    assert stats["refined"] == [1, 2, 4] and stats["n_refined"] == 3
    assert stats["refine_substeps"] == 8
    assert stats["unresolved"] == [4] and stats["n_unresolved"] == 1
    assert stats["n_diverged"] == 0                    # the diverged sample resolves at 8 substeps
    np.testing.assert_allclose(stats["per_sample"], [1e-3, 1e-3, 1.5e-3, 4e-3, 2.5e-3],
                               rtol=1e-9)
    np.testing.assert_allclose(stats["worst"], 4e-3, rtol=1e-9)
    assert "| 3 |" in format_robust_table({"g": stats}) and "-10 kPa" in format_robust_table(
        {"g": stats})
    # off: the coarse values stand, the diverged sample is counted
    raw = robust_comparison(FakeProblem(), {"g": 1.0}, plants, refine_substeps=0)["g"]
    assert raw["n_refined"] == 0 and raw["n_diverged"] == 1 and raw["per_sample"][2] == math.inf
    np.testing.assert_allclose(raw["per_sample"][:2], [1e-3, 2e-3], rtol=1e-9)
    # a problem already at 8 substeps is not rerun
    fine = robust_comparison(FakeProblem(RolloutConfig(substeps=8)), {"g": 1.0}, plants)["g"]
    assert fine["n_refined"] == 0


def test_robust_tuner_keeps_the_final_point_not_the_luckiest_batch():
    # with fresh plant samples every step the loss depends on the draw (42 .. 2236 for the same
    # gains was measured), so the robust defaults neither backtrack on a loss jump nor pick the
    # lowest loss seen: the result is the final theta of the start whose last 5 losses are lowest
    problem = make_problem("pid", horizon=0.3, sensors="ideal", n_plant_samples=2)
    tuner = Tuner(problem, 8, n_starts=2, seed=0)        # nothing is compiled here
    assert (tuner.on_nonfinite, tuner.max_increase, tuner.select) == ("skip", math.inf, "final")
    nominal = Tuner(make_problem("pid", horizon=0.3, sensors="ideal"), 8)
    assert (nominal.on_nonfinite, nominal.max_increase, nominal.select) == ("backtrack", 3.0,
                                                                            "best")
    state = tuner.init_state()
    final = state.theta + jnp.array([[0.1, 0.2], [0.3, 0.4]])
    # start 0 had the luckiest single batch (1.0) but start 1 the lower recent mean
    losses = np.array([[1.0, 50.0], [90.0, 10.0], [90.0, 10.0], [90.0, np.nan], [90.0, 12.0],
                       [90.0, 11.0]])
    state = state._replace(theta=final, best_loss=jnp.array([1.0, 10.0]))
    res = tuner._result(state, {"loss": list(losses)}, 0.0)
    assert res.best_start == 1
    np.testing.assert_array_equal(res.best_theta, np.asarray(final[1]))
    np.testing.assert_allclose(res.best_loss, np.mean([10.0, 10.0, 12.0, 11.0]))


# --------------------------------------------------------------------------- parameterisation


def test_gain_space_round_trip_bounds_and_errors():
    g0 = get_controller("compound").default_gains()
    space = GainSpace(g0, controller_name="compound")
    th = space.theta0
    g = space.to_gains(jnp.asarray(th))
    for f in g0._fields:
        np.testing.assert_allclose(np.asarray(getattr(g, f)), np.asarray(getattr(g0, f)),
                                   rtol=1e-12)
    np.testing.assert_allclose(space.from_gains(g0), th, atol=1e-12)
    # log space: +1 in theta is a factor e on a positive gain; h_v (signed) is linear
    th2 = th.copy()
    th2[space.names.index("K1")] += 1.0
    assert float(space.to_gains(jnp.asarray(th2)).K1) == pytest.approx(math.e * 3e5)
    # tied vector K keeps its zero yaw entry; K[2] can be freed with a positive start
    assert float(space.to_gains(jnp.asarray(th2)).K[2]) == 0.0
    s2 = GainSpace(g0, ["K[2]", "h_v"], init={"K[2]": 100.0},
                   bounds={"K[2]": (1.0, 1e4), "h_v": (-0.01, 0.01)})
    for t in (-50.0, 0.0, 50.0):
        g = s2.to_gains(jnp.array([t, t]))
        assert 1.0 <= float(g.K[2]) <= 1e4 and -0.01 <= float(g.h_v) <= 0.01
    s3 = GainSpace(g0, ["K1"], bounds={"K1": (1e4, 1e6)}, bound_mode="clip")
    assert float(s3.to_gains(s3.project(jnp.array([100.0]))).K1) == pytest.approx(1e6)
    for kwargs, words in [
        (dict(free=["kp"]), ["'kp'", "K1"]),
        (dict(free=["F_Lmax"]), ["F_Lmax", "0.0", "> 0"]),
        (dict(free=["K1"], bounds={"K1": (0.0, 1.0)}), ["bounds['K1']", "0 < lo < hi"]),
        (dict(free=["K1"], bounds={"K1": (1.0, 2.0)}), ["K1", "300000", "outside"]),
        (dict(free=["K1"], init={"K2": 1.0}), ["init['K2']", "free gains"]),
        (dict(free=["K", "K[0]"]), ["'K[0]'", "'K'"]),
        (dict(free=["K1"], bound_mode="box"), ["bound_mode", "'box'", "sigmoid"]),
    ]:
        with pytest.raises(ValueError) as err:
            GainSpace(g0, controller_name="compound", **kwargs)
        for w in words:
            assert w in str(err.value), (w, str(err.value))
    # multi-start draws: row 0 is the hand-set start, the others differ, reproducibly
    a = space.perturb(jax.random.PRNGKey(1), 4)
    b = space.perturb(jax.random.PRNGKey(1), 4)
    assert np.array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(a[0]), th)
    assert not np.allclose(np.asarray(a[1]), th)


# --------------------------------------------------------------------------- robust samples


def test_plant_samples_ranges_and_fixed_validation_set():
    import ups3s_jax as ups

    p = ups.default_params()
    s = PlantSampler()
    plants = sample_plants(jax.random.PRNGKey(3), 64, p, s)
    for i in (0, 17, 63):
        ups.validate_params(take_plant(plants, i))
    bm = np.asarray(plants.bulk_modulus)
    assert bm.shape == (64,) and bm.min() >= 2e8 and bm.max() <= 1.4e9
    scale = np.asarray(plants.platform_mass) / 200.0
    assert scale.min() >= 0.5 and scale.max() <= 2.0
    np.testing.assert_allclose(np.asarray(plants.platform_inertia)[:, 2], 25.0 * scale)
    assert np.all(np.abs(np.asarray(plants.external_torque)) <= 50.0)
    assert np.array_equal(np.asarray(plants.stroke), np.full(64, 0.45))   # unvaried leaves
    v1, v2 = validation_plants(8, p, s), validation_plants(8, p, s)
    assert np.array_equal(np.asarray(v1.bulk_modulus), np.asarray(v2.bulk_modulus))
    assert not np.array_equal(np.asarray(v1.bulk_modulus),
                              np.asarray(sample_plants(jax.random.PRNGKey(0), 8, p,
                                                       s).bulk_modulus))


# --------------------------------------------------------------------------- configuration


def test_config_errors_name_key_value_and_allowed(tmp_path, capsys):
    cases = [
        ({"optimizer": {"learning_rate": -1.0}}, ["optimizer.learning_rate", "-1", "> 0"]),
        ({"steps": 2.5}, ["steps", "2.5", "integer"]),
        ({"controller": "lqr"}, ["controller", "'lqr'", "compound"]),
        ({"colour": 1}, ["colour", "allowed keys", "horizon"]),
        ({"loss": {"w_yaw": -2}}, ["loss.w_yaw", "-2", ">= 0"]),
        ({"robust": {"risk": "max"}}, ["robust.risk", "'max'", "cvar"]),
        ({"robust": {"bulk_modulus": [1e9, 1e8]}}, ["robust.bulk_modulus", "lo <= hi"]),
        ({"free": ["K1", "kp"]}, ["free", "'kp'", "K2"]),
        ({"optimizer": {"schedule": "linear"}}, ["optimizer.schedule", "'linear'", "cosine"]),
        ({"constraints": {"yaw_damping_min": 1.5}}, ["yaw_damping_min", "1.5", "(-1, 1)"]),
        ({"constraints": {"gain_margin_min": 0.5}}, ["gain_margin_min", "0.5", "> 1"]),
        ({"constraints": {"damping": 0.1}}, ["constraints.damping", "yaw_damping_min"]),
    ]
    for values, words in cases:
        with pytest.raises(ValueError) as err:
            config_from_dict(values, "test.toml")
        msg = str(err.value)
        assert msg.startswith("test.toml: key ")
        for w in words:
            assert w in msg, (w, msg)
    # a TOML file, and flags applied on top of it
    path = tmp_path / "tune.toml"
    path.write_text('steps = 7\nfree = ["K1", "k"]\n[optimizer]\nlearning_rate = 0.05\n'
                    '[robust]\nsamples = 4\ntorque = 10\n'
                    '[constraints]\nyaw_damping_min = 0.05\ngain_margin_min = 2\n')
    cfg = load_config(path)
    assert cfg.steps == 7 and cfg.free == ("K1", "k") and cfg.robust.samples == 4
    assert cfg.constraints.yaw_damping_min == 0.05 and cfg.constraints.gain_margin_min == 2.0
    assert cfg.constraints.active == ("yaw_damping_min", "gain_margin_min")
    assert cfg.optimizer.learning_rate == 0.05 and cfg.robust.sampler.torque == 10.0
    cfg2 = config_from_dict({"optimizer": {"warmup_steps": 1}}, "command line", base=cfg)
    assert cfg2.optimizer.learning_rate == 0.05 and cfg2.optimizer.warmup_steps == 1
    path.write_text("horizon = 'long'\n")
    from ups3s.cli import main

    assert main(["tune", "--config", str(path)]) == 1
    err = capsys.readouterr().err
    assert "horizon" in err and "'long'" in err and len(err.strip().splitlines()) == 1
    assert main(["tune", "--steps", "0"]) == 1
    assert "steps = 0" in capsys.readouterr().err
    # file problems name the file (issue 17 class 2): missing, a folder, binary, not TOML
    (tmp_path / "bin.toml").write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
    (tmp_path / "bad.toml").write_text("horizon = = 3")
    for bad, what in ((tmp_path / "none.toml", "not found"), (tmp_path, "is a directory"),
                      (tmp_path / "bin.toml", "is not a text (TOML) file"),
                      (tmp_path / "bad.toml", "not valid TOML")):
        with pytest.raises(ValueError) as err:
            load_config(bad)
        assert str(bad) in str(err.value) and what in str(err.value), str(err.value)
    assert TuneConfig().controller == "compound"


def test_tuned_gains_json_loads_in_simulate(tmp_path):
    from ups3s_jax.control import load_gains

    ctrl = get_controller("compound")
    g = ctrl.default_gains()._replace(K1=jnp.asarray(1.25e5))
    path = write_gains(tmp_path / "g.json", ctrl.name, g, {"tuning": {"loss": 1.0}})
    data = json.loads(path.read_text())
    assert data["controller"] == "compound"
    back = load_gains(path, ctrl)
    assert float(back.K1) == 1.25e5
    np.testing.assert_array_equal(np.asarray(back.K), np.asarray(g.K))


def test_optimizer_config_is_checked():
    with pytest.raises(ValueError, match="clip_norm"):
        make_optimizer(OptimizerConfig(clip_norm=0.0), 10)


def test_yaw_default_is_the_damping_constraint_for_the_impedance_controllers():
    # docs/tuning.md "Yaw-rate term or yaw-damping constraint": ups3s tune's default (yaw =
    # "auto") tunes compound with the yaw-damping limit, no yaw-rate term and bounded gains;
    # PID keeps the yaw-rate term; explicit settings win
    from tuning.config import YAW_DAMPING_DEFAULT
    from tuning.pipeline import _problem

    comp = _problem(TuneConfig(), "compound", (), {}, {})
    assert comp.constraints.yaw_damping_min == YAW_DAMPING_DEFAULT
    assert comp.loss_config.w_yaw_rate == 0.0
    k1 = {e.name: e for e in comp.space.entries}["K1"]
    assert k1.lo is not None and k1.hi is not None and k1.hi / k1.lo > 99
    pid = _problem(TuneConfig(), "pid", (), {}, {})
    assert pid.constraints.size == 0 and pid.loss_config.w_yaw_rate == 10.0
    cfg = config_from_dict({"yaw": "rate-term"}, "test")
    assert _problem(cfg, "compound", (), {}, {}).constraints.size == 0
    cfg = config_from_dict({"constraints": {"yaw_damping_min": -0.02},
                            "loss": {"w_yaw_rate": 3.0}, "bounds": {"K1": [1e5, 1e6]}}, "test")
    own = _problem(cfg, "compound", (), cfg.bounds, {})
    assert own.constraints.yaw_damping_min == -0.02 and own.loss_config.w_yaw_rate == 3.0
    assert {e.name: e for e in own.space.entries}["K1"].lo == 1e5
    with pytest.raises(ValueError, match="yaw"):
        config_from_dict({"yaw": "off"}, "test")
