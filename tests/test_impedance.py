"""Tests of the joint-space and compound impedance controllers (ups3s_jax.control.impedance).

Unit tests of the law run in milliseconds; the closed-loop tests share one compiled rollout of the
compound controller (the joint-only law is compound with K = C = 0, which test_joint_equals_
compound_with_zero_outer_gains checks step by step on the registered "joint" controller), so the
file costs one rollout compilation.
"""

import jax

jax.config.update("jax_enable_x64", True)

import math

import jax.numpy as jnp
import numpy as np
import pytest

import ups3s_jax as ups
from ups3s_jax.control import CONTROLLERS, get_controller
from ups3s_jax.control.base import Measurement, ReferenceSample
from ups3s_jax.control import validate_gains
from ups3s_jax.control.impedance import (CompoundImpedance, CompoundImpedanceGains,
                                         JointImpedance, JointImpedanceGains,
                                         balanced_blend_offset, default_compound_gains,
                                         default_joint_gains, joint_impedance_terms,
                                         nominal_model, task_space_force, valve_coefficient)
from ups3s_jax.kinematics import actuator_displacement, leg_jacobian
from ups3s_jax.simulation import simulate

P = ups.default_params()
NOM = nominal_model(P)


def _meas_ref(q, q_ref, qdot_ref=(0.0, 0.0, 0.0), t=0.0):
    """Measurement at true attitude q (exact sensors) and the reference sample at q_ref."""
    q, q_ref, qdot_ref = (jnp.asarray(a, float) for a in (q, q_ref, qdot_ref))
    x1 = actuator_displacement(q, P)
    r = actuator_displacement(q_ref, P)
    rdot = leg_jacobian(q_ref, P) @ (ups.angular_velocity_map(q_ref) @ qdot_ref)
    t = jnp.asarray(t, float)
    return Measurement(t, x1, q), ReferenceSample(t, q_ref, qdot_ref, r, rdot)


# ------------------------------------------------------------------------------------------
# nominal constants


def test_valve_coefficient_from_defaults():
    # K_A = (A1^3 + A2^3) / K_Q^2 (erratum of Eq. 38, model.md 9), by hand from the defaults:
    a1 = math.pi * 0.040**2 / 4
    a2 = math.pi * (0.040**2 - 0.025**2) / 4
    kq = (20e-3 / 60) / math.sqrt(3.5e6)
    expected = (a1**3 + a2**3) / kq**2
    assert abs(float(valve_coefficient(P)) - expected) < 1e-9 * expected
    assert abs(NOM.K_A - expected) < 1e-9 * expected
    assert abs(expected - 7.665e4) < 5.0           # the number quoted in the docstring
    assert NOM.A1 == pytest.approx(a1, rel=1e-12) and NOM.Ps == 10.1e6


def test_balanced_blend_offset_zeroes_the_output():
    # with h_v from balanced_blend_offset, the law outputs u = 0 at zero error, speed and force
    for spring in ("linear", "tanh"):
        g = default_joint_gains(NOM)
        z = jnp.zeros(3)
        u = joint_impedance_terms(z, z, z, z, g, NOM, spring).u
        np.testing.assert_allclose(u, 0.0, atol=1e-12)
    assert balanced_blend_offset(50.0, NOM) == pytest.approx(0.12382 / 50.0, rel=1e-4)


# ------------------------------------------------------------------------------------------
# the inner law: bounded, continuous, denominators positive


def _grid_terms(g, n=41, spring="linear"):
    e = np.concatenate([-np.logspace(-6, 1, n)[::-1], [0.0], np.logspace(-6, 1, n)])  # m
    rdot = np.array([-5.0, -0.5, -0.1, -1e-3, 0.0, 1e-3, 0.1, 0.5, 5.0])                # m/s
    x2 = np.array([-5.0, -0.3, 0.0, 0.3, 5.0])                                        # m/s
    dq = np.array([-1e6, -1e4, 0.0, 1e4, 1e6])                                        # N
    E, R, X, D = (a.ravel() for a in np.meshgrid(e, rdot, x2, dq, indexing="ij"))
    f = jax.jit(jax.vmap(lambda a, b, c, d: joint_impedance_terms(a, b, c, d, g, NOM, spring)))
    return E, f(E, R, X, D)


