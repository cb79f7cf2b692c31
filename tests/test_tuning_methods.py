"""Tests of tuning.tune and its methods (tuning/methods.py), the constraints and the handling of
a tuning run in which every rollout fails.

Cost: one PID problem (0.3 s of paper motion, ideal sensors) shared by every rollout test, with
one dict of compiled programs shared between the tune() calls, so each program (forward loss,
value and gradient, Gauss-Newton pieces, CMA-ES's batch, Adam's step) compiles once (~60 s CPU
in all on the 2-core development machine); the constraint test runs on an analytic toy problem
(no rollout).
"""

import dataclasses
import json
import math
import re

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from tuning.constraints import Constraints  # noqa: E402
from tuning.loss import LossConfig, LossTerms, trajectory_loss, trajectory_residuals  # noqa: E402
from tuning.methods import (CMAES, LBFGS, Adam, AugmentedLagrangian, GaussNewton,  # noqa: E402
                            NelderMead, Tolerance, tune)
from tuning.problem import make_problem  # noqa: E402

# Gauss-Newton with Broyden updates (GaussNewton() makes them from 16 parameters on; plain
# Levenberg-Marquardt is covered by the constraint test)
METHODS = [Adam(), LBFGS(), GaussNewton(broyden=3), NelderMead(), CMAES()]


@pytest.fixture(scope="module")
def problem():
    return make_problem("pid", horizon=0.3, sensors="ideal", loss=LossConfig(t_start=0.1))


@pytest.fixture(scope="module")
def programs():
    return {}


def test_methods_are_hashable_values():
    assert GaussNewton() == GaussNewton() and hash(Adam()) == hash(Adam())
    assert LBFGS(memory=5) != LBFGS()
    assert len({Adam(), Adam(), CMAES()}) == 2
    with pytest.raises(ValueError, match="method"):
        tune(None, "lbfgs")                         # a string is not a method value
    with pytest.raises(ValueError, match="tol.rtol"):
        Tolerance(rtol=-1.0)


def test_default_method_is_the_measured_best_per_kind_of_problem(problem):
    # docs/tuning.md "Which method": Gauss-Newton on a deterministic problem; on a robust one
    # (fresh plant samples) Adam for the batch mean, CMA-ES for a risk (no gradient of it needed)
    from tuning.methods import default_method

    assert default_method(problem) == GaussNewton()
    robust = dataclasses.replace(problem, n_plant_samples=2)
    assert default_method(robust) == Adam()
    assert default_method(dataclasses.replace(robust, risk="cvar")) == CMAES()
    assert default_method(dataclasses.replace(problem, risk="cvar")) == LBFGS()


@pytest.mark.parametrize("method", METHODS, ids=lambda m: m.name)
def test_every_method_decreases_the_loss(problem, programs, method):
    res = tune(problem, method, max_evals=14, programs=programs)
    assert res.ok and res.n_evals <= 14 and res.n_failed == 0
    assert math.isfinite(res.start_loss) and res.best_loss < 0.9 * res.start_loss, (
        method, res.start_loss, res.best_loss)
    h = res.history
    assert len(h["loss"]) == res.n_evals == len(h["elapsed_s"])
    # best_loss is the running minimum; elapsed_s is non-decreasing and excludes compile
    np.testing.assert_array_equal(h["best_loss"], np.minimum.accumulate(h["loss"]))
    assert np.all(np.diff(h["elapsed_s"]) >= 0)
    assert h["elapsed_s"][-1] < res.wall_s
    json.dumps(res.summary(), default=float)


