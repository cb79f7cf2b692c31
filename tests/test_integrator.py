"""Low-pressure physics (mixture bulk modulus) and the rollout's solver and accuracy diagnostic
(docs/model.md sections 4 and 6)."""

import json
import pathlib
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ups3s_jax as ups
from ups3s_jax import hydraulics as hyd
from ups3s_jax.integrate import ETDRK4, RK4, RK4Embedded, SOLVERS, etd_weights, integrate_fixed
from ups3s_jax.metrics import error_report
from ups3s_jax.rollout import (RESOLVED_ERROR, RolloutConfig, accuracy_line,
                              accuracy_summary, reference_samples, run_closed_loop)
from ups3s_jax.simulation import UnresolvedStepWarning

P = ups.default_params()
DATA = pathlib.Path(__file__).parent / "data"


# --- mixture bulk modulus ------------------------------------------------------------------

def test_mixture_modulus_limits():
    e, pv = float(P.bulk_modulus), float(P.cavitation_pressure)
    n, alpha, patm = (float(P.air_polytropic_index), float(P.air_fraction),
                      float(P.atmospheric_pressure))
    # high pressure: the liquid's modulus, softened by the air left at that pressure:
    # 1 - E/E' ~ alpha p_atm E' / (n P^2) (0.5 % at the nominal 3.9 MPa, 0.07 % at supply)
    for pres in (3.856e6, 1.01e7):
        ratio = float(hyd.effective_bulk_modulus(pres, P)) / e
        assert 1.0 - ratio == pytest.approx(alpha * patm * e / (n * pres**2), rel=0.05)
    # the definition of the bulk modulus, E = -V dP/dV, for a volume of liquid (constant
    # modulus E') holding undissolved air that follows p V^n = const (alpha of the liquid's
    # volume at p_atm), with the air's pressure P - p_v: an independent
    # derivation of the mixture law (it differs only by the liquid's own compression, < 1 %,
    # and, below ~6 p_v, by the law's smooth floor)
    def volume(pres):
        liquid = jnp.exp(-(pres - patm) / e)
        return liquid + alpha * (patm / (pres - pv)) ** (1.0 / n)

    for pres in (10 * pv, 1e5, 1e6, 1e7):
        definition = -volume(pres) / jax.grad(volume)(pres)
        assert float(hyd.effective_bulk_modulus(pres, P)) == pytest.approx(float(definition),
                                                                           rel=0.02), pres
    # so near p_v the modulus vanishes like the air's (gas law): E ~ n (P - p_v) / theta
    # positive everywhere, also below p_v and below zero (an integrator's overshoot recovers)
    grid = jnp.concatenate([-jnp.logspace(2, 6, 20), jnp.linspace(0.0, 2e7, 200)])
    mod = hyd.effective_bulk_modulus(grid, P)
    assert bool(jnp.all(mod > 0)) and bool(jnp.all(jnp.isfinite(jax.vmap(jax.grad(
        lambda x: hyd.effective_bulk_modulus(x, P)))(grid))))
    # increasing in P (stiffer under pressure) and bounded by the liquid's
    assert bool(jnp.all(jnp.diff(mod[20:]) > 0)) and bool(jnp.all(mod <= e))
    # no air: the liquid, a constant modulus
    pure = P.replace(air_fraction=jnp.asarray(0.0))
    np.testing.assert_allclose(hyd.effective_bulk_modulus(grid[20:], pure), e, rtol=1e-14)
    # adiabatic air is stiffer than isothermal air near the floor (n = 1.4 and less air volume
    # at the same pressure)
    adiabatic = P.replace(air_polytropic_index=jnp.asarray(1.4))
    assert (float(hyd.effective_bulk_modulus(20 * pv, adiabatic))
            > 1.4 * float(hyd.effective_bulk_modulus(20 * pv, P)))


def test_mixture_parameters_validated():
    with pytest.raises(ValueError, match="air_fraction"):
        ups.validate_params(P.replace(air_fraction=jnp.asarray(-0.1)))
    with pytest.raises(ValueError, match="air_polytropic_index"):
        ups.validate_params(P.replace(air_polytropic_index=jnp.asarray(2.0)))
    with pytest.raises(ValueError, match="cavitation_pressure"):
        ups.validate_params(P.replace(cavitation_pressure=jnp.asarray(2e5)))