@pytest.mark.parametrize("spring", ["linear", "tanh"])
def test_law_bounded_and_denominators_positive(spring):
    g = default_joint_gains(NOM)
    # also extreme gains: a huge spring and damping, a steep blend, a big F_Lmax
    g_hard = g._replace(K2=jnp.asarray(1e7), k=jnp.asarray(1e5), F_Lmax=jnp.asarray(2e4),
                        v_max=jnp.asarray(5.0))
    g_hard = g_hard._replace(**({"K1": jnp.asarray(1e9)} if spring == "linear"
                                else {"F_m": jnp.asarray(1e6)}))
    for gg in (g, g_hard):
        _, t = _grid_terms(gg, spring=spring)
        u = np.asarray(t.u)
        assert np.all(np.isfinite(u))
        assert np.max(np.abs(u)) <= 1.0                     # Eq. 43, S_m = 1
        # Eq. 42: the raw denominators do reach <= 0 on this grid, the safe ones never do:
        # they stay above the floor 5 % A Ps (635 N and 387 N)
        assert np.min(np.asarray(t.D_plus)) < 0 and np.min(np.asarray(t.D_minus)) < 0
        assert np.min(np.asarray(t.D_plus_safe)) >= 0.05 * NOM.A1 * NOM.Ps
        assert np.min(np.asarray(t.D_minus_safe)) >= 0.05 * NOM.A2 * NOM.Ps
        assert np.all(np.asarray(t.v) > 0)


def test_law_continuous_in_error():
    # Eq. 50 blend: u is a continuous (smooth) function of r - x1. On a grid of spacing h the
    # largest step of u is ~ max slope * h, so refining the grid 10x must shrink it ~10x (a jump,
    # like the paper's printed switch of Eq. 40 with u+ - u- ~ 0.56, would not shrink). Near
    # zero error the slope is ~ k (u+ - u-) / 2 ~ 14 1/m, so with h = 1e-5 m the steps are
    # < 1e-3 there.
    g = default_joint_gains(NOM)
    for rdot, x2 in [(0.0, 0.0), (0.05, 0.02), (-0.05, 0.1)]:
        f = jax.jit(jax.vmap(lambda ee: joint_impedance_terms(
            jnp.full(3, ee), jnp.full(3, rdot), jnp.full(3, x2), jnp.zeros(3), g, NOM).u[0]))
        steps = []
        for n in (2001, 20001):
            u = np.asarray(f(jnp.linspace(-0.05, 0.05, n)))
            steps.append(np.max(np.abs(np.diff(u))))
            assert u[0] < 0 < u[-1]                         # retracts / extends with the error
            assert np.all(np.diff(u) > -1e-12)              # monotone in the error
        assert steps[1] < 0.15 * steps[0] and steps[1] < 2e-3, steps
        e = jnp.linspace(-2e-3, 2e-3, 401)                  # h = 1e-5 m around zero error
        assert np.max(np.abs(np.diff(np.asarray(f(e))))) < 1e-3


def test_blend_direction_erratum():
    # with the erratum (1 - w) (model.md 9), a clearly negative error retracts (u ~ u- < 0) and a
    # positive one extends (u ~ u+ > 0); the paper's (tanh - 1)/2 weight would give -u- > 0 on
    # retraction. A steep blend (k = 300 1/m: w = 0.0025 at -1 cm) and a soft spring (so the
    # valve does not saturate) make u equal u- to the weight of the other side (< 1 %).
    g = default_joint_gains(NOM)._replace(K1=jnp.asarray(1e4), k=jnp.asarray(300.0),
                                                    h_v=jnp.asarray(0.0))
    z = jnp.zeros(3)
    t_neg = joint_impedance_terms(jnp.full(3, -0.01), z, z, z, g, NOM)
    t_pos = joint_impedance_terms(jnp.full(3, 0.01), z, z, z, g, NOM)
    assert np.all(np.asarray(t_neg.u) < -0.2) and np.all(np.asarray(t_pos.u) > 0.2)
    np.testing.assert_allclose(t_neg.u, t_neg.u_minus, rtol=1e-2)
    np.testing.assert_allclose(t_pos.u, t_pos.u_plus, rtol=1e-2)
    np.testing.assert_allclose(t_neg.u_raw, t_neg.w * t_neg.u_plus + (1 - t_neg.w) * t_neg.u_minus,
                               rtol=1e-12)


