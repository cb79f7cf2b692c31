"""Hydraulic actuator model (ups3s_jax/hydraulics.py) against docs/hydraulics_contract.md, the
paper's Eq. 10-18, and independent SciPy integrations / root finders."""

import jax

jax.config.update("jax_enable_x64", True)


import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402
from scipy.optimize import brentq, fsolve  # noqa: E402

from ups3s_jax import hydraulics as hyd  # noqa: E402
from ups3s_jax.params import default_params, piston_areas  # noqa: E402

P = default_params(jnp.float64)
A1, A2 = (float(a) for a in piston_areas(P))
PS, P0 = float(P.supply_pressure), float(P.tank_pressure)
K = float(P.valve_flow_gain)
PCR = float(P.laminar_pressure)
LAP = float(P.spool_lap)
S = float(P.stroke)


def _f(x):
    return np.asarray(x, dtype=np.float64)


def _leaf(x):
    """A float64 Params leaf. (A weakly typed jnp.asarray(python float) would change the
    signature of the jitted solvers and cost a recompilation per replaced leaf.)"""
    return jnp.asarray(x, dtype=jnp.float64)


# --- independent NumPy transcription of the contract (for cross-checks) ------------------------

def _np_pos(x):
    return 0.5 * (x + np.sqrt(x * x + LAP * LAP))


def _np_orifice(o, dp):
    return K * o * dp / (dp * dp + PCR * PCR) ** 0.25


def _np_net_flows(xv, pa, pb, leak=0.0):
    """(net flow into A, net flow into B), valve + leakage, m^3/s (contract)."""
    op, om = _np_pos(xv), _np_pos(-xv)
    ql = leak * (pa - pb)
    qa = _np_orifice(op, PS - pa) - _np_orifice(om, pa - P0) - ql
    qb = _np_orifice(om, PS - pb) - _np_orifice(op, pb - P0) + ql
    return qa, qb


def _np_modulus(pres, e=7e8):
    """Mixture law of docs/hydraulics_contract.md, transcribed in NumPy."""
    pv, alpha = float(P.cavitation_pressure), float(P.air_fraction)
    n, patm = float(P.air_polytropic_index), float(P.atmospheric_pressure)
    gas = 0.5 * ((pres - pv) + np.sqrt((pres - pv) ** 2 + pv ** 2))
    theta = alpha * (patm / gas) ** (1.0 / n)
    return e * (1.0 + theta) / (1.0 + theta * e / (n * gas))


def _np_rates(x1, x2, pa, pb, xv, e=7e8):
    qa, qb = _np_net_flows(xv, pa, pb)
    va = float(P.dead_volume_a) + A1 * x1
    vb = float(P.dead_volume_b) + A2 * (S - x1)
    ea, eb = _np_modulus(pa, e), _np_modulus(pb, e)
    return ea / va * (qa - A1 * x2), eb / vb * (qb + A2 * x2)


def _np_friction(v):
    return float(P.viscous_friction) * v + float(P.coulomb_friction) * np.tanh(v / float(P.coulomb_velocity))


def test_matches_contract_transcription():
    # random states inside and outside the stroke; 1e-12 relative: same formulas, float64 round-off
    rng = np.random.default_rng(0)
    n = 200
    x1 = rng.uniform(-2e-3, S + 2e-3, n)
    x2 = rng.uniform(-0.5, 0.5, n)
    # include the cavitation region around 0 Pa, where the softplus of the modulus acts
    pa = np.concatenate([rng.uniform(0.0, 1.2 * PS, n - 5), [-1e3, -10.0, 0.0, 50.0, 3e3]])
    pb = np.concatenate([rng.uniform(0.0, 1.2 * PS, n - 5), [0.0, 3e3, -1e3, 1e4, 20.0]])
    xv = np.concatenate([rng.uniform(-1, 1, n - 4), [0.0, 1e-4, -1e-4, 1.0]])
    dpa, dpb = hyd.pressure_rates(x1, x2, pa, pb, xv, P)
    rpa, rpb = _np_rates(x1, x2, pa, pb, xv)
    np.testing.assert_allclose(_f(dpa), rpa, rtol=1e-12, atol=1e-6)
    np.testing.assert_allclose(_f(dpb), rpb, rtol=1e-12, atol=1e-6)
    qa, qb = hyd.valve_flows(xv, pa, pb, P)
    ra, rb = _np_net_flows(xv, pa, pb)
    np.testing.assert_allclose(_f(qa), ra, rtol=1e-12, atol=1e-20)
    np.testing.assert_allclose(_f(qb), rb, rtol=1e-12, atol=1e-20)
    d = float(P.end_stop_smoothing)
    sp = lambda z: np.logaddexp(0.0, z)  # noqa: E731
    sg = lambda z: 0.5 * (1 + np.tanh(0.5 * z))  # noqa: E731
    stop = (float(P.end_stop_stiffness) * (d * sp(-x1 / d) - d * sp((x1 - S) / d))
            - float(P.end_stop_damping) * (sg(-x1 / d) + sg((x1 - S) / d)) * x2)
    ref = A1 * pa - A2 * pb - _np_friction(x2) + stop
    np.testing.assert_allclose(_f(hyd.actuator_force(x1, x2, pa, pb, P)), ref, rtol=1e-12, atol=1e-8)