def test_nominal_results_close_to_previous_law():
    """The nominal plant's chambers stay above 1.7 MPa, where the mixture is within 0.6 % of the
    liquid: mean and peak z_c over 1-3 s move by < 0.5 % from the previous law's results
    (tests/data/nominal_before_gas_law.json, measured: PID +0.32 %, compound -0.03 % mean).
    The peak leg force is set by the start-up transient and moves more (< 15 %)."""
    ref = json.loads((DATA / "nominal_before_gas_law.json").read_text())["results"]
    for name in ("pid", "compound"):
        traj = ups.simulate(P, name, duration=3.0)
        stats = error_report(traj, t_start=1.0).after_transient
        old = ref[name]
        assert float(stats.zc_mean) == pytest.approx(old["zc_mean"], rel=5e-3), name
        assert float(stats.zc_peak) == pytest.approx(old["zc_peak"], rel=5e-3), name
        peak_force = float(jnp.max(jnp.abs(traj.actuator_force)))
        assert peak_force == pytest.approx(old["peak_force"], rel=0.15), name
        assert float(jnp.minimum(traj.pressure_a.min(), traj.pressure_b.min())) > 1.5e6


# --- solvers --------------------------------------------------------------------------------

def test_solvers_are_hashable_values():
    assert RK4Embedded() == RK4Embedded() and hash(RK4Embedded()) == hash(RK4Embedded())
    assert RK4() != RK4Embedded()
    assert RolloutConfig() == RolloutConfig() and hash(RolloutConfig()) == hash(RolloutConfig())
    assert set(SOLVERS) == {"rk4", "rk4_embedded", "etdrk4"}
    with pytest.raises(ValueError, match="substeps"):
        RK4().integrate(lambda s: s, jnp.ones(2), 1e-3, 0)


def test_embedded_error_estimate_is_third_order_and_rk4_states_unchanged():
    # y' = -y^2 + sin(y): the estimate (h/6)(k4 - k5) falls like h^4 (third-order embedded pair)
    rhs = lambda y: -y * y + jnp.sin(y)  # noqa: E731
    y0 = jnp.asarray(1.3)
    errs = []
    for h in (0.1, 0.05, 0.025):
        new, err = RK4Embedded().integrate(rhs, y0, h, 1)
        ref = integrate_fixed(rhs, y0, h, 1)
        assert float(new) == float(ref)                  # the same RK4 states, bit for bit
        errs.append(float(err))
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all((orders > 3.7) & (orders < 4.3)), orders
    assert RK4().integrate(rhs, y0, 0.1, 2)[1] is None
    # several substeps: the largest per-component estimate over them
    _, e2 = RK4Embedded().integrate(rhs, y0, 0.1, 2)
    _, e_first = RK4Embedded().integrate(rhs, y0, 0.05, 1)
    assert float(e2) >= float(e_first)
    # the rollout's one-loop pass (stage tables) and its written-out forms (stage_loop=False:
    # a substep loop, or no loop) give the same states and estimate
    norm = lambda e: jnp.abs(e)  # noqa: E731
    looped = RK4Embedded().integrate_checked(rhs, y0, 0.2, 3, norm)
    for unroll in (1, 3):
        out = RK4Embedded().integrate_checked(rhs, y0, 0.2, 3, norm, unroll=unroll,
                                              stage_loop=False)
        np.testing.assert_allclose([float(out[0]), float(out[1])],
                                   [float(looped[0]), float(looped[1])], rtol=1e-14)
    assert float(looped[0]) == float(integrate_fixed(rhs, y0, 0.2, 3))   # RK4's states


def test_reverse_mode_through_the_rematerialised_tick_matches_finite_differences():
    # the rollout's tick in reverse mode (checkpointed tick saving only the stage states, each
    # right-hand side of the stage loop rematerialised: rollout.loop_ticks, integrate_tick)
    # against central differences, 20 ticks with the valves moving; measured agreement 4e-10
    # relative
    from ups3s_jax.plant import initial_state, state_components
    from ups3s_jax.rollout import _SAVE_STAGE_STATES, integrate_tick

    s0 = state_components(initial_state(ups.home_attitude(P), P))
    u = s0.spool_position + 0.3 * jnp.sin(jnp.arange(20)[:, None] * 0.3 + jnp.arange(3))
    config = RolloutConfig()

    def loss(u, modulus):
        p = P.replace(bulk_modulus=modulus)
        tick = jax.checkpoint(lambda s, uu: (integrate_tick(p, s, uu, None, config)[0], None),
                              policy=_SAVE_STAGE_STATES)
        s, _ = jax.lax.scan(tick, s0, u)
        return s.q[0] * 1e3 + s.q[1] ** 2 * 1e4 + s.pressure_a[0] * 1e-7

    g_u, g_m = jax.jit(jax.grad(loss, argnums=(0, 1)))(u, P.bulk_modulus)
    f = jax.jit(loss)
    m, h = P.bulk_modulus, 1e-5 * P.bulk_modulus
    np.testing.assert_allclose(float(g_m), float((f(u, m + h) - f(u, m - h)) / (2 * h)),
                               rtol=1e-5)
    e = jnp.zeros_like(u).at[7, 1].set(1e-6)
    np.testing.assert_allclose(float(g_u[7, 1]), float((f(u + e, m) - f(u - e, m)) / 2e-6),
                               rtol=1e-5)