def test_residuals_square_to_the_loss():
    # a synthetic rollout (no compile): attitude errors, valve inputs near saturation and a
    # force peak above the loss's limit, so that every term of the loss is non-zero
    from ups3s_jax.rollout import Trajectory

    n = 400
    t = jnp.arange(n) * 1e-3
    rng = np.random.default_rng(0)
    q_ref = jnp.tile(jnp.array([0.0, 0.0, math.pi / 6]), (n, 1))
    q = q_ref + 2e-3 * jnp.asarray(rng.standard_normal((n, 3)))
    u = jnp.asarray(np.clip(rng.normal(0.0, 0.6, (n, 3)), -1, 1))
    force = jnp.asarray(rng.normal(0.0, 800.0, (n, 3))).at[200, 1].set(2600.0)
    z3 = jnp.zeros((n, 3))
    fields = {f: z3 for f in Trajectory._fields}
    fields.update(t=t, q=q, q_ref=q_ref, valve_input=u, actuator_force=force,
                  pressure_a=z3 + 5e6, pressure_b=z3 + 5e6, diverged=jnp.asarray(False),
                  first_bad_time=jnp.asarray(jnp.inf))
    traj = Trajectory(**fields)
    for cfg in (LossConfig(t_start=0.1), LossConfig(t_start=0.1, w_effort=0.3, w_saturation=0.2)):
        r, terms = trajectory_residuals(traj, cfg)
        loss, ref = trajectory_loss(traj, cfg)
        assert float(ref.force) > 1e-3 and float(ref.yaw_rate) > 0 and float(ref.peak) > 0
        np.testing.assert_allclose(float(jnp.sum(r**2)), float(loss), rtol=1e-12)
        np.testing.assert_allclose(float(terms.loss), float(loss), rtol=1e-12)
    r_d, t_d = trajectory_residuals(traj._replace(diverged=jnp.asarray(True)), cfg)
    assert bool(t_d.diverged) and np.all(np.isnan(np.asarray(r_d)))


def test_time_budget_excludes_compile_and_stops(problem, programs):
    res = tune(problem, NelderMead(), max_time_s=0.5, programs=programs)
    assert res.stop_reason.startswith("budget (time)") or res.stop_reason.startswith("converged")
    assert res.history["elapsed_s"][-1] <= 0.5 + 0.2


def test_resume_is_bit_identical(problem, programs, tmp_path):
    # Gauss-Newton-Broyden cut after 3 calls: inside a Broyden phase, so the resumed run
    # rebuilds the phase's Jacobian and residual vectors (the log keeps inner products only)
    for method, cut in ((LBFGS(), 6), (CMAES(), 6), (GaussNewton(broyden=3), 3)):
        full = tune(problem, method, max_evals=12, seed=3, programs=programs)
        ckpt = tmp_path / f"{method.name}.npz"
        part = tune(problem, method, max_evals=cut, seed=3, programs=programs,
                    checkpoint=ckpt)
        assert part.n_evals <= cut and ckpt.exists()
        resumed = tune(problem, method, max_evals=12, seed=3, programs=programs,
                       checkpoint=ckpt, resume=True)
        assert resumed.n_replayed > 0
        if isinstance(method, GaussNewton):
            assert "r" in set(full.history["kind"]) and resumed.compile_s["rebuild on resume"] > 0
        np.testing.assert_array_equal(resumed.history["loss"], full.history["loss"])
        np.testing.assert_array_equal(resumed.best_theta, full.best_theta)
        # a checkpoint of another run is refused, naming what differs
        with pytest.raises(ValueError, match="seed"):
            tune(problem, method, max_evals=12, seed=4, programs=programs, checkpoint=ckpt,
                 resume=True)
    msgs = []
    tune(problem, NelderMead(), max_evals=2, programs=programs,
         checkpoint=tmp_path / "none.npz", resume=True, log=msgs.append)
    assert any("starting fresh" in m for m in msgs)


# --------------------------------------------------------------------------- constraints


class ToyProblem:
    """An analytic stand-in for TuningProblem: loss |theta - a|^2 (residuals theta - a), one
    constraint theta0 + theta1 <= 1 (the 'force' limit), optimum on the constraint."""

    a = np.array([1.0, 2.0])

    def __init__(self):
        self.constraints = Constraints(force_max=1.0)
        self.reference = type("R", (), {"t": jnp.zeros(3)})()
        self.n_plant_samples = 0
        self.space = type("S", (), {"theta0": np.zeros(2),
                                    "to_gains": staticmethod(lambda th: th)})()

    def fingerprint(self):
        return {"toy": 1}

    def _parts(self, theta):
        r = theta - jnp.asarray(self.a)
        loss = jnp.sum(r**2)
        s = theta[0] + theta[1]
        z = jnp.zeros(())
        terms = LossTerms(loss, *([z] * 12), jnp.zeros((), bool), z, jnp.zeros((), bool))
        return r, terms, jnp.stack([s - 1.0]), jnp.stack([s])

    def al_objective(self, theta, key, lam, mu):
        _, terms, g, gt = self._parts(theta)
        pen = jnp.sum(jnp.maximum(0.0, lam + mu * g) ** 2 - lam**2) / (2 * mu)
        return terms.loss + pen, (terms, g, gt)

    def al_value_and_grad(self, theta, key, lam, mu):
        (v, aux), g = jax.value_and_grad(self.al_objective, has_aux=True)(theta, key, lam, mu)
        return v, g, aux

    def al_residuals(self, theta, key, lam, mu):
        r, terms, g, gt = self._parts(theta)
        rc = jnp.maximum(0.0, lam + mu * g) / jnp.sqrt(2 * mu)
        return jnp.concatenate([r, rc]), (terms, g, gt)

    def residual_jacobian(self, theta, key, lam, mu):
        jac, aux = jax.jacfwd(self.al_residuals, has_aux=True)(theta, key, lam, mu)
        r, _ = self.al_residuals(theta, key, lam, mu)
        return jnp.sum(r**2) - jnp.sum(lam**2) / (2 * mu), jac, r, aux