def test_forces_at_rest_and_inside_stroke():
    x1 = np.linspace(0.01, S - 0.01, 7)    # >= 100 smoothing lengths from the ends
    # exactly zero to float64: softplus(-100) ~ 4e-44 m of penetration
    assert np.max(np.abs(_f(hyd.end_stop_force(x1, 0.3, P)))) < 1e-20
    assert float(hyd.friction_force(0.0, P)) == 0.0
    # end stops push back into the stroke, ~k_s * penetration once well outside
    assert float(hyd.end_stop_force(-1e-3, 0.0, P)) == pytest.approx(1e7 * 1e-3, rel=1e-3)
    assert float(hyd.end_stop_force(S + 1e-3, 0.0, P)) == pytest.approx(-1e7 * 1e-3, rel=1e-3)
    assert float(hyd.saturate_valve_input(3.0)) == 1.0
    assert float(jax.grad(hyd.saturate_valve_input)(3.0)) == 0.0


# --- 1. blocked actuator ----------------------------------------------------------------------

def _flow_balance_root(xv, chamber):
    """Independent root (brentq) of the x2 = 0 flow balance of one chamber, Pa."""
    if chamber == "a":
        fun = lambda pa: _np_net_flows(xv, pa, 0.0)[0]  # noqa: E731
    else:
        fun = lambda pb: _np_net_flows(xv, 0.0, pb)[1]  # noqa: E731
    return brentq(fun, P0, PS, xtol=1e-9, rtol=1e-15)


@pytest.mark.parametrize("u", [0.5, -0.5])
def test_blocked_actuator_settles_to_flow_balance(u):
    x1, xv = S / 2, hyd.saturate_valve_input(u)
    rates = jax.jit(lambda y: jnp.stack(hyd.pressure_rates(x1, 0.0, y[0], y[1], xv, P)))
    jac = jax.jit(jax.jacfwd(lambda y: jnp.stack(hyd.pressure_rates(x1, 0.0, y[0], y[1], xv, P))))
    sol = solve_ivp(lambda t, y: np.asarray(rates(y)), (0.0, 1.0), [3e6, 3e6], method="Radau",
                    jac=lambda t, y: np.asarray(jac(y)), rtol=1e-11, atol=1e-5)
    assert sol.success
    pa, pb = sol.y[:, -1]
    root_a, root_b = _flow_balance_root(float(xv), "a"), _flow_balance_root(float(xv), "b")
    # 1e-3 Pa: Radau tolerances (rtol 1e-11 of 1e7 Pa) after 1 s, i.e. >60 laminar time
    # constants (V / (E(P) K o / sqrt(p_cr)) ~ 2 ms at supply pressure, ~16 ms at the tank
    # pressure, where the entrained air makes the mixture 8x softer) past the transient
    assert pa == pytest.approx(root_a, abs=1e-3)
    assert pb == pytest.approx(root_b, abs=1e-3)
    high, low = (pa, pb) if u > 0 else (pb, pa)
    # the open lands win by o_open / o_closed ~ (2 x_v / lap)^2 = 1e6: a few Pa from the rails
    assert 0.0 < PS - high < 10.0 and 0.0 < low - P0 < 10.0
    qa, qb = _np_net_flows(float(xv), pa, pb)
    assert abs(qa) < 1e-12 and abs(qb) < 1e-12     # vs 1e-4 m^3/s full flow
    # the reduced model's quasi-static pressures at x2 = 0 are the same roots
    qs = hyd.quasi_static_pressures(0.0, float(xv), P)
    assert float(qs[0]) == pytest.approx(root_a, abs=1e-6)
    assert float(qs[1]) == pytest.approx(root_b, abs=1e-6)


# --- 2./3. free cylinder at constant valve opening ----------------------------------------------

MASS, U_FREE = 50.0, 0.3


