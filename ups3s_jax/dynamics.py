"""Rigid-body dynamics of the 3UPS/S mechanism by Kane's method (model.md 3; Eq. 8-9, Appendix).

Generalised speeds are the platform angular velocity omega in {N} (Eq. 7). Seven bodies carry
mass and inertia: the platform W_u and, per leg, the barrel L_d and the rod L_u. Kane's equations
read T + M Q + F* = 0 (Eq. 8) with

  T   generalised active force of gravity and the external wrench (A1),
  M   = J^T, the mapping of the actuator forces Q (A4),
  F*  = -(H(q) omegadot + c(q, omega)), the generalised inertia force (A6-A8).

Partial velocities are written in closed form (Table 1, Eq. A9-A10), as 3x3 matrices that map
omega to each body's velocity and angular velocity (:func:`body_jacobians`):

  platform:  v_c = -[R r_c]x omega,  omega_p = omega
  leg i:     v_A = -[R a_i]x omega,  ldot = s . v_A,  sdot = S omega = (I - s s^T) v_A / l,
             omega_L = s x sdot (no spin about s: the universal joint forbids it),
             barrel centre  v = d_b sdot,  rod centre  v = ldot s + (l - d_r) sdot.

The velocity-product accelerations (omegadot = 0) are propagated the same way:
a_A = omega x (omega x R a_i), lddot = s . a_A + l |sdot|^2, sddot = (a_A - lddot s - 2 ldot sdot)/l,
alpha_L = s x sddot. The legs are axisymmetric and never spin, so only their transverse inertia
I_t (barrel + rod) enters, and their gyroscopic term vanishes.

How the sums are evaluated. With J_i = R a_i x s_i (row i of J), S^T s = 0 (sdot is perpendicular
to s), and [s]x^T [s]x = I - s s^T, the Kane sums of leg i collapse to

  H_i = m_r J_i J_i^T + k_i S^T S,   S^T S = (|R a_i|^2 I - (R a_i)(R a_i)^T - J_i J_i^T) / l^2,
  c_i = m_r (s . a_A + d_r |sdot|^2) J_i + S^T (k_i sddot + 2 m_r (l - d_r) ldot sdot),
  T_i = m_r (s . g) J_i + (m_b d_b + m_r (l - d_r)) S^T g,
  with k_i = m_b d_b^2 + m_r (l - d_r)^2 + I_t  and  S^T x = (R a_i x x - (s . x) J_i) / l,

and the platform's to H_p = m_p (|r|^2 I - r r^T) + R diag(I_p) R^T, c_p = m_p r x (w x (w x r))
+ w x (I_N w), T_p = r x (m_p g + F_ext) + tau_ext (r = R r_c). These are the same sums as
m V^T V, m V^T a and m V^T g over the Table 1 matrices, multiplied out (a few dozen flops per leg
instead of several hundred), and no autodiff is used, so they are cheap inside an integrator.

Implementation: every quantity is held as components (tuples of arrays, see ``linalg``), so the
arithmetic is elementwise on arrays of the caller's shape (() for one state, (B,) under ``vmap``,
the batch innermost). ``*_components`` functions work on :class:`MechanismTerms`; the public
functions take and return ordinary arrays ((3,), (3, 3)) and keep their documented signatures.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .kinematics import (LegComponents, LegGeometry, _stack_legs, leg_geometry_components,
                         leg_jacobian_components, leg_sum)
from .linalg import (as_mat, as_vec, broadcast_last, madd, materialize, mmatmul, mmatvec, mouter,
                     mscale, mskew, msolve, mtranspose, stack_mat, stack_vec, vadd, vcross, vdot, vscale, vsub)
from .params import Params

__all__ = [
    "BodyJacobians",
    "body_jacobians",
    "mass_matrix",
    "bias_forces",
    "generalized_active_force",
    "generalized_inertia_force",
    "mapping_matrix",
    "inverse_dynamics",
    "forward_dynamics",
    "kinetic_energy",
    "potential_energy",
    "MechanismTerms",
    "mechanism_terms",
    "mass_matrix_components",
    "bias_forces_components",
    "active_force_components",
    "forward_dynamics_components",
    "generalized_actuator_force",
]


# ---------------------------------------------------------------------------------------------
# component forms


class MechanismTerms(NamedTuple):
    """What H, c and T need at an attitude q, on components (see ``linalg``, ``kinematics``).

    geometry: kinematics.LegComponents (upper arms R a_i, leg vectors, lengths, unit vectors;
      per-leg vectors are tuples of three (..., 3 legs) arrays)
    jacobian: per-leg vector J_i = R a_i x s_i (rows of J)
    com_arm: R r_c, from P to the platform centre of mass in {N}
    platform_inertia: central platform inertia in {N}, R diag(I) R^T (tuple of rows)
    """

    geometry: LegComponents
    jacobian: tuple
    com_arm: tuple
    platform_inertia: tuple


def _platform_inertia(rot, p: Params):
    """R diag(I) R^T from the rows of R (symmetric: upper triangle, mirrored)."""
    inertia = as_vec(p.platform_inertia)
    r_scaled = tuple(tuple(r[m] * inertia[m] for m in range(3)) for r in rot)
    out = {}
    for j in range(3):
        for k in range(j, 3):
            out[j, k] = vdot(r_scaled[j], rot[k])
    return tuple(tuple(out[min(j, k), max(j, k)] for k in range(3)) for j in range(3))


def _legs(x):
    """A per-sample scalar as a per-leg one (repeated over the leg axis; ``linalg.broadcast_last``:
    its reverse mode adds the legs instead of reducing them in a kernel of its own)."""
    return broadcast_last(x)


def mechanism_terms(q, p: Params) -> MechanismTerms:
    """:class:`MechanismTerms` at q = (q1, q2, q3) (components)."""
    g = leg_geometry_components(q, p)
    jac = leg_jacobian_components(g)
    com_arm = mmatvec(g.rotation, as_vec(p.platform_com))
    inertia = _platform_inertia(g.rotation, p)
    # stored once: every later term (H, c, T, leg rates) reads these; without the boundary XLA
    # re-computes them from the trigonometric values in each of its fusions
    per_leg = materialize(g.upper_arm + g.direction + jac + (g.length,), q[0])
    per_sample = materialize(com_arm + (inertia[0][0], inertia[0][1], inertia[0][2],
                                        inertia[1][1], inertia[1][2], inertia[2][2]), q[0])
    i00, i01, i02, i11, i12, i22 = per_sample[3:]
    g = g._replace(upper_arm=per_leg[0:3], direction=per_leg[3:6], length=per_leg[9])
    return MechanismTerms(g, per_leg[6:9], per_sample[0:3],
                          ((i00, i01, i02), (i01, i11, i12), (i02, i12, i22)))


def _terms_from_bodies(b: "BodyJacobians") -> MechanismTerms:
    """The terms contained in an (array) :class:`BodyJacobians`."""
    geo = b.geometry
    g = LegComponents(None, tuple(geo.upper_arm[..., k] for k in range(3)),
                      tuple(geo.leg_vector[..., k] for k in range(3)), geo.length,
                      tuple(geo.direction[..., k] for k in range(3)))
    return MechanismTerms(g, tuple(b.leg_jacobian[..., k] for k in range(3)),
                          as_vec(b.platform_com_arm), as_mat(b.platform_inertia))


def _terms(q, p, bodies):
    return mechanism_terms(as_vec(q), p) if bodies is None else _terms_from_bodies(bodies)


def _leg_inertia_scale(length, p: Params):
    """k = m_b d_b^2 + m_r (l - d_r)^2 + I_t, kg m^2 (the S^T S coefficient of one leg)."""
    c = length - p.rod_com_offset
    return (p.barrel_mass * p.barrel_com_offset**2 + p.rod_mass * c * c
            + (p.barrel_inertia_transverse + p.rod_inertia_transverse))


def _s_transpose(arm, s, jac, length, x):
    """S^T x = (R a x x - (s . x) J) / l for the sdot map S of each leg."""
    return vscale(1.0 / length, vsub(vcross(arm, x), vscale(vdot(s, x), jac)))


def _sym(entries):
    """Symmetric 3x3 from its upper triangle {(i, j): value, i <= j}."""
    return tuple(tuple(entries[min(i, j), max(i, j)] for j in range(3)) for i in range(3))


def mass_matrix_components(t: MechanismTerms, p: Params):
    """H(q) as a tuple of rows (see the module docstring for the closed form)."""
    r = t.com_arm
    r2 = vdot(r, r)
    g, jac = t.geometry, t.jacobian
    arm, length = g.upper_arm, g.length
    a2 = vdot(arm, arm)
    k_over_l2 = _leg_inertia_scale(length, p) / (length * length)
    h = {}
    for i in range(3):
        for j in range(i, 3):
            jj = jac[i] * jac[j]
            sts = (a2 if i == j else 0.0) - arm[i] * arm[j] - jj
            legs = leg_sum(p.rod_mass * jj + k_over_l2 * sts)
            h[i, j] = (p.platform_mass * ((r2 if i == j else 0.0) - r[i] * r[j])
                       + t.platform_inertia[i][j]) + legs
    return _sym(h)


def bias_forces_components(t: MechanismTerms, omega, p: Params):
    """c(q, omega) (components): -F* at omegadot = 0 (A6-A10)."""
    r = t.com_arm
    acc_com = vcross(omega, vcross(omega, r))
    c = vadd(vscale(p.platform_mass, vcross(r, acc_com)),
             vcross(omega, mmatvec(t.platform_inertia, omega)))
    g, jac = t.geometry, t.jacobian
    arm, length, s = g.upper_arm, g.length, g.direction
    w = tuple(_legs(x) for x in omega)
    v_a = vcross(w, arm)
    a_a = vcross(w, v_a)
    ldot = vdot(s, v_a)
    inv_l = 1.0 / length
    sdot = vscale(inv_l, vsub(v_a, vscale(ldot, s)))
    sdot2 = vdot(sdot, sdot)
    s_a = vdot(s, a_a)
    lddot = s_a + length * sdot2
    sddot = vscale(inv_l, vsub(vsub(a_a, vscale(lddot, s)), vscale(2.0 * ldot, sdot)))
    x = vadd(vscale(_leg_inertia_scale(length, p), sddot),
             vscale(2.0 * p.rod_mass * (length - p.rod_com_offset) * ldot, sdot))
    # the per-leg terms are stored once (each feeds all three components of c)
    coef, *x = materialize((p.rod_mass * (s_a + p.rod_com_offset * sdot2),) + x, omega[0])
    legs = vadd(vscale(coef, jac), _s_transpose(arm, s, jac, length, tuple(x)))
    return vadd(c, tuple(leg_sum(v) for v in legs))


def _gravity_components(p: Params):
    z = jnp.zeros_like(p.gravity)
    return (z, z, -p.gravity)


def active_force_components(t: MechanismTerms, p: Params, wrench=None):
    """T(q) (components); ``wrench`` = (force, torque), each components or None."""
    grav = _gravity_components(p)
    force = vadd(vscale(p.platform_mass, grav), as_vec(p.external_force))
    torque = as_vec(p.external_torque)
    if wrench is not None:
        force = vadd(force, wrench[0])
        torque = vadd(torque, wrench[1])
    out = vadd(vcross(t.com_arm, force), torque)
    g, jac = t.geometry, t.jacobian
    arm, length, s = g.upper_arm, g.length, g.direction
    grav_legs = tuple(_legs(x) for x in grav)
    scale = p.barrel_mass * p.barrel_com_offset + p.rod_mass * (length - p.rod_com_offset)
    legs = vadd(vscale(p.rod_mass * vdot(s, grav_legs), jac),
                vscale(scale, _s_transpose(arm, s, jac, length, grav_legs)))
    return vadd(out, tuple(leg_sum(v) for v in legs))


def solve_spd_components(h, b):
    """H x = b for a symmetric 3x3 H (tuple of rows, components) by the adjugate (one
    division); entries broadcast."""
    (a, b_, c), (_, e, f), (_, _, i) = h          # symmetric: lower triangle = upper
    c00, c01, c02 = e * i - f * f, c * f - b_ * i, b_ * f - c * e
    c11, c12, c22 = a * i - c * c, c * b_ - a * f, a * e - b_ * b_
    inv_det = 1.0 / (a * c00 + b_ * c01 + c * c02)
    return ((c00 * b[0] + c01 * b[1] + c02 * b[2]) * inv_det,
            (c01 * b[0] + c11 * b[1] + c12 * b[2]) * inv_det,
            (c02 * b[0] + c12 * b[1] + c22 * b[2]) * inv_det)


def generalized_actuator_force(t: MechanismTerms, actuator_forces):
    """J^T Q (components) for per-leg forces Q ((..., 3 legs) array)."""
    return tuple(leg_sum(actuator_forces * j) for j in t.jacobian)


def forward_dynamics_components(t: MechanismTerms, omega, actuator_forces, p: Params,
                                wrench=None):
    """omegadot (components) from the actuator forces ((..., 3 legs) array):
    H omegadot = J^T Q + T - c."""
    rhs = vadd(vsub(active_force_components(t, p, wrench), bias_forces_components(t, omega, p)),
               generalized_actuator_force(t, actuator_forces))
    h = mass_matrix_components(t, p)
    # H (upper triangle) and the right-hand side are stored once: each is a long chain of cheap
    # arithmetic that XLA would otherwise re-compute in every component of the solve
    upper = (h[0][0], h[0][1], h[0][2], h[1][1], h[1][2], h[2][2])
    upper_rhs = materialize(upper + rhs, omega[0])
    (h00, h01, h02, h11, h12, h22), rhs = upper_rhs[:6], upper_rhs[6:]
    return solve_spd_components(((h00, h01, h02), (h01, h11, h12), (h02, h12, h22)), rhs)


def _wrench_components(wrench):
    if wrench is None:
        return None
    return as_vec(wrench[0]), as_vec(wrench[1])


# ---------------------------------------------------------------------------------------------
# public array forms


class BodyJacobians(NamedTuple):
    """Partial velocities of every body (Table 1) at q, as matrices acting on omega.

    platform_com_arm: (3,) m, R r_c, from P to the platform centre of mass in {N}
    platform_com: (3, 3) m, v_c = platform_com @ omega
    platform_inertia: (3, 3) kg m^2, central inertia in {N}, R diag(I) R^T
    barrel_com: (3 legs, 3, 3) m, rod_com: (3 legs, 3, 3) m
    leg_angular: (3 legs, 3, 3), omega_L = leg_angular @ omega
    leg_jacobian: (3 legs, 3) m, J
    geometry: the LegGeometry at q
    """

    platform_com_arm: jax.Array
    platform_com: jax.Array
    platform_inertia: jax.Array
    barrel_com: jax.Array
    rod_com: jax.Array
    leg_angular: jax.Array
    leg_jacobian: jax.Array
    geometry: object


def body_jacobians(q, p: Params) -> BodyJacobians:
    """Partial velocities and partial angular velocities of all bodies at q (Table 1, A9-A10)."""
    t = mechanism_terms(as_vec(q), p)
    g = t.geometry
    arm, length, s = g.upper_arm, g.length, g.direction
    eye = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    v_arm = mscale(-1.0, mskew(arm))                               # v_A = v_arm @ omega
    ss = mouter(s, s)
    perp = madd(eye, mscale(-1.0, ss))
    sdot = mscale(1.0 / length, mmatmul(perp, v_arm))              # sdot = sdot @ omega
    barrel = mscale(p.barrel_com_offset, sdot)
    rod = madd(mmatmul(ss, v_arm), mscale(length - p.rod_com_offset, sdot))
    angular = mmatmul(mskew(s), sdot)

    def legs(m):
        # rows and columns of each leg's matrix: (..., 3 legs, 3, 3)
        return jnp.stack([jnp.stack(jnp.broadcast_arrays(*r), -1) for r in m], -2)

    geometry = LegGeometry(_stack_legs(g.upper_arm), _stack_legs(g.leg_vector), g.length,
                           _stack_legs(g.direction))
    return BodyJacobians(
        platform_com_arm=stack_vec(t.com_arm),
        platform_com=stack_mat(mscale(-1.0, mskew(t.com_arm))),
        platform_inertia=stack_mat(t.platform_inertia),
        barrel_com=legs(barrel),
        rod_com=legs(rod),
        leg_angular=legs(angular),
        leg_jacobian=_stack_legs(t.jacobian),
        geometry=geometry,
    )


def mapping_matrix(q, p: Params):
    """M(q) = J(q)^T, (3, 3): generalised force of the actuator forces is M Q (Eq. 8, A4)."""
    jac = mechanism_terms(as_vec(q), p).jacobian          # J[i][k] = jac[k][..., i]
    return stack_mat(tuple(tuple(jac[k][..., i] for i in range(3)) for k in range(3)))


def mass_matrix(q, p: Params, bodies: BodyJacobians | None = None):
    """Generalised inertia H(q), (3, 3) kg m^2, symmetric positive definite, in omega coordinates.

    H = m_p V_c^T V_c + I_p + sum_i (m_b V_b^T V_b + m_r V_r^T V_r + I_t Omega_L^T Omega_L),
    evaluated in the closed form of the module docstring. ``bodies``: an optional
    ``body_jacobians(q, p)`` whose geometry, J and platform terms are reused.
    """
    return stack_mat(mass_matrix_components(_terms(q, p, bodies), p))


def bias_forces(q, omega, p: Params, bodies: BodyJacobians | None = None):
    """Velocity-product forces c(q, omega), (3,) N m: -F* at omegadot = 0 (A6-A10)."""
    return stack_vec(bias_forces_components(_terms(q, p, bodies), as_vec(omega), p))


def generalized_active_force(q, p: Params, wrench=None, bodies: BodyJacobians | None = None):
    """T(q), (3,) N m: gravity on all seven bodies plus the external load on the platform (A1-A3).

    The load is the constant ``p.external_force`` (at the platform centre of mass) and
    ``p.external_torque``, both in {N}, plus the optional time-varying ``wrench`` = (force (3,) N,
    torque (3,) N m) given by the caller (e.g. a disturbance of a rollout).
    """
    return stack_vec(active_force_components(_terms(q, p, bodies), p,
                                             _wrench_components(wrench)))


def generalized_inertia_force(q, omega, omegadot, p: Params, bodies: BodyJacobians | None = None):
    """F*(q, omega, omegadot) = -(H omegadot + c), (3,) N m (A6-A8)."""
    t = _terms(q, p, bodies)
    h_wd = mmatvec(mass_matrix_components(t, p), as_vec(omegadot))
    return stack_vec(vscale(-1.0, vadd(h_wd, bias_forces_components(t, as_vec(omega), p))))


def inverse_dynamics(q, omega, omegadot, p: Params, wrench=None):
    """Actuator forces Q (3,) N for a motion (Eq. 9): Q = -M^{-1} (T + F*), M = J^T.

    Args:
      q: (3,) rad attitude; omega: (3,) rad/s and omegadot: (3,) rad/s^2 in {N}.
      wrench: optional extra (force, torque) on the platform, see ``generalized_active_force``.
    Returns: (3,) N, positive extends the leg; gravity included; the external load is the one in
      ``p`` (zero by default) plus ``wrench``.
    """
    t = mechanism_terms(as_vec(q), p)
    h_wd = mmatvec(mass_matrix_components(t, p), as_vec(omegadot))
    rhs = vsub(vadd(h_wd, bias_forces_components(t, as_vec(omega), p)),
               active_force_components(t, p, _wrench_components(wrench)))
    # J^T Q = H omegadot + c - T, with (J^T)[k][i] = J[i][k] = jac[k][..., i]
    jt = tuple(tuple(t.jacobian[k][..., i] for i in range(3)) for k in range(3))
    return stack_vec(msolve(jt, rhs))


def forward_dynamics(q, omega, actuator_forces, p: Params, wrench=None):
    """Angular acceleration omegadot (3,) rad/s^2 from actuator forces Q (3,) N (Eq. 8 solved):
    H omegadot = J^T Q + T - c."""
    t = mechanism_terms(as_vec(q), p)
    return stack_vec(forward_dynamics_components(t, as_vec(omega), jnp.asarray(actuator_forces),
                                                 p, _wrench_components(wrench)))


def kinetic_energy(q, omega, p: Params):
    """Kinetic energy of all seven bodies, J: (1/2) omega^T H(q) omega."""
    w = as_vec(omega)
    return 0.5 * vdot(w, mmatvec(mass_matrix_components(mechanism_terms(as_vec(q), p), p), w))


def potential_energy(q, p: Params):
    """Gravitational potential of all seven bodies relative to z = 0, J (no external load)."""
    g = leg_geometry_components(as_vec(q), p)
    z_platform = p.joint_height + mmatvec(g.rotation, as_vec(p.platform_com))[2]
    # the lower joints B_i lie in the plane z = 0
    z_barrel = leg_sum(p.barrel_com_offset * g.direction[2])
    z_rod = leg_sum((g.length - p.rod_com_offset) * g.direction[2])
    return p.gravity * (p.platform_mass * z_platform + p.barrel_mass * z_barrel
                        + p.rod_mass * z_rod)