@pytest.mark.parametrize("inner", [LBFGS(), GaussNewton()], ids=lambda m: m.name)
def test_constraints_are_satisfied_on_a_toy_problem(inner):
    # min |theta - (1, 2)|^2 s.t. theta0 + theta1 <= 1: theta* = (0, 1), loss 2, multiplier 2
    res = tune(ToyProblem(), inner, max_evals=400)
    assert isinstance(res.method, AugmentedLagrangian)
    assert res.ok and res.feasibility["feasible"], res.feasibility
    assert res.feasibility["force_max"]["value"] <= 1.0 + 1e-3      # FEASIBILITY_TOL
    np.testing.assert_allclose(res.best_theta, [0.0, 1.0], atol=2e-3)
    np.testing.assert_allclose(res.best_loss, 2.0, rtol=5e-3)
    # unconstrained, the same method goes to (1, 2): the constraint did the work
    free = ToyProblem()
    free.constraints = Constraints()
    res_free = tune(free, inner, max_evals=100)
    np.testing.assert_allclose(res_free.best_theta, ToyProblem.a, atol=1e-4)


def test_checkpoint_every_calls_saves_as_it_goes(tmp_path):
    # `ups3s tune --checkpoint-every N` was accepted and ignored (saves came every 30 s only):
    # a SIGKILL then lost every evaluation; now the log is on disk every N calls (issue 17)
    path = tmp_path / "ckpt.npz"
    on_disk = []

    def watch(done, total, info):
        if path.exists():
            with np.load(path) as z:
                on_disk.append(len(json.loads(str(z["meta"]))["entries"]))
        else:
            on_disk.append(0)

    free = ToyProblem()
    free.constraints = Constraints()
    tune(free, NelderMead(), max_evals=6, checkpoint=path, checkpoint_every_calls=2,
         progress=watch)
    # progress runs before the save of the same call: after calls 2, 4 the file holds 2, 4
    assert on_disk[:5] == [0, 0, 2, 2, 4], on_disk
    on_disk.clear()
    path.unlink()
    tune(free, NelderMead(), max_evals=6, checkpoint=path, progress=watch)  # by time only
    assert set(on_disk) == {0} and path.exists()                         # and at the end


def test_yaw_damping_constraint_is_satisfied_on_a_small_problem():
    # compound, 0.2 s, one free gain (v_min: lowering it raises the friction-free yaw mode's
    # damping ratio, -0.044 hand-set); the limit -0.035 is violated at the start. Nelder-Mead
    # inside the augmented Lagrangian: one compiled program (rollout + linearisation), no
    # derivative program. The result must hold the limit and the report must say so.
    from tuning.constraints import loop_values

    limit = -0.035
    problem = make_problem("compound", horizon=0.2, sensors="ideal", free=["v_min"],
                           loss=LossConfig(t_start=0.05),
                           constraints=Constraints(yaw_damping_min=limit))
    # jitted: one compile (op by op, the linearisation took longer than this whole test)
    yaw_damping = jax.jit(lambda gains: loop_values(problem.nominal, problem.controller, gains,
                                                    margin=False)[0])
    zeta0 = float(yaw_damping(problem.controller.default_gains()))
    assert zeta0 < limit - 5e-3, zeta0
    res = tune(problem, AugmentedLagrangian(NelderMead(initial_step=0.2), inner_evals=15),
               max_evals=90)
    assert isinstance(res.method, AugmentedLagrangian) and res.ok, res.message
    rep = res.feasibility["yaw_damping_min"]
    assert res.feasibility["feasible"] and rep["satisfied"], res.feasibility
    assert rep["limit"] == limit and rep["value"] >= limit - 0.05 * 1e-3   # FEASIBILITY_TOL
    zeta = float(yaw_damping(res.best_gains))
    np.testing.assert_allclose(zeta, rep["value"], rtol=1e-6)
    assert res.history["max_violation"][0] > 0          # the start was infeasible