def _free_cylinder_steady_state():
    xv = U_FREE
    p_eq = hyd.equilibrium_pressures_and_spool(0.0, P)

    def rhs(y):
        x1, v, pa, pb = y[0], y[1], y[2], y[3]
        force = hyd.actuator_force(x1, v, pa, pb, P)
        dpa, dpb = hyd.pressure_rates(x1, v, pa, pb, xv, P)
        return jnp.stack([v, force / MASS, dpa, dpb])

    f, jac = jax.jit(rhs), jax.jit(jax.jacfwd(rhs))
    y0 = [0.1, 0.0, float(p_eq[1]), float(p_eq[2])]
    # 0.8 s: the slowest mode is the chamber pressure level at constant force, restored only by
    # the valve conductance, tau = V / (E' K o g'(dp)) ~ 40 ms; 20 tau leave < 0.01 Pa.
    sol = solve_ivp(lambda t, y: np.asarray(f(y)), (0.0, 0.8), y0, method="Radau",
                    jac=lambda t, y: np.asarray(jac(y)), rtol=1e-10, atol=[1e-10, 1e-10, 1e-3, 1e-3])
    assert sol.success
    return sol.y[:, -1]


@pytest.fixture(scope="module")
def free_cylinder():
    return _free_cylinder_steady_state()


def _turbulent_steady_state(xv):
    """Eq. 16-17 (ideal turbulent lands) with the force balance
    A1 h1 - A2 h2 = C_v v + F_c tanh(v / v_c): (v, P_A, P_B)."""
    ka = (A1 ** 3 + A2 ** 3) / (K * xv) ** 2

    def balance(v):
        return A1 * PS - A2 * P0 - ka * v * v - _np_friction(v)

    v = brentq(balance, 0.0, 1.0, xtol=1e-15)
    return v, PS - (A1 * v / (K * xv)) ** 2, P0 + (A2 * v / (K * xv)) ** 2


def test_free_cylinder_reaches_eq16_17_steady_state(free_cylinder):
    x1, v, pa, pb = free_cylinder
    assert 0.0 < x1 < S
    v_t, pa_t, pb_t = _turbulent_steady_state(U_FREE)
    # Regularisation error: g(dp) = sqrt(dp) (1 + (p_cr/dp)^2)^(-1/4), so the drops differ from
    # the turbulent law by ~0.5 (p_cr / dp)^2 relative (4.5e-3 at the smallest drop, P_B - P0 ~
    # 3 MPa) plus lap effects ~(lap / x_v)^2 ~ 1e-5; the velocity by less. Tolerances: 2x that.
    rel = 0.5 * (PCR / min(PS - pa_t, pb_t - P0)) ** 2
    assert v == pytest.approx(v_t, rel=2 * rel)
    assert PS - pa == pytest.approx(PS - pa_t, rel=2 * rel)
    assert pb - P0 == pytest.approx(pb_t - P0, rel=2 * rel)
    assert 0.1 < v < 0.15   # about 0.12 m/s with the defaults


def test_quasi_static_matches_full_model_steady_state(free_cylinder):
    _, v, pa, pb = free_cylinder
    qa, qb = hyd.quasi_static_pressures(v, U_FREE, P)
    # same flow law: equal to the Radau tolerance (atol 1e-3 Pa, rtol 1e-10 of ~1e7 Pa) once the
    # transient (0.25 ms mechanical, ~80 Hz hydraulic, 40 ms pressure level) is gone after 0.8 s
    assert float(qa) == pytest.approx(pa, abs=0.05)
    assert float(qb) == pytest.approx(pb, abs=0.05)
    # and the reduced model's force balance gives the same steady velocity
    v_red = brentq(lambda w: float(hyd.reduced_actuator_force(w, U_FREE, P)), 0.0, 1.0, xtol=1e-14)
    assert v_red == pytest.approx(v, rel=1e-7)


def test_quasi_static_vs_turbulent_closed_form():
    v = np.linspace(-0.3, 0.3, 23)
    xv = np.concatenate([np.linspace(-1.0, -0.2, 22), np.linspace(0.2, 1.0, 23)])
    V, X = np.meshgrid(v, xv, indexing="ij")      # (23, 45), the grid of the robustness test
    pa, pb = (_f(x) for x in hyd.quasi_static_pressures(V, X, P, bounded=False))
    ta, tb = (_f(x) for x in hyd.turbulent_quasi_static_pressures(V, X, P))
    # compare the drop across the metering land, where it is >> p_cr (>= 1 MPa): relative
    # difference 0.5 (p_cr / dp)^2 from the laminar regularisation + (lap / x_v)^2-order lap terms
    for sim, tur, rail in ((pa, ta, np.where(X > 0, PS, P0)), (pb, tb, np.where(X > 0, P0, PS))):
        dp_t = np.abs(tur - rail)
        mask = dp_t > 1e6
        assert mask.sum() > 20
        bound = 0.6 * (PCR / dp_t[mask]) ** 2 + 1e-4
        assert np.all(np.abs(np.abs(sim - rail)[mask] - dp_t[mask]) <= bound * dp_t[mask])
    # at x2 = 0 and for |x_v| >> lap both sit on the rails; residual of the flow balance ~ 0
    qa, qb = _np_net_flows(X, pa, pb)
    np.testing.assert_allclose(qa, A1 * V, rtol=0, atol=1e-15)
    np.testing.assert_allclose(qb, -A2 * V, rtol=0, atol=1e-15)


