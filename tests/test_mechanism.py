"""Kinematics and Kane dynamics of the 3UPS/S against independent checks (issue: foundation)."""

import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ups3s_jax as ups

# independent check values, provenance in tests/data/mechanism_reference_values.md
REFERENCE = pathlib.Path(__file__).resolve().parent / "data" / "mechanism_reference_values.json"
P = ups.default_params(jnp.float64)


def _reference_states():
    return [{k: np.asarray(v) for k, v in s.items()} for s in json.loads(REFERENCE.read_text())["states"]]


def _grid():
    """|roll|, |pitch| <= 0.2 rad, yaw = pi/6 +- 0.1 (the workspace the issue asks for)."""
    r = np.linspace(-0.2, 0.2, 5)
    y = np.pi / 6 + np.array([-0.1, 0.0, 0.1])
    return np.array([[a, b, c] for a in r for b in r for c in y])


# --- independent check values (Lagrange formulation, checked against MuJoCo) -------------------

def test_agrees_with_reference_values():
    # 1e-9: the reference is exact to ~1e-12; float64 round-off here is ~1e-14.
    for s in _reference_states():
        q, w, wd = s["q"], s["omega"], s["omegadot"]
        np.testing.assert_allclose(ups.leg_lengths(q, P), s["leg_lengths"], rtol=0, atol=1e-9)
        np.testing.assert_allclose(ups.leg_jacobian(q, P), s["leg_jacobian"], rtol=0, atol=1e-9)
        np.testing.assert_allclose(ups.mass_matrix(q, P), s["mass_matrix_omega"], rtol=0, atol=1e-9)
        np.testing.assert_allclose(ups.inverse_dynamics(q, w, wd, P), s["inverse_dynamics"],
                                   rtol=1e-10, atol=1e-9)


def test_home_leg_length_is_mid_stroke():
    np.testing.assert_allclose(ups.home_leg_lengths(P), 1.179546, atol=5e-7)
    np.testing.assert_allclose(ups.actuator_displacement(ups.home_attitude(P), P), 0.225, atol=1e-12)


# --- kinematics -------------------------------------------------------------------------------

def test_rotation_matrix_is_a_rotation():
    for q in _grid()[::7]:
        r = ups.rotation_matrix(q)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-14)
        np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-14)


def test_angular_velocity_map_matches_rotation_derivative():
    # [omega]x = Rdot R^T, omega = W qdot: an independent check of W by differentiating R.
    q = jnp.array([0.13, -0.07, 0.6])
    qdot = jnp.array([0.3, -0.2, 0.5])
    _, rdot = jax.jvp(ups.rotation_matrix, (q,), (qdot,))
    omega_x = rdot @ ups.rotation_matrix(q).T
    omega = jnp.array([omega_x[2, 1], omega_x[0, 2], omega_x[1, 0]])
    np.testing.assert_allclose(omega_x, -omega_x.T, atol=1e-14)
    np.testing.assert_allclose(ups.angular_velocity_map(q) @ qdot, omega, atol=1e-14)


def test_ik_fk_round_trip_on_workspace_grid():
    qs = jnp.asarray(_grid())
    lengths = jax.vmap(ups.leg_lengths, (0, None))(qs, P)
    recovered = jax.jit(jax.vmap(ups.forward_kinematics, (0, None)))(lengths, P)
    assert float(jnp.max(jnp.abs(recovered - qs))) < 1e-10


def test_forward_kinematics_gradient_is_inverse_of_ik_jacobian():
    q = jnp.array([0.1, -0.15, np.pi / 6 + 0.05])
    lengths = ups.leg_lengths(q, P)
    dq_dl = jax.jacfwd(ups.forward_kinematics)(lengths, P)
    dl_dq = jax.jacfwd(ups.leg_lengths)(q, P)
    np.testing.assert_allclose(dq_dl @ dl_dq, np.eye(3), atol=1e-10)
    # reverse mode too (the implicit-function rule, not the Newton iterations, is differentiated)
    g = jax.grad(lambda l: ups.forward_kinematics(l, P)[0])(lengths)
    np.testing.assert_allclose(g, dq_dl[0], atol=1e-10)


def test_leg_jacobian_matches_autodiff_of_leg_lengths():
    # ldot = dl/dq qdot = dl/dq W^{-1} omega  =>  J = (dl/dq) W^{-1}
    for q in _grid()[::5]:
        q = jnp.asarray(q)
        auto = jax.jacfwd(ups.leg_lengths)(q, P) @ jnp.linalg.inv(ups.angular_velocity_map(q))
        np.testing.assert_allclose(ups.leg_jacobian(q, P), auto, atol=1e-13)


def test_stroke_check_names_leg_time_and_excess():
    x1 = np.array([[0.2, 0.2, 0.2], [0.2, 0.46, 0.2], [-0.01, 0.2, 0.2]])
    with pytest.raises(ValueError, match=r"leg 2 .* t = 0\.0010 s.*0\.010000 m above"):
        ups.check_stroke(x1, np.array([0.0, 0.001, 0.002]), P)
    assert ups.check_stroke(x1[:1], np.array([0.0]), P) is None
    np.testing.assert_allclose(ups.stroke_excess(x1, P)[2], [-0.01, 0, 0])