def test_rollout_diagnostic_pid_kp3000_warns_and_refinement_improves_it():
    # issue 17.7: PID with kp = 3000 saturates the valves and pulls chambers to the vapour
    # pressure; at the default step (2 substeps) the estimate exceeds the tolerance early on
    pid = ups.control.get_controller("pid")
    hot = pid.default_gains()._replace(kp=jnp.asarray(3000.0))
    with pytest.warns(UnresolvedStepWarning, match="substeps"):
        plain = ups.simulate(P, pid, hot, duration=0.3)          # the default: flagged
    s = accuracy_summary(plain)
    assert s["resolved"] is False and s["max_local_error"] > RESOLVED_ERROR
    assert 0.0 <= s["worst_error_time"] < 0.3 and s["unresolved_ticks"] >= 1
    assert plain.local_error.shape == (300,) and int(plain.refined_ticks) == 0
    # the optional in-scan refinement of those ticks (16 substeps): nearer the 16x finer fixed
    # step, every tick within the tolerance after it, but still flagged (refinement improves a
    # rollout, it does not certify it: docs/model.md section 6) and warned about
    with pytest.warns(UnresolvedStepWarning, match="refined"):
        traj = ups.simulate(P, pid, hot, duration=0.3, config=RolloutConfig(refine_substeps=16))
    with warnings.catch_warnings():
        warnings.simplefilter("error", UnresolvedStepWarning)
        fine = ups.simulate(P, pid, hot, duration=0.3,
                            config=RolloutConfig(substeps=32, refine_substeps=0))
    assert not bool(traj.resolved) and 0 < int(traj.refined_ticks) < 300
    assert float(jnp.max(traj.local_error)) <= RESOLVED_ERROR
    assert "refined" in accuracy_line(traj) and "NOT RESOLVED" in accuracy_line(traj)
    dev = lambda tr: float(jnp.max(jnp.abs(tr.q - fine.q)))  # noqa: E731
    assert dev(traj) < 0.5 * dev(plain), (dev(traj), dev(plain))
    # the old RK4 path: the states of the unrefined run, no estimate, no warning (to 1 ulp:
    # with the friction switching estimate in the tick XLA fuses the program differently; with
    # RolloutConfig(switch_estimate=False) they are equal bit for bit)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UnresolvedStepWarning)
        rk4 = ups.simulate(P, pid, hot, duration=0.3,
                           config=RolloutConfig(solver=RK4(), refine_substeps=0))
    np.testing.assert_allclose(np.asarray(rk4.q), np.asarray(plain.q), rtol=1e-12, atol=1e-15)
    assert accuracy_summary(rk4)["resolved"] is None
    # the hand-set gains on the nominal plant are resolved, far inside the tolerance
    nominal = ups.simulate(P, pid, duration=0.3)
    assert bool(nominal.resolved) and int(nominal.refined_ticks) == 0
    assert float(jnp.max(nominal.local_error)) < 1e-2 * RESOLVED_ERROR