def test_full_model_converges_to_quasi_static_as_bulk_modulus_grows():
    """Tikhonov: with a prescribed piston motion the full pressures approach the quasi-static
    ones, the error shrinking ~1/E' (boundary layer time constant ~ V / (E' conductance))."""
    xv, x10 = 0.3, 0.1
    vel = lambda t: 0.03 + 0.02 * jnp.sin(2 * jnp.pi * 2.0 * t)  # noqa: E731  (always > 0)
    pos = lambda t: x10 + 0.03 * t - 0.02 / (4 * jnp.pi) * (jnp.cos(4 * jnp.pi * t) - 1)  # noqa: E731
    def rates(t, y, e):
        return jnp.stack(hyd.pressure_rates(pos(t), vel(t), y[0], y[1], xv,
                                            P.replace(bulk_modulus=e)))

    rhs, jac = jax.jit(rates), jax.jit(jax.jacfwd(rates, argnums=1))
    y0 = [float(x) for x in hyd.quasi_static_pressures(vel(0.0), xv, P)]
    ts = np.linspace(0.1, 0.5, 41)
    qa, qb = hyd.quasi_static_pressures(vel(ts), xv, P)
    errs = []
    for e in (7e8, 7e9):
        e = _leaf(e)
        sol = solve_ivp(lambda t, y: np.asarray(rhs(t, y, e)), (0.0, 0.5), y0, method="Radau",
                        jac=lambda t, y: np.asarray(jac(t, y, e)), t_eval=ts, rtol=1e-10, atol=1e-3)
        assert sol.success
        errs.append(max(np.max(np.abs(sol.y[0] - _f(qa))), np.max(np.abs(sol.y[1] - _f(qb)))))
    # first order in 1/E': a factor 10 stiffer oil gives ~10x smaller lag (allow 5x)
    assert errs[1] < errs[0] / 5
    assert errs[0] < 2e5          # already within 0.2 MPa at the nominal modulus


# --- 4. equilibrium ---------------------------------------------------------------------------

@pytest.mark.parametrize("leak", [0.0, 1e-13])
def test_equilibrium_residuals(leak):
    p = P.replace(internal_leakage=_leaf(leak))
    force = np.array([-12.0, 0.0, 500.0, -3000.0, 10000.0, -7000.0])
    xv, pa, pb = (_f(x) for x in hyd.equilibrium_pressures_and_spool(force, p))
    qa, qb = _np_net_flows(xv, pa, pb, leak)
    # flows: vs the centre (lap) flow scale K lap/2 sqrt(5 MPa) ~ 2e-7 m^3/s, float64 round-off
    assert np.max(np.abs(qa)) < 1e-20 and np.max(np.abs(qb)) < 1e-20
    np.testing.assert_allclose(A1 * pa - A2 * pb, force, rtol=0, atol=1e-8)   # N, round-off
    # mirror-symmetric lands: P_A + P_B = Ps + P0 at rest
    np.testing.assert_allclose(pa + pb, PS + P0, rtol=1e-14)
    assert np.all((pa > P0) & (pa < PS) & (pb > P0) & (pb < PS))
    if leak == 0.0:
        assert -2e-4 < xv[0] < -1e-4       # -12 N at home: spool just inside the lap, negative
    # the state is at rest: the full model's pressure rates vanish there
    dpa, dpb = hyd.pressure_rates(S / 2, 0.0, pa, pb, xv, p)
    assert np.max(np.abs(_f(dpa))) < 1e-6 and np.max(np.abs(_f(dpb))) < 1e-6   # Pa/s
    # the Newton steps only polish: the answer does not depend on their number
    again = hyd.equilibrium_pressures_and_spool(force, p, iterations=3)
    np.testing.assert_allclose(_f(again[0]), xv, rtol=1e-10)


def test_equilibrium_gradient_matches_finite_differences():
    f0, h = -12.0, 1e-2
    jac = jax.jacfwd(lambda f: jnp.stack(hyd.equilibrium_pressures_and_spool(f, P)))(f0)
    fd = (_f(jnp.stack(hyd.equilibrium_pressures_and_spool(f0 + h, P)))
          - _f(jnp.stack(hyd.equilibrium_pressures_and_spool(f0 - h, P)))) / (2 * h)
    # central differences: truncation ~h^2 f''' (smooth map), 1e-6 relative is generous
    np.testing.assert_allclose(_f(jac), fd, rtol=1e-6)
    assert float(jac[1]) == pytest.approx(1.0 / (A1 + A2), rel=1e-12)