# --- dynamics ---------------------------------------------------------------------------------

def test_static_leg_forces_at_home_are_equal_by_symmetry():
    q_home = ups.home_attitude(P)
    forces = ups.inverse_dynamics(q_home, jnp.zeros(3), jnp.zeros(3), P)
    np.testing.assert_allclose(forces, forces[0], rtol=1e-12)
    # centre of mass above P: the legs pull (about -12 N each, docs/model.md section 1)
    assert -13.0 < float(forces[0]) < -11.0


def test_kane_equation_holds_for_inverse_dynamics():
    q, w, wd = jnp.array([0.1, -0.05, 0.5]), jnp.array([0.2, 0.1, -0.3]), jnp.array([1.0, -2.0, .5])
    forces = ups.inverse_dynamics(q, w, wd, P)
    residual = (ups.generalized_active_force(q, P) + ups.mapping_matrix(q, P) @ forces
                + ups.generalized_inertia_force(q, w, wd, P))
    np.testing.assert_allclose(residual, 0, atol=1e-11)


def test_forward_dynamics_inverts_inverse_dynamics():
    key = jax.random.PRNGKey(0)
    for q in _grid()[::6]:
        key, k1, k2 = jax.random.split(key, 3)
        w, wd = jax.random.normal(k1, (3,)), 3 * jax.random.normal(k2, (3,))
        forces = ups.inverse_dynamics(q, w, wd, P)
        np.testing.assert_allclose(ups.forward_dynamics(q, w, forces, P), wd, atol=1e-10)


def test_mass_matrix_symmetric_positive_definite():
    for q in _grid():
        h = np.asarray(ups.mass_matrix(q, P))
        np.testing.assert_allclose(h, h.T, atol=1e-12)
        assert np.linalg.eigvalsh(h).min() > 10.0  # at least the platform's 12.5 + m r^2 about P


def test_mass_matrix_is_hessian_of_kinetic_energy():
    q = jnp.array([0.12, -0.05, 0.55])
    hess = jax.hessian(ups.kinetic_energy, argnums=1)(q, jnp.zeros(3), P)
    np.testing.assert_allclose(hess, ups.mass_matrix(q, P), atol=1e-12)


def _smooth_motion(t):
    """A random-looking smooth attitude path q(t) inside the workspace."""
    q = jnp.array([0.1 * jnp.sin(2.1 * t + 0.3) + 0.03 * jnp.sin(7.3 * t),
                   -0.08 * jnp.cos(1.7 * t) + 0.04 * jnp.sin(5.1 * t + 1.0),
                   np.pi / 6 + 0.05 * jnp.sin(3.3 * t)])
    return q


def _motion_state(t):
    q, qdot = jax.jvp(_smooth_motion, (t,), (jnp.ones_like(t),))
    omega = ups.angular_velocity_map(q) @ qdot
    return q, omega


def test_power_balance_along_smooth_motion():
    # Q . ldot = d/dt (kinetic + potential energy) when no other load acts.
    def energy(t):
        q, omega = _motion_state(t)
        return ups.kinetic_energy(q, omega, P) + ups.potential_energy(q, P)

    for t in np.linspace(0.0, 3.0, 7):
        t = jnp.asarray(t)
        q, omega = _motion_state(t)
        omegadot = jax.jacfwd(lambda s: _motion_state(s)[1])(t)
        forces = ups.inverse_dynamics(q, omega, omegadot, P)
        power = forces @ (ups.leg_jacobian(q, P) @ omega)
        denergy = jax.grad(energy)(t)
        np.testing.assert_allclose(power, denergy, rtol=1e-10, atol=1e-9)


def test_unactuated_mechanism_conserves_energy():
    # Q = 0: the platform falls like an inverted pendulum about P. RK4 at 1e-4 s for 0.4 s has a
    # local error ~ (w h)^5 with w ~ 10 rad/s: energy must hold to ~1e-9 of its scale.
    dt, steps = 1e-4, 4000
    zero = jnp.zeros(3)

    def rhs(state):
        q, omega = state
        return ups.attitude_rate(q, omega), ups.forward_dynamics(q, omega, zero, P)

    def rk4(state, _):
        k1 = rhs(state)
        k2 = rhs(jax.tree.map(lambda s, k: s + 0.5 * dt * k, state, k1))
        k3 = rhs(jax.tree.map(lambda s, k: s + 0.5 * dt * k, state, k2))
        k4 = rhs(jax.tree.map(lambda s, k: s + dt * k, state, k3))
        new = jax.tree.map(lambda s, a, b, c, d: s + dt / 6 * (a + 2 * b + 2 * c + d),
                           state, k1, k2, k3, k4)
        q, omega = new
        return new, ups.kinetic_energy(q, omega, P) + ups.potential_energy(q, P)

    q0 = jnp.array([0.05, -0.03, np.pi / 6])
    omega0 = jnp.array([0.1, -0.05, 0.3])      # a yaw spin too, so the bias terms all take part
    e0 = ups.kinetic_energy(q0, omega0, P) + ups.potential_energy(q0, P)
    (q_end, omega_end), energy = jax.jit(lambda s: jax.lax.scan(rk4, s, None, length=steps))(
        (q0, omega0))
    # it really fell: kinetic energy grew from 1.2 J by more than a joule
    assert float(ups.kinetic_energy(q_end, omega_end, P)) > float(
        ups.kinetic_energy(q0, omega0, P)) + 1.0
    assert float(jnp.max(jnp.abs(energy - e0))) < 1e-9 * float(jnp.abs(e0))