def test_estimate_bounds_the_local_error_at_a_coulomb_friction_reversal():
    # docs/model.md section 6, "The estimate at friction reversals": one default tick in which
    # the legs' velocities reverse (leg 0 from -30 mm/s, driven back by +3 MPa in its cap
    # chamber; legs 1 and 2 from rest), E' = 4.66e8 Pa as sweep sample 228. The Coulomb term
    # F_c tanh(x2 / v_c) switches within a fraction of a substep; the embedded estimate compares
    # two rates at the step's end and misses it (measured: 140x too small), the friction
    # quadrature estimate bounds it (1.15x the true error)
    from ups3s_jax.dynamics import mechanism_terms
    from ups3s_jax.plant import friction_switch_error_components, initial_state, state_components
    from ups3s_jax.rollout import error_scale, integrate_tick
    p = P.replace(bulk_modulus=jnp.asarray(4.66e8))
    home = state_components(initial_state(ups.home_attitude(p), p))
    jac = np.stack([np.asarray(j) for j in mechanism_terms(home.q, p).jacobian], -1)  # J[leg, r]
    u = jnp.zeros(3)

    def start(x2, dp):
        w = np.linalg.solve(jac, np.asarray(x2))
        return home._replace(omega=tuple(jnp.asarray(x) for x in w),
                             pressure_a=home.pressure_a + jnp.asarray(dp))

    tick = jax.jit(lambda s, cfg: integrate_tick(p, s, u, None, cfg), static_argnums=1)
    fine_cfg = RolloutConfig(substeps=32)

    def true_and_estimates(s):
        """(true scaled local error, the tick's estimate, its friction switching part)"""
        (ours, (est, _)), (fine, _) = tick(s, RolloutConfig()), tick(s, fine_cfg)
        scale = error_scale(s, p)
        true = max(float(jnp.max(jnp.abs(a - b) / c)) for a, b, c in
                   zip(jax.tree.leaves(ours), jax.tree.leaves(fine), jax.tree.leaves(scale)))
        switch = max(float(x) for x in friction_switch_error_components(s, ours, p, 1e-3, 2))
        return true, float(est), switch

    reversal = start([-0.03, 0.0, 0.0], [3e6, 0.0, 0.0])
    true, est, switch = true_and_estimates(reversal)
    assert true > 1e-4                       # a local error the diagnostic must see
    # the estimate is the switching part (the embedded one alone: 3.0e-6, 140x too small) and
    # bounds the true error (to the envelope's margin)
    assert est == pytest.approx(switch, rel=1e-9) and est >= 0.8 * true, (est, switch, true)
    # refinement: the tick over a tolerance below the estimate is integrated at 16 substeps,
    # which leaves it much nearer the 32-substep tick, with its own estimate below the tolerance
    cfg = RolloutConfig(refine_substeps=16, error_tolerance=0.5 * est)
    refined, (est_fine, was_refined) = tick(reversal, cfg)
    fine = tick(reversal, fine_cfg)[0]
    dev = float(jnp.max(jnp.abs(jnp.stack(refined.omega) - jnp.stack(fine.omega))))
    assert bool(was_refined) and float(est_fine) < 0.5 * est and dev < 0.1 * true, dev
    # no leg near zero velocity: the friction is flat over the tick, the switching part
    # vanishes and the estimate is the embedded one
    _, est, switch = true_and_estimates(start([-0.05, 0.04, 0.06], [3e5, 0.0, 0.0]))
    assert switch < 1e-6 * est, (switch, est)


def test_quantised_loop_amplifies_a_perturbation_the_smooth_loop_keeps():
    # The short version of the sweep verification's finding (docs/model.md section 6): the x1
    # quantiser (9e-5 m) makes the closed loop a discontinuous map of its state, so a start
    # perturbation far below any physical resolution flips readings by a quantisation step and
    # grows; without the quantiser (same noise) it stays at its size. The sweep samples the
    # default step "gets wrong" in mean z_c are of this kind: their 32-substep reference moves
    # by more than 1 % under such a perturbation. Hand-set PID, nominal plant, 0.5 s.
    from ups3s_jax.plant import initial_state
    from ups3s_jax.references import paper_motion
    from ups3s_jax.sensors import SensorConfig
    from ups3s_jax.simulation import control_times
    pid = ups.control.get_controller("pid")
    refs = reference_samples(paper_motion(control_times(0.5, 1e-3)), P)
    start = initial_state(refs.q[0], P)

    def attitude(resolution, yaw_offset):
        s0 = start._replace(q=start.q + jnp.asarray([0.0, 0.0, 1.0]) * yaw_offset)
        return run_closed_loop(P, pid, pid.default_gains(), refs, s0, jax.random.PRNGKey(0),
                               SensorConfig(displacement_resolution=resolution)).q

    q = np.asarray(jax.jit(jax.vmap(attitude))(jnp.asarray([9e-5, 9e-5, 0.0, 0.0]),
                                                jnp.asarray([0.0, 1e-6, 0.0, 1e-6])))
    quantised = float(np.max(np.abs(q[1] - q[0])))
    smooth = float(np.max(np.abs(q[3] - q[2])))
    assert smooth < 1.5e-6, smooth          # measured 1.0e-6: the loop damps it
    assert quantised > 5e-6, quantised      # measured 1.4e-5: a reading flipped, then more