# --- reduced model: robustness and leakage ----------------------------------------------------

def test_quasi_static_robust_over_the_input_range():
    xv = np.concatenate([np.linspace(-1, 1, 41), [0.0, 1e-4, -1e-4, 1e-3]])
    v = np.concatenate([np.linspace(-0.5, 0.5, 21), [0.0, 1e-5]])
    X, V = np.meshgrid(xv, v)
    for leak in (0.0, 1e-13, 1e-11):
        p = P.replace(internal_leakage=_leaf(leak))
        pa, pb = (_f(x) for x in hyd.quasi_static_pressures(V, X, p, bounded=False))
        qa, qb = _np_net_flows(X, pa, pb, leak)
        ql = leak * (pa - pb)
        scale = 1e-9 + np.abs(A1 * V) + np.abs(ql)   # m^3/s: the flows being balanced
        # relative 1e-9: converged to float64 round-off of pressures up to ~1e13 Pa
        assert np.max(np.abs(qa - A1 * V) / scale) < 1e-9
        assert np.max(np.abs(qb + A2 * V) / scale) < 1e-9
        bpa, bpb = (_f(x) for x in hyd.quasi_static_pressures(V, X, p))
        assert np.all((bpa >= 0) & (bpa <= 2 * PS) & (bpb >= 0) & (bpb <= 2 * PS))
    # the bound only acts outside [P0, Ps]-ish: < 1e-6 Pa change in the normal range
    p_in = (pa > P0) & (pa < PS)
    np.testing.assert_allclose(bpa[p_in], pa[p_in], rtol=0, atol=1e-6)


def test_quasi_static_closed_valve_moving_piston():
    """Valve nearly closed while the piston extends: chamber A (expanding) cavitates, chamber B
    (compressed) hits the ceiling; the bounded result stays in [0, 2 Ps] with finite gradients."""
    pa, pb = hyd.quasi_static_pressures(0.1, 0.0, P)
    raw_a, raw_b = hyd.quasi_static_pressures(0.1, 0.0, P, bounded=False)
    assert float(raw_a) < -1e9 and float(raw_b) > 1e9      # the flow balance leaves [P0, Ps]
    assert float(pa) == pytest.approx(0.0, abs=1.0)
    assert float(pb) == pytest.approx(2 * PS, rel=1e-9)
    g = jax.grad(lambda v, x: sum(hyd.quasi_static_pressures(v, x, P)), argnums=(0, 1))(0.1, 0.0)
    assert all(np.isfinite(float(x)) for x in g)


def _qs_stack(v, xv, p):
    return jnp.stack(hyd.quasi_static_pressures(v, xv, p))


# one compilation for every direction: tangents of (velocity, spool, params)
_QS_JVP = jax.jit(lambda v, xv, p, tv, tx, tp: jax.jvp(_qs_stack, (v, xv, p), (tv, tx, tp))[1])


def test_quasi_static_gradient_matches_finite_differences():
    v, xv = 0.08, 0.25
    zero_p = jax.tree_util.tree_map(jnp.zeros_like, P)
    one, nil = _leaf(1.0), _leaf(0.0)
    for leak in (0.0, 1e-13):
        p = P.replace(internal_leakage=_leaf(leak))
        cases = [("velocity", (one, nil, zero_p), 1e-6, lambda h: (v + h, xv, p)),
                 ("spool", (nil, one, zero_p), 1e-6, lambda h: (v, xv + h, p))]
        for name in ("supply_pressure", "valve_flow_gain", "laminar_pressure", "spool_lap",
                     "bore_diameter", "internal_leakage"):
            x0 = float(getattr(p, name))
            # h: 1e-4 relative keeps round-off (~1e-9 Pa on 1e7 Pa) far below the truncation
            h = 1e-4 * x0 if x0 != 0 else 1e-16
            cases.append((name, (nil, nil, zero_p.replace(**{name: one})), h,
                          lambda h, name=name, x0=x0: (v, xv, p.replace(**{name: _leaf(x0 + h)}))))
        for name, tangent, h, shifted in cases:
            jvp = _f(_QS_JVP(_leaf(v), _leaf(xv), p, *tangent))
            if name == "internal_leakage" and leak == 0.0:
                fd = (_f(_qs_stack(*shifted(h))) - _f(_qs_stack(*shifted(0.0)))) / h   # C_L >= 0
            else:
                fd = (_f(_qs_stack(*shifted(h))) - _f(_qs_stack(*shifted(-h)))) / (2 * h)
            # finite differences of a smooth map: truncation + round-off well below 1e-4 relative
            np.testing.assert_allclose(jvp, fd, rtol=1e-4, atol=1e-9 * np.abs(fd).max(),
                                       err_msg=f"{name}, C_L = {leak}")