# --------------------------------------------------------------------------- all diverge


def test_tuning_where_every_rollout_diverges(tmp_path):
    # kp bounded to 1e5..1e6 1/m: every PID rollout diverges (the hand-set kp is 30)
    from tuning.config import config_from_dict
    from tuning.pipeline import run_tune

    out = tmp_path / "tune"
    cfg = config_from_dict({"controller": "pid", "horizon": 0.35, "method": "nelder-mead",
                            "max_evals": 4, "eval_duration": 1.05, "sensors": "ideal",
                            "free": ["kp"], "bounds": {"kp": [1e5, 1e6]},
                            "init": {"kp": 5e5}, "out": str(out), "pid_baseline": False})
    msgs = []
    r = run_tune(cfg, log=msgs.append, progress=False)
    assert r["status"] == "failed"
    assert any("tuning failed" in m and "not tuned" in m for m in msgs), msgs
    assert not (out / "pid_tuned_gains.json").exists()          # nothing presented as tuned
    table = (out / "table.md").read_text()
    assert "tuning failed" in table and "hand-set" in table
    text = (out / "summary.json").read_text()
    assert "Infinity" not in text and "NaN" not in text
    summary = json.loads(text)                                   # strict JSON
    assert summary["status"] == "failed" and summary["tuning"]["pid"]["status"] == "failed"
    assert summary["tuning"]["pid"]["best_loss"] is None
    assert (out / "loss_curve.png").stat().st_size > 0


# --------------------------------------------------------------------------- Ctrl-C


def test_ctrl_c_during_tune_keeps_the_checkpoint_and_the_rerun_resumes(tmp_path, capsys,
                                                                       monkeypatch):
    # issue 17 class 6: `ups3s tune` interrupted after its first evaluation: one line, exit
    # 130, no traceback, no temporary file, and the checkpoint holds the finished evaluation
    # (saved on the interrupt, not only every 30 s), so `--resume` continues from it
    import re

    from tuning import report
    from ups3s.cli import main

    def interrupt(self, step, total, info):
        raise KeyboardInterrupt

    out = tmp_path / "tune"
    argv = ["tune", "--controller", "pid", "--no-pid", "--horizon", "0.31", "--method",
            "nelder-mead", "--max-evals", "3", "--eval-duration", "1.01", "--sensors", "ideal",
            "--out", str(out)]
    monkeypatch.setattr(report.ProgressBar, "__call__", interrupt)
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 130
    assert f"ups3s tune: interrupted: the checkpoints in {out} are kept; rerun the same " \
           "command with --resume to continue" in err, err
    assert "Traceback" not in err
    assert (out / "checkpoint_pid.npz").exists()
    assert not [p for p in out.rglob("*") if ".tmp" in p.name]
    monkeypatch.undo()
    rc = main(argv + ["--resume", "--quiet"])
    text = capsys.readouterr().out
    assert rc == 0
    m = re.search(r"resuming from .*checkpoint_pid.npz \((\d+) logged calls\)", text)
    assert m and int(m.group(1)) >= 1, text
    assert (out / "pid_tuned_gains.json").exists()


def test_a_damaged_checkpoint_is_refused_by_name(tmp_path):
    # issue 17 class 3: a cut-off or foreign file is named, not a BadZipFile / "pickled data"
    from tuning.methods import load_log

    path = tmp_path / "checkpoint_pid.npz"
    for damage, what in ((b"PK\x03\x04 cut off", "not a complete .npz file"),
                         (b"\x00garbage", "not an .npz file")):
        path.write_bytes(damage)
        with pytest.raises(ValueError) as err:
            load_log(path, {})
        assert str(err.value).startswith(f"checkpoint {path}: damaged or not a tuning "
                                         f"checkpoint ({what}") and "delete it" in str(err.value)