def test_restated_one_percent_rule_of_the_accuracy_study():
    # the verification's rule for a sample that fails the plain 1 % rule (docs/model.md section
    # 6, benchmarks/accuracy_study.py part 1c): ill-conditioned when its own perturbed
    # fine-reference ensemble spreads beyond 1 %; then right within the ensemble's range widened
    # by 1 %, otherwise (and for a well-conditioned sample always) wrong
    import importlib.util
    spec = importlib.util.spec_from_file_location(
        "accuracy_study", pathlib.Path(__file__).resolve().parents[1] / "benchmarks"
        / "accuracy_study.py")
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    assert len(study.ENSEMBLE_OFFSETS) >= 5
    assert min(study.ENSEMBLE_OFFSETS) < 0 < max(study.ENSEMBLE_OFFSETS)   # both signs
    calm = {"sweep_ref": 1.0, "ref": 1.0, "members": [1.0 + 1e-3, 1.0 - 2e-3]}
    assert study.restated_wrong(1.05, calm) == (False, True)
    spread = {"sweep_ref": 1.0, "ref": 1.0, "members": [0.97, 1.0, 1.06]}
    assert study.ensemble_spread(spread) == pytest.approx(0.06)
    assert study.restated_wrong(1.05, spread) == (True, False)      # inside the spread
    assert study.restated_wrong(1.065, spread) == (True, False)     # within 1 % of its edge
    assert study.restated_wrong(1.08, spread) == (True, True)
    assert study.restated_wrong(0.95, spread) == (True, True)


def test_etdrk4_weights_and_stiff_scalar_mode():
    # the Cox-Matthews weights: RK4's at d = 0, continuous across the series / closed-form switch
    h = 1e-3
    assert etd_weights(0.0, h) == (1.0, 1.0, h / 2, h / 6, h / 3, h / 6)
    for d in (-1e3 * (1 - 1e-9), -1e3 * (1 + 1e-9), -1e-6, 2e3):
        near = [np.asarray(w) for w in etd_weights(jnp.asarray(d), h)]
        far = [np.asarray(w) for w in etd_weights(jnp.asarray(d * (1 + 1e-7)), h)]
        np.testing.assert_allclose(near, far, rtol=1e-6)
    small = [float(w) for w in etd_weights(jnp.asarray(-1e-9), h)]
    np.testing.assert_allclose(small, [1.0, 1.0, h / 2, h / 6, h / 3, h / 6], rtol=1e-9)
    # y' = lam (y - cos t) with lam h = -24: one ETDRK4 step is exact for the linear part (RK4 is
    # unstable beyond lam h = -2.79); against 512 RK4 steps
    lam = -3000.0
    f = lambda y: jnp.stack([lam * (y[0] - jnp.cos(y[1])), jnp.ones_like(y[1])])  # noqa: E731
    linear = lambda y: (f(y), jnp.asarray([lam, 0.0]))  # noqa: E731
    y0 = jnp.asarray([1.0, 0.0])
    one, err = ETDRK4().integrate(f, y0, 8e-3, 1, linear=linear)
    ref, _ = RK4Embedded().integrate(f, y0, 8e-3, 512)
    assert abs(float(one[0] - ref[0])) < 1e-9 and float(jnp.max(err)) < 1e-6
    # without a linear part it is classical RK4 with the FSAL estimate
    g = lambda y: jnp.stack([y[1], -jnp.sin(y[0])])  # noqa: E731
    a, ea = ETDRK4().integrate(g, y0, 0.1, 3)
    b, eb = RK4Embedded().integrate(g, y0, 0.1, 3)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.asarray(ea), np.asarray(eb), rtol=1e-12, atol=1e-18)
    # differentiable through the weights (the gradient of the step in lam against FD)
    def step(lam_):
        fl = lambda y: jnp.stack([lam_ * (y[0] - jnp.cos(y[1])), jnp.ones_like(y[1])])  # noqa
        return ETDRK4().integrate(fl, y0, 1e-3, 1, linear=lambda y: (fl(y), jnp.stack(
            [lam_, 0.0 * lam_])))[0][0]
    fd = (step(lam + 1.0) - step(lam - 1.0)) / 2.0
    np.testing.assert_allclose(float(jax.grad(step)(lam)), float(fd), rtol=1e-5)