# --- 5. finite gradients at the singular points of the ideal law -----------------------------

def _grad_all(fun, n_args):
    """jit(grad) of sum(outputs) w.r.t. every positional input (Params: every leaf)."""
    def scalar(*a):
        return sum(jnp.sum(x) for x in jax.tree_util.tree_leaves(fun(*a)))

    return jax.jit(jax.grad(scalar, argnums=tuple(range(n_args))))


def _all_leaf_grads_finite(grad_fn, *args):
    leaves = jax.tree_util.tree_leaves(grad_fn(*args))
    bad = [i for i, g in enumerate(leaves) if not np.all(np.isfinite(_f(g)))]
    return not bad, bad


SINGULAR = dict(
    # x_v = 0 (valve centred), P_A = Ps and P_B = P0 (zero drop across two lands), x2 = 0
    spool=jnp.array([0.0, 0.0, 1e-9]), pa=jnp.array([PS, P0, PS]), pb=jnp.array([P0, PS, 5e6]),
    x1=jnp.array([0.0, S / 2, S]), x2=jnp.zeros(3),
)


@pytest.mark.parametrize("name", [
    "smooth_positive", "orifice_flow", "valve_flows", "chamber_volumes", "effective_bulk_modulus",
    "pressure_rates", "friction_force", "end_stop_force", "actuator_force", "spool_acceleration",
    "saturate_valve_input", "equilibrium_pressures_and_spool", "quasi_static_pressures",
    "reduced_actuator_force"])
def test_gradients_finite_at_singular_points(name):
    s = SINGULAR
    calls = {
        "smooth_positive": (lambda x, w: hyd.smooth_positive(x, w), s["spool"], P.spool_lap),
        "orifice_flow": (hyd.orifice_flow, jnp.array([0.0, 0.5, 1e-3]), jnp.zeros(3), P),
        "valve_flows": (hyd.valve_flows, s["spool"], s["pa"], s["pb"], P),
        "chamber_volumes": (hyd.chamber_volumes, s["x1"], P),
        "effective_bulk_modulus": (hyd.effective_bulk_modulus, jnp.array([0.0, P0, PS]), P),
        "pressure_rates": (hyd.pressure_rates, s["x1"], s["x2"], s["pa"], s["pb"], s["spool"], P),
        "friction_force": (hyd.friction_force, s["x2"], P),
        "end_stop_force": (hyd.end_stop_force, s["x1"], s["x2"], P),
        "actuator_force": (hyd.actuator_force, s["x1"], s["x2"], s["pa"], s["pb"], P),
        "spool_acceleration": (hyd.spool_acceleration, s["spool"], jnp.zeros(3),
                               jnp.array([0.0, 1.0, -2.0]), P),
        "saturate_valve_input": (hyd.saturate_valve_input, jnp.array([0.0, 0.5, 2.0])),
        "equilibrium_pressures_and_spool": (hyd.equilibrium_pressures_and_spool,
                                            jnp.array([-12.0, 0.0, 100.0]), P),
        "quasi_static_pressures": (hyd.quasi_static_pressures, jnp.array([0.0, 0.0, 0.1]),
                                   jnp.array([0.0, 0.3, 0.0]), P),
        "reduced_actuator_force": (hyd.reduced_actuator_force, jnp.array([0.0, 0.0, -0.1]),
                                   jnp.array([0.0, -0.3, 0.0]), P, s["x1"]),
    }
    fun, *args = calls[name]
    grad_fn = _grad_all(fun, len(args))
    ok, bad = _all_leaf_grads_finite(grad_fn, *args)
    assert ok, f"non-finite gradient leaves {bad} of {name}"
    # leakage switched on: the other branch of the quasi-static solver
    if name in ("quasi_static_pressures", "equilibrium_pressures_and_spool"):
        p_leak = P.replace(internal_leakage=_leaf(1e-13))
        args = [p_leak if isinstance(a, type(P)) else a for a in args]
        ok, bad = _all_leaf_grads_finite(grad_fn, *args)
        assert ok, f"non-finite gradient leaves {bad} of {name} with leakage"