# --------------------------------------------------------------------------- benchmark bounds


def test_benchmark_problems_bound_positive_gains_so_every_result_is_a_gains_file(tmp_path):
    # tuning/compare.py METHOD_PROBLEMS: (i), (iii), (iv) bound every positive free gain to
    # hand-set /10..x10 (the rule of `ups3s tune`'s yaw default); unbounded, the tuners drove
    # K1, K2, C to ~0, which a gains file refuses. Any theta (here +-60 in every coordinate)
    # maps into the box, so the tuned result of every problem saves and loads as a gains file;
    # the benchmark's own stored results (benchmarks/results/tuning_methods_*_gains.json) load.
    import pathlib

    from ups3s_jax.control import load_gains, read_gains_file, save_gains
    from tuning.compare import METHOD_PROBLEMS, _bounds_of, method_problem, perturbed_start

    for pname in ("compound", "rich", "robust", "robust-cvar"):
        p = method_problem(pname, horizon=0.31, n_plant_samples=2)
        hand = p.space.positive_start()
        assert hand and all(e.kind != "log" or (e.lo, e.hi) == pytest.approx(
            (hand[e.name] / 10, hand[e.name] * 10)) for e in p.space.entries), pname
        for t in (-60.0, 60.0):
            g = p.space.to_gains(jnp.full(p.space.size, t))
            path = save_gains(tmp_path / f"{pname}.json", p.controller, g)
            back = load_gains(path, p.controller)
            for f in g._fields:
                np.testing.assert_allclose(np.asarray(getattr(back, f)),
                                           np.asarray(getattr(g, f)), rtol=1e-12)
        # a perturbed start lies inside the box and differs from the hand-set one
        th1 = perturbed_start(p.space, 1)
        assert np.all(np.isfinite(th1)) and not np.allclose(th1, p.space.theta0)
    assert all(e.lo is None for e in method_problem("pid", horizon=0.31).space.entries)
    # the tail-trained and geometric-mean robust variants differ from "robust" only in their
    # batch aggregation
    r, c, gm = (method_problem(n, horizon=0.31)
                for n in ("robust", "robust-cvar", "robust-geomean"))
    assert (r.risk, c.risk, c.cvar_alpha, gm.risk) == ("mean", "cvar", 0.25, "geomean")
    for v in (c, gm):
        assert v.n_plant_samples == r.n_plant_samples == 16
        assert _bounds_of(v.space) == _bounds_of(r.space)
    # the trimmed-mean and score-window variants of the 3 s reverse-mode problem differ from it
    # only in the batch aggregation (one plant of 16 left out) and in the loss window
    r3, tr, w1 = (method_problem(n) for n in ("robust-3s-reverse", "robust-3s-reverse-trim",
                                              "robust-3s-reverse-w1"))
    assert (tr.risk, tr.cvar_alpha * tr.n_plant_samples, w1.risk) == ("trimmed", 1.0, "mean")
    assert (r3.loss_config.t_start, w1.loss_config.t_start) == (0.2, 1.0)
    assert w1.loss_config._replace(t_start=0.2) == r3.loss_config
    for v in (tr, w1):
        assert (v.horizon, v.grad_mode, v.n_plant_samples) == (3.0, "reverse", 16)
        assert _bounds_of(v.space) == _bounds_of(r3.space)
    results = pathlib.Path(__file__).parents[1] / "benchmarks" / "results"
    for pname in METHOD_PROBLEMS:
        path = results / f"tuning_methods_{pname}_gains.json"
        ctrl = method_problem(pname, horizon=0.31, n_plant_samples=2).controller
        labels = list(read_gains_file(path).data["candidates"])
        assert labels, path
        for label in labels:
            load_gains(f"{path}#{label}", ctrl)
        load_gains(path, ctrl)