def test_speed_smoothing():
    # v = smooth min(v_max, max(|rdot|, v_min)): v_min binds for slow commands, v_max for fast
    g = default_joint_gains(NOM)
    z = jnp.zeros(3)
    v = lambda rd: float(joint_impedance_terms(z, jnp.full(3, rd), z, z, g, NOM).v[0])  # noqa
    assert v(0.0) == pytest.approx(0.1, abs=1e-9)           # softplus tail e^-50
    # smooth |rdot| = sqrt(rdot^2 + s^2) exceeds |rdot| by s^2 / (2 |rdot|) = 6.7e-6 m/s at 0.3
    assert v(0.3) == pytest.approx(0.3, abs=1e-5)
    assert v(-0.3) == pytest.approx(0.3, abs=1e-5)
    assert v(5.0) == pytest.approx(0.5, abs=1e-9)
    # at the kink the smooth max overshoots by at most s ln 2 (s = 2e-3 m/s), plus the smooth
    # |.| excess s^2 / (2 * 0.1) = 2e-5 m/s
    assert 0.1 < v(0.1) <= 0.1 + 2e-3 * math.log(2) + 2e-5


# ------------------------------------------------------------------------------------------
# outer loop


def test_outer_loop_restores():
    # e . (J^T dQ) = -e . (K e) < 0 for any attitude error e (edot = 0), K > 0 diagonal:
    # the generalised force of the extra leg forces opposes the error.
    rng = np.random.default_rng(0)
    K = jnp.asarray([5e5, 4e5, 3e4])
    C = jnp.zeros(3)
    n = 500
    q_ref = np.array([0.0, 0.0, math.pi / 6]) + rng.uniform(-0.2, 0.2, (n, 3)) * [1, 1, 0.5]
    e = rng.normal(size=(n, 3)) * 0.01
    q_est = jnp.asarray(q_ref + e)

    def gen_force(qe, qr):
        dq = task_space_force(qe, jnp.zeros(3), qr, jnp.zeros(3), K, C, P)
        return leg_jacobian(qe, P).T @ dq

    gen = np.asarray(jax.jit(jax.vmap(gen_force))(q_est, jnp.asarray(q_ref)))
    assert np.all(np.sum(e * gen, axis=1) < 0)
    np.testing.assert_allclose(gen, -np.asarray(K) * e, rtol=1e-9, atol=1e-9)
    # damping alone opposes the rate error
    edot = jnp.asarray([0.1, -0.2, 0.05])
    q = jnp.asarray([0.05, -0.03, 0.5])
    dq = task_space_force(q, edot, q, jnp.zeros(3), jnp.zeros(3), jnp.asarray([30.0] * 3), P)
    assert float(edot @ (leg_jacobian(q, P).T @ dq)) < 0


def test_compound_step_reacts_to_attitude_error():
    # a positive roll error (platform rolled further than the reference) makes dQ restore it:
    # compared with K = 0, the valve input changes by -du/dF J^-T (K e) per leg
    c = CompoundImpedance()
    g = c.default_gains()
    q_ref = jnp.asarray([0.05, -0.02, math.pi / 6])
    q = q_ref + jnp.asarray([2e-3, 0.0, 0.0])
    m, r = _meas_ref(q, q_ref)
    s0 = c.init(m, r, g)
    _, u = c.step(s0, m, r, g)
    _, u0 = c.step(s0, m, r, g._replace(K=jnp.zeros(3), C=jnp.zeros(3)))
    dq = task_space_force(q, jnp.zeros(3), q_ref, jnp.zeros(3), g.K, jnp.zeros(3), P)
    du = np.asarray(u - u0)
    assert np.all(np.sign(du) == np.sign(np.asarray(dq)))   # u increases with F (Eq. 51)
    assert np.max(np.abs(du)) > 1e-3


# ------------------------------------------------------------------------------------------
# interface properties


def _random_measurements(n, seed=1):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        q_ref = np.array([0.1 * np.sin(0.3 * i), 0.08 * np.cos(0.2 * i), math.pi / 6])
        q = q_ref + rng.normal(size=3) * [3e-3, 3e-3, 2e-3]
        qd = rng.normal(size=3) * [0.05, 0.05, 0.0]
        out.append(_meas_ref(q, q_ref, qd, t=1e-3 * i))
    return out