def test_orifice_odd_continuous_passive():
    dp = np.concatenate([-np.logspace(8, -6, 57), [0.0], np.logspace(-6, 8, 57)])   # ascending
    for o in (1e-4, 0.3, 1.0):
        q = _f(hyd.orifice_flow(o, dp, P))
        qm = _f(hyd.orifice_flow(o, -dp, P))
        np.testing.assert_array_equal(q, -qm)                  # exactly odd
        assert np.all(q * dp >= 0)                             # passive: flow follows the drop
        assert np.all(np.diff(q) >= 0)                         # monotone
        # continuity through 0: laminar slope K o / sqrt(p_cr)
        np.testing.assert_allclose(q[np.abs(dp) < 1e2], K * o * dp[np.abs(dp) < 1e2] / np.sqrt(PCR),
                                   rtol=1e-6)
        # turbulent limit: within 0.25 (p_cr / dp)^2 of K o sqrt(dp) (1e-4 at 1e7 Pa)
        big = dp > 1e7
        np.testing.assert_allclose(q[big], K * o * np.sqrt(dp[big]), rtol=0.3 * (PCR / 1e7) ** 2)
    g = jax.grad(lambda d: hyd.orifice_flow(0.2, d, P))(0.0)
    assert float(g) == pytest.approx(K * 0.2 / np.sqrt(PCR), rel=1e-12)
    # inverse is exact
    q = hyd.orifice_flow(0.2, jnp.array([-3e6, -1.0, 0.0, 5.0, 7e6]), P)
    np.testing.assert_allclose(_f(hyd.orifice_flow_inverse(0.2, q, P)), [-3e6, -1.0, 0.0, 5.0, 7e6],
                               rtol=1e-12, atol=1e-9)
    # smooth positive part: positive, -> max(x, 0), product identity
    x = np.linspace(-1, 1, 201)
    sp, sm = _f(hyd.smooth_positive(x, LAP)), _f(hyd.smooth_positive(-x, LAP))
    assert np.all(sp > 0)
    np.testing.assert_allclose(sp * sm, LAP ** 2 / 4, rtol=1e-9)
    np.testing.assert_allclose(sp, np.maximum(x, 0), atol=LAP / 2 + 1e-15)


# --- float32 / jit / vmap ---------------------------------------------------------------------

def test_float32_jit_vmap():
    p32 = default_params(jnp.float32)
    x1 = jnp.array([0.1, 0.2, 0.3]); x2 = jnp.array([0.05, -0.02, 0.0])
    pa = jnp.array([6e6, 2e6, 5e6]); pb = jnp.array([3e6, 7e6, 5e6]); xv = jnp.array([0.2, -0.1, 0.0])
    f64 = lambda p, *a: (hyd.pressure_rates(*a, p), hyd.actuator_force(*a[:4], p),  # noqa: E731
                         hyd.quasi_static_pressures(a[1], a[4], p),
                         hyd.equilibrium_pressures_and_spool(
                             jnp.array([-12.0, 50.0, 0.0], p.supply_pressure.dtype), p))
    ref = f64(P, x1, x2, pa, pb, xv)
    args32 = [a.astype(jnp.float32) for a in (x1, x2, pa, pb, xv)]
    out = jax.jit(f64)(p32, *args32)
    for r, o in zip(jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(out)):
        assert o.dtype == jnp.float32
        # float32: ~1e-7 relative on O(1e7) Pa pressures; rates are differences of flows, so
        # compare on the scale of each output
        np.testing.assert_allclose(_f(o), _f(r), rtol=2e-4, atol=2e-5 * float(np.max(np.abs(_f(r)))))
    # float32 gradients at the singular points (x_v = 0, x2 = 0) stay finite
    g32 = jax.grad(lambda v, x: sum(jnp.sum(t) for t in hyd.quasi_static_pressures(v, x, p32)),
                   argnums=(0, 1))(jnp.zeros(3, jnp.float32), jnp.array([0.0, 0.3, 0.0], jnp.float32))
    assert all(g.dtype == jnp.float32 and np.all(np.isfinite(_f(g))) for g in g32)
    # vmap over a parameter sweep (leakage on in one member: the solver's leak branch runs)
    leaves = jax.vmap(lambda c: hyd.quasi_static_pressures(x2, xv, P.replace(internal_leakage=c)))(
        jnp.array([0.0, 1e-13]))
    np.testing.assert_allclose(_f(leaves[0][0]), _f(ref[2][0]), rtol=1e-12)
    single = hyd.quasi_static_pressures(x2, xv, P.replace(internal_leakage=_leaf(1e-13)))
    np.testing.assert_allclose(_f(leaves[0][1]), _f(single[0]), rtol=1e-12)


# --- 6. physical pressures --------------------------------------------------------------------