class NoisyToyProblem(ToyProblem):
    """A stochastic toy (no rollout): each key draws a batch of 4 'plants', residuals
    (theta - a - z_i) / 2 with z_i ~ N(0, 0.5^2) per axis, so the population optimum is a and
    one batch's optimum is a plus its noise. Failures as the trust rule makes them (NaN,
    ``unresolved``, tuning/problem.py): every point where theta1 > 2.3 (trials out there must be
    rejected), and every point on one batch in ten."""

    def __init__(self):
        super().__init__()
        self.constraints = Constraints()
        self.n_plant_samples = 4

    def _parts(self, theta, key=None):
        kz, kb = jax.random.split(key)
        z = 0.5 * jax.random.normal(kz, (4, 2), theta.dtype)
        r = (theta[None, :] - jnp.asarray(self.a) - z) / 2.0
        bad = (theta[1] > 2.3) | (jax.random.uniform(kb) < 0.1)
        r = jnp.where(bad, jnp.nan, r).reshape(-1)
        loss = jnp.sum(r**2)
        zz = jnp.zeros(())
        terms = LossTerms(loss, *([zz] * 12), jnp.zeros((), bool), zz, bad)
        return r, terms, jnp.zeros(0), jnp.zeros(0)

    def al_objective(self, theta, key, lam, mu):
        _, terms, g, gt = self._parts(theta, key)
        return terms.loss, (terms, g, gt)

    def al_residuals(self, theta, key, lam, mu):
        r, terms, g, gt = self._parts(theta, key)
        return r, (terms, g, gt)


def test_sample_averaged_gauss_newton_finds_the_population_optimum_and_keeps_the_trust_rule():
    # fixed batch (SAA on 4 samples) lands on that batch's optimum; the aggregated models of
    # fresh batches (GaussNewton.aggregate) land near the population one, a = (1, 2)
    prob = NoisyToyProblem()
    programs = {}           # "f" and "gn" compile once for the six runs
    errs = {}
    for label, method in (("fixed", GaussNewton()),
                          ("aggregated", GaussNewton(resample=True, aggregate=0.95))):
        e = []
        for seed in range(3):
            res = tune(prob, method, max_evals=240, seed=seed, programs=programs)
            assert res.ok
            e.append(np.linalg.norm(res.best_theta - prob.a))
            if label == "aggregated":
                # the run reports its counts; it met failures and took no step into the
                # failure region theta1 > 2.3
                m = re.search(r"accepted (\d+) \(of which the current point failed on the "
                              r"batch (\d+)\), rejected (\d+), trial failed (\d+)",
                              res.stop_reason)
                assert m and int(m[1]) > 0 and int(m[4]) > 0, res.stop_reason
                assert res.n_failed > 0
                assert res.best_theta[1] <= 2.3
        errs[label] = float(np.median(e))
    assert errs["aggregated"] < 0.5 * errs["fixed"], errs


class _ToySpace:
    """The two-parameter unbounded space the Tuner (Adam) needs: start 0, no projection."""

    theta0 = np.zeros(2)
    size = 2

    @staticmethod
    def to_gains(theta):
        return theta

    @staticmethod
    def project(theta):
        return theta

    @staticmethod
    def perturb(key, n, sigma=0.3, include_center=True, center=None):
        return jnp.zeros((n, 2))


class AdamToyProblem(NoisyToyProblem):
    """NoisyToyProblem with the space Adam's Tuner needs (its al_value_and_grad is ToyProblem's,
    on the noisy objective)."""

    def __init__(self):
        super().__init__()
        self.space = _ToySpace()

    def fingerprint(self):
        return {"toy": "adam"}