def test_float32_agrees_with_float64():
    # float32 eps = 1.2e-7. Leg lengths ~1.2 m: a few ulp -> 1e-6 m. FK: dq/dl has norm ~12 rad/m
    # (the soft yaw direction), so 1e-5 rad. Inverse dynamics: Q = J^-T (terms ~ 200 N m), with
    # J entries ~0.08 m in yaw -> ~ 2e3 N of cancelling terms * 1.2e-7 -> ~1e-3 N; allow 5e-3 N.
    p32 = ups.default_params(jnp.float32)
    for q in _grid()[::4]:
        q64 = jnp.asarray(q, jnp.float64)
        q32 = jnp.asarray(q, jnp.float32)
        l32 = ups.leg_lengths(q32, p32)
        assert l32.dtype == jnp.float32
        np.testing.assert_allclose(l32, ups.leg_lengths(q64, P), atol=1e-6)
        np.testing.assert_allclose(ups.forward_kinematics(l32, p32), q64, atol=1e-5)
        w, wd = np.array([0.2, -0.1, 0.05]), np.array([0.5, 1.0, -0.3])
        f32 = ups.inverse_dynamics(q32, w.astype(np.float32), wd.astype(np.float32), p32)
        assert f32.dtype == jnp.float32
        np.testing.assert_allclose(f32, ups.inverse_dynamics(q64, w, wd, P), atol=5e-3)


def test_functions_batch_under_vmap_and_differentiate_in_parameters():
    qs = jnp.asarray(_grid()[:6])
    batched = jax.vmap(ups.inverse_dynamics, (0, None, None, None))(qs, jnp.zeros(3), jnp.zeros(3), P)
    single = jnp.stack([ups.inverse_dynamics(q, jnp.zeros(3), jnp.zeros(3), P) for q in qs])
    np.testing.assert_allclose(batched, single, atol=1e-12)
    # a sweep over a parameter leaf: heavier payload -> proportionally larger platform share
    masses = jnp.array([100.0, 200.0, 400.0])
    sweep = jax.vmap(lambda m: ups.inverse_dynamics(qs[0], jnp.zeros(3), jnp.zeros(3),
                                                    P.replace(platform_mass=m)))(masses)
    assert sweep.shape == (3, 3)
    grads = jax.grad(lambda p: ups.inverse_dynamics(qs[1], jnp.ones(3), jnp.ones(3), p).sum())(P)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree.leaves(grads))
    assert float(grads.platform_mass) != 0.0


# --- parameters -------------------------------------------------------------------------------

@pytest.mark.parametrize("field, value, message", [
    ("platform_mass", -1.0, r"platform_mass = -1.* must be > 0"),
    ("bulk_modulus", 0.0, r"bulk_modulus = 0.* must be > 0"),
    ("rod_diameter", 0.05, r"rod_diameter = 0.05.* < bore_diameter"),
    ("supply_pressure", 5e4, r"supply_pressure = 50000.* > tank_pressure"),
    ("platform_inertia", jnp.array([1.0, 1.0, 5.0]), r"platform_inertia .* triangle inequality"),
    ("rod_inertia_axial", 1.0, r"rod_inertia_axial = 1.*triangle inequality"),
    ("stroke", 3.0, r"stroke = 3.* < 2 \* home leg length"),
    ("viscous_friction", float("nan"), r"viscous_friction = nan .* finite"),
])
def test_validation_names_field_value_and_range(field, value, message):
    with pytest.raises(ValueError, match=message):
        ups.validate_params(P.replace(**{field: jnp.asarray(value)}))


def test_defaults_are_valid_and_every_number_is_a_leaf():
    assert ups.validate_params(P) is P
    leaves = jax.tree.leaves(P)
    assert len(leaves) == len(P.__dataclass_fields__)
    # a batched sweep of one leaf validates element-wise
    ups.validate_params(P.replace(bulk_modulus=jnp.array([2e8, 7e8, 1.4e9])))
    with pytest.raises(ValueError, match="bulk_modulus"):
        ups.validate_params(P.replace(bulk_modulus=jnp.array([2e8, -1.0])))