def test_expanding_chamber_with_closed_valve_stays_above_zero():
    """Piston pulled out (x2 = +0.05 m/s) with the valve centred: chamber A must be filled
    through the lap leakage only, so its pressure collapses. Near the vapour pressure p_v the
    mixture modulus is the entrained air's (gas law), vanishing at p_v, so the chamber approaches
    p_v and stays above zero absolute: it can sink below p_v only where the smooth floor lets E
    fade (E ~ n P_g with P_g ~ p_v^2 / (4 (p_v - P))), by at most p_v sqrt(n r t / 2) ~ 0.2 p_v
    after 0.2 s with r = A1 x2 / V ~ 0.4 1/s (a constant modulus would instead drop at
    ~1e8 Pa/s without limit)."""
    v, x10 = 0.05, 0.1

    def rate(t, y):
        return hyd.pressure_rates(x10 + v * t, v, y[0], P0, 0.0, P)[0][None]

    f = jax.jit(rate)
    jac = jax.jit(jax.jacfwd(rate, argnums=1))
    sol = solve_ivp(lambda t, y: np.asarray(f(t, y)), (0.0, 0.2), [P0], method="Radau",
                    jac=lambda t, y: np.asarray(jac(t, y)), rtol=1e-8, atol=1.0, dense_output=True)
    assert sol.success
    p_a = sol.sol(np.linspace(0.0, 0.2, 2001))[0]
    pv = float(P.cavitation_pressure)
    assert p_a.min() > 0.5 * pv          # physical: above zero absolute, near the floor
    assert p_a[-1] < 2.0 * pv            # it did cavitate (the flow balance root is about -5e11 Pa)
    # below the floor only as far as the fading smooth floor lets it
    va = float(P.dead_volume_a) + A1 * (x10 + v * 0.2)
    r = float(P.air_polytropic_index) * A1 * v / va
    assert pv - p_a[-1] < pv * np.sqrt(r * 0.2 / 2.0) * 1.5
    # and it recovers: piston stopped, valve opened, the chamber refills to the supply side
    refill = jax.jit(lambda t, y: hyd.pressure_rates(x10 + v * 0.2, 0.0, y[0], P0, 0.5, P)[0][None])
    back = solve_ivp(lambda t, y: np.asarray(refill(t, y)), (0.0, 0.2), [p_a[-1]], method="Radau",
                     rtol=1e-8, atol=1.0)
    assert back.success and PS - back.y[0, -1] < 100.0
    # the same with a plain fixed-step explicit integrator (RK4, dt = 10 us: |lambda| dt ~ 0.1 at
    # the steepest part of E(P)), through the collapse: it follows the Radau solution
    step = jax.jit(lambda t, y, dt: _rk4(rate, t, y, dt))
    y, t, dt, lowest = jnp.array([P0]), 0.0, 1e-5, np.inf
    for _ in range(20):                      # 20 x 1 ms windows
        y, t = _rk4_many(step, t, y, dt, 100)
        lowest = min(lowest, float(y[0]))
    assert lowest > 0.5 * pv and float(y[0]) < 0.2 * P0      # collapsing, still above the floor
    # 2 Pa: Radau's own tolerance (atol 1 Pa); measured difference 0.02 Pa
    assert float(y[0]) == pytest.approx(float(sol.sol(t)[0]), abs=2.0)


def _rk4(f, t, y, dt):
    k1 = f(t, y)
    k2 = f(t + dt / 2, y + dt / 2 * k1)
    k3 = f(t + dt / 2, y + dt / 2 * k2)
    k4 = f(t + dt, y + dt * k3)
    return y + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def _rk4_many(step, t, y, dt, n):
    for _ in range(n):
        y = step(t, y, dt)
        t += dt
    return y, t


# --- 7. energy sanity -------------------------------------------------------------------------

def test_valve_power_covers_mechanical_power(free_cylinder):
    x1, v, pa, pb = free_cylinder
    op, om = _np_pos(U_FREE), _np_pos(-U_FREE)
    q_pa, q_at = _np_orifice(op, PS - pa), _np_orifice(om, pa - P0)
    q_pb, q_bt = _np_orifice(om, PS - pb), _np_orifice(op, pb - P0)
    hydraulic = PS * (q_pa + q_pb) - P0 * (q_at + q_bt)       # W, delivered by the supply
    piston = (A1 * pa - A2 * pb) * v                          # W, into the mechanism (friction)
    throttling = ((PS - pa) * q_pa + (pa - P0) * q_at + (PS - pb) * q_pb + (pb - P0) * q_bt)
    assert piston > 0 and throttling > 0
    # at steady state the chambers store nothing: supply power = piston power + throttling
    assert hydraulic == pytest.approx(piston + throttling, rel=1e-6)
    assert piston == pytest.approx(float(hyd.friction_force(v, P)) * v, rel=1e-6)