def test_adam_retreats_from_failed_batches_and_averages_its_tail():
    # Adam at lr 0.2 overshoots theta1 = 2 into the failure region theta1 > 2.3: with "skip"
    # (redraw where it failed) every later batch fails there; "retreat" goes back to the last
    # resolved point with half the step, so only the random one-in-ten failures remain
    prob = AdamToyProblem()
    programs = {}            # one compiled step serves every Adam here (Adam._step_key)
    runs = {}
    for rule in ("skip", "retreat"):
        runs[rule] = [tune(prob, Adam(learning_rate=0.2, on_failure=rule), max_evals=120,
                           seed=seed, programs=programs) for seed in range(3)]
    failed = {k: np.median([r.n_failed for r in v]) for k, v in runs.items()}
    assert failed["retreat"] < 0.3 * failed["skip"], failed
    for r in runs["retreat"]:
        assert r.ok and r.best_theta[1] <= 2.3
        np.testing.assert_array_equal(r.best_theta, r.alternatives["final"])
    # at a constant learning rate (final_fraction 1) the iterates keep moving by ~lr around the
    # optimum a = (1, 2); the mean of the last quarter's resolved iterates (tail averaging)
    # lands several times closer to it than the final iterate
    const = Adam(learning_rate=0.2, on_failure="retreat", final_fraction=1.0)
    res = [tune(prob, const, max_evals=120, seed=seed, programs=programs) for seed in range(3)]

    def err(label):
        return np.median([np.linalg.norm(r.alternatives[label] - prob.a) for r in res])

    assert err("tail-average 0.25") < 0.5 * err("final"), (err("tail-average 0.25"),
                                                            err("final"))
    # average=0.25 returns that tail average (the same run otherwise: same key stream)
    avg = tune(prob, dataclasses.replace(const, average=0.25), max_evals=120, seed=0,
               programs=programs)
    np.testing.assert_array_equal(avg.best_theta, res[0].alternatives["tail-average 0.25"])
    with pytest.raises(ValueError, match="on_failure"):
        Adam(on_failure="drop")


class StepToyProblem(AdamToyProblem):
    """AdamToyProblem whose random one-in-three failures are the step's (they happen at the
    RolloutConfig's default 2 substeps, not at 8 or more): what Adam's refine_substeps
    recomputes."""

    def __init__(self, config=None):
        super().__init__()
        from ups3s_jax.rollout import RolloutConfig
        self.config = config or RolloutConfig()

    def with_config(self, config):
        return StepToyProblem(config)

    def _parts(self, theta, key=None):
        kz, kb = jax.random.split(key)
        z = 0.5 * jax.random.normal(kz, (4, 2), theta.dtype)
        r = ((theta[None, :] - jnp.asarray(self.a) - z) / 2.0).reshape(-1)
        bad = (jax.random.uniform(kb) < 1 / 3) & (self.config.substeps < 8)
        r = jnp.where(bad, jnp.nan, r)
        zz = jnp.zeros(())
        terms = LossTerms(jnp.sum(r**2), *([zz] * 12), jnp.zeros((), bool), zz, bad)
        return r, terms, jnp.zeros(0), jnp.zeros(0)


def test_adam_recomputes_a_failed_batch_at_a_finer_step():
    prob = StepToyProblem()
    programs = {}
    plain = tune(prob, Adam(), max_evals=60, seed=0, programs=programs)
    assert plain.n_failed > 10                      # one batch in three fails and is skipped
    res = tune(prob, Adam(refine_substeps=8), max_evals=60, seed=0, programs=programs)
    kinds = np.asarray(res.history["kind"])
    failed = np.asarray(res.history["failed"], bool)
    fine = np.char.startswith(kinds.astype(str), "adam-fine8")
    # every failed batch (and only those; but for one at the very end of the budget) was
    # computed again at 8 substeps, right after, and resolved there
    after = np.flatnonzero(failed) + 1
    assert np.array_equal(np.flatnonzero(fine), after[after < failed.size])
    assert fine.sum() > 5 and not failed[fine].any()
    # the same key stream: the coarse evaluations agree with the plain run's up to the first
    # failure, where the plain run skipped a step and this one took it
    first = int(np.flatnonzero(failed)[0])
    np.testing.assert_array_equal(np.asarray(res.history["loss"])[:first + 1],
                                  np.asarray(plain.history["loss"])[:first + 1])
    with pytest.raises(ValueError, match="refine_substeps"):
        Adam(refine_substeps=-1)


def test_gains_files_of_the_benchmark_refuse_float32(tmp_path):
    """Writing a study's gains files in float32 would round every gain to ~7 digits (seen when
    a merge was run from a script without jax_enable_x64): refused by name."""
    from tuning.compare import method_problem, save_run_gains

    p = method_problem("pid", horizon=0.31)
    runs = [{"status": "ok", "best_loss": 1.0, "method": "adam", "seed": 0,
             "gains": p.space.describe(p.space.theta0)}]
    with jax.enable_x64(False):
        with pytest.raises(RuntimeError, match="save_run_gains needs float64"):
            save_run_gains(tmp_path / "g32.json", p, runs)
    assert not (tmp_path / "g32.json").exists()
    assert save_run_gains(tmp_path / "g64.json", p, runs).exists()