def _stack(seq):
    ms = jax.tree.map(lambda *a: jnp.stack(a), *[m for m, _ in seq])
    rs = jax.tree.map(lambda *a: jnp.stack(a), *[r for _, r in seq])
    return ms, rs


_RUNNERS: dict = {}


def _run(c, g, seq):
    """init on the first sample, then step through all of them (one jitted lax.scan, compiled
    once per controller): returns (states stacked, u (n, 3))."""
    if c not in _RUNNERS:
        @jax.jit
        def go(g, ms, rs):
            s0 = c.init(*jax.tree.map(lambda a: a[0], (ms, rs)), g)

            def body(s, mr):
                s, u = c.step(s, mr[0], mr[1], g)
                return s, (s, u)
            return jax.lax.scan(body, s0, (ms, rs))[1]
        _RUNNERS[c] = go
    return _RUNNERS[c](g, *_stack(seq))


def test_joint_equals_compound_with_zero_outer_gains():
    joint = get_controller("joint")
    comp = get_controller("compound")
    gj = joint.default_gains()
    gc = CompoundImpedanceGains(**gj._asdict(), K=jnp.zeros(3), C=jnp.zeros(3))
    seq = _random_measurements(50)
    _, uj = _run(joint, gj, seq)
    _, uc = _run(comp, gc, seq)
    # equal up to round-off: the two compiled graphs fuse the same arithmetic differently
    # (observed differences ~1e-16 on |u| ~ 0.03; the outer terms are exactly zero)
    np.testing.assert_allclose(np.asarray(uj), np.asarray(uc), rtol=0, atol=1e-13)
    assert np.max(np.abs(np.asarray(uj))) > 1e-2          # not a trivial all-zero comparison


@pytest.mark.parametrize("name", ["joint", "compound", "joint_tanh", "compound_tanh"])
def test_gradients_finite_for_all_gains(name):
    base, spring = name.split("_")[0], ("tanh" if name.endswith("tanh") else "linear")
    c = (JointImpedance if base == "joint" else CompoundImpedance)(spring=spring)
    g0 = c.default_gains()
    # yaw outer gains are 0 by default; use positive ones so every leaf has a path
    if base == "compound":
        g0 = g0._replace(K=jnp.asarray([5e5, 5e5, 1e3]), C=jnp.asarray([30.0, 30.0, 10.0]))
    seq = _random_measurements(5, seed=2)

    def f(g):
        return jnp.sum(_run(c, g, seq)[1] ** 2)

    grads = jax.grad(f)(g0)
    unused = "K1" if spring == "tanh" else "F_m"           # the other spring's parameter
    for field, val in grads._asdict().items():
        v = np.asarray(val)
        assert np.all(np.isfinite(v)), field
        if field == unused:
            assert np.all(v == 0), field
        else:
            assert np.any(v != 0), field                   # every gain influences u


def test_controller_uses_only_nominal_values():
    # step has no plant-parameter argument: the output for a given measurement depends only on
    # the nominal model fixed at build time, whatever the "true" plant of a sweep is. A
    # controller built from a different nominal (here: the perturbed plant) does differ, so the
    # nominal values are really used.
    import inspect
    for c in (get_controller("joint"), get_controller("compound")):
        assert list(inspect.signature(c.step).parameters) == ["state", "measurement", "ref", "g"]
        assert list(inspect.signature(c.init).parameters) == ["measurement", "ref", "g"]
    p_true = P.replace(supply_pressure=jnp.asarray(14e6), bulk_modulus=jnp.asarray(2e8),
                       valve_flow_gain=P.valve_flow_gain * 1.3, platform_mass=P.platform_mass * 2)
    ups.validate_params(p_true)
    seq = _random_measurements(3, seed=3)
    c = get_controller("joint")
    g = c.default_gains()
    c_other = JointImpedance(nominal=p_true)
    u1 = np.asarray(_run(c, g, seq)[1])
    u1_again = np.asarray(_run(c, g, seq)[1])
    u3 = np.asarray(_run(c_other, g, seq)[1])
    np.testing.assert_array_equal(u1, u1_again)
    assert np.max(np.abs(u3 - u1)) > 1e-3                  # the nominal model is used
    assert JointImpedance(nominal=p_true).default_gains().h_v == pytest.approx(
        float(g.h_v))                                      # areas unchanged -> same h_v


def test_registry_and_validation():
    assert {"joint", "compound"} <= set(CONTROLLERS)
    assert isinstance(get_controller("joint").default_gains(), JointImpedanceGains)
    assert isinstance(get_controller("compound").default_gains(), CompoundImpedanceGains)
    assert isinstance(CompoundImpedance(spring="tanh").default_gains(), CompoundImpedanceGains)
    g = default_compound_gains()
    validate_gains(g)
    for field, bad in [("K1", 0.0), ("k", -1.0), ("v_min", 0.0), ("F_Lmax", -1.0),
                       ("K", jnp.asarray([1.0, -1.0, 0.0])), ("K2", math.nan)]:
        with pytest.raises(ValueError, match=field):
            validate_gains(g._replace(**{field: jnp.asarray(bad)}))
    with pytest.raises(ValueError, match="spring"):
        JointImpedance(spring="cubic")
    with pytest.raises(ValueError, match="estimator"):
        CompoundImpedance(estimator="lookup")


def test_newton_estimate_warm_start():
    # the compound controller's attitude estimate (kept in ctrl_state) follows the true
    # attitude: Newton from the previous estimate, 3 iterations, converges to ~1e-12 rad
    c = get_controller("compound")
    g = c.default_gains()
    seq = _random_measurements(20, seed=4)
    states, _ = _run(c, g, seq)
    np.testing.assert_allclose(states.q_est, _stack(seq)[0].attitude, atol=1e-10)


# ------------------------------------------------------------------------------------------
# closed loop on the nominal plant (paper motion, 3 s, prototype sensors)


@pytest.fixture(scope="module")
def closed_loop():
    """Compound (default gains) and joint-only (compound law with K = C = 0 and the joint
    controller's default inner gains) on one compiled rollout."""
    comp = get_controller("compound")
    g = comp.default_gains()
    gj = get_controller("joint").default_gains()
    g_joint = CompoundImpedanceGains(**gj._asdict(), K=jnp.zeros(3), C=jnp.zeros(3))
    out = {}
    for name, gains in (("compound", g), ("joint", g_joint)):
        tr = simulate(P, comp, gains=gains, duration=3.0)
        t = np.asarray(tr.t)
        e = np.asarray(tr.q) - np.asarray(tr.q_ref)
        zc = np.hypot(e[:, 0], e[:, 1])
        m = t >= 1.0
        out[name] = dict(diverged=bool(tr.diverged), zc_mean=zc[m].mean(), zc_peak=zc[m].max(),
                         yaw_peak=np.abs(e[m, 2]).max(),
                         force_peak=np.abs(np.asarray(tr.actuator_force))[m].max())
    return out


def test_closed_loop_tracks(closed_loop):
    # Bounds (window 1-3 s, after the start-up transient): the 10 s runs recorded in
    # docs/tuning.md (hand-set gains) gives z_c mean ~4e-3 (compound) and ~1.1e-2 (joint) rad, peaks ~8e-3 and
    # ~2.3e-2; the bounds leave ~2x for the noise seed and the short window, and are far below
    # the motion's amplitude (0.16 rad roll). Peak leg force: the motion needs a few hundred N;
    # 2 kN would mean the 9-10 Hz yaw oscillation (model.md 8) has started (it shows 5-10 kN).
    for name, zc_mean, zc_peak in (("compound", 8e-3, 1.6e-2), ("joint", 2.2e-2, 4.5e-2)):
        r = closed_loop[name]
        assert not r["diverged"], name
        assert r["zc_mean"] < zc_mean, (name, r)
        assert r["zc_peak"] < zc_peak, (name, r)
        assert r["yaw_peak"] < 1.5e-2, (name, r)
        assert r["force_peak"] < 2e3, (name, r)


def test_compound_beats_joint(closed_loop):
    c, j = closed_loop["compound"], closed_loop["joint"]
    assert c["zc_mean"] < 0.7 * j["zc_mean"], (c, j)
    assert c["zc_peak"] < 0.7 * j["zc_peak"], (c, j)
