"""Rigid-body dynamics of the 3UPS/S mechanism by Kane's method (SPEC 2; paper Eq. 8-9, Appendix).

Generalised speeds are the platform angular velocity omega in {N} (Eq. 7). Seven bodies carry
mass and inertia: the platform W_u and, per leg, the barrel L_d and the rod L_u. Kane's equations
read T + M Q + F* = 0 (Eq. 8) with

  T   generalised active force of gravity and the external wrench (A1),
  M   = J^T, the mapping of the actuator forces Q (A4),
  F*  = -(H(q) omegadot + c(q, omega)), the generalised inertia force (A6-A8).

Partial velocities are written in closed form (Table 1, Eq. A9-A10), as 3x3 matrices that map
omega to each body's velocity and angular velocity:

  platform:  v_c = -[R r_c]x omega,  omega_p = omega
  leg i:     v_A = -[R a_i]x omega,  ldot = s . v_A,  sdot = (I - s s^T) v_A / l,
             omega_L = s x sdot (no spin about s: the universal joint forbids it),
             barrel centre  v = d_b sdot,  rod centre  v = ldot s + (l - d_r) sdot.

The velocity-product accelerations (omegadot = 0) are propagated the same way:
a_A = omega x (omega x R a_i), lddot = s . a_A + l |sdot|^2, sddot = (a_A - lddot s - 2 ldot sdot)/l,
alpha_L = s x sddot. No autodiff is used, so these functions are cheap inside an integrator.
The legs are axisymmetric and never spin, so only their transverse inertia enters.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .kinematics import leg_geometry, leg_jacobian, rotation_matrix
from .linalg import dot3, matmul, matvec, small_sum, solve3, vecmat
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
]


def _skew(v):
    """[v]x for (..., 3) -> (..., 3, 3), so that [v]x w = v x w."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack([jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1),
                      jnp.stack([-y, x, o], -1)], -2)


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
    rot = rotation_matrix(q)
    g = leg_geometry(q, p)
    s, l = g.direction, g.length[:, None, None]
    com_arm = matvec(rot, p.platform_com)
    v_arm = -_skew(g.upper_arm)                                  # v_A = v_arm @ omega
    ss = s[:, :, None] * s[:, None, :]
    perp = jnp.eye(3, dtype=s.dtype) - ss
    sdot = matmul(perp, v_arm) / l                                     # sdot = sdot_map @ omega
    return BodyJacobians(
        platform_com_arm=com_arm,
        platform_com=-_skew(com_arm),
        platform_inertia=matmul(rot * p.platform_inertia, rot.T),
        barrel_com=p.barrel_com_offset * sdot,
        rod_com=matmul(ss, v_arm) + (l - p.rod_com_offset) * sdot,
        leg_angular=matmul(_skew(s), sdot),
        leg_jacobian=jnp.cross(g.upper_arm, s),
        geometry=g,
    )


def mapping_matrix(q, p: Params):
    """M(q) = J(q)^T, (3, 3): generalised force of the actuator forces is M Q (Eq. 8, A4)."""
    return leg_jacobian(q, p).T


def _leg_gram(a):
    """sum over legs l and rows k of a[l, k, i] a[l, k, j]: (3, 3, 3) -> (3, 3)."""
    return small_sum(a[..., :, None] * a[..., None, :], (0, 1))


def _leg_transpose_apply(a, v):
    """sum over legs l and rows k of a[l, k, i] v[l, k]: (3, 3, 3), (3, 3) -> (3,)."""
    return small_sum(a * v[..., None], (0, 1))


def _leg_transverse_inertia(p: Params):
    return p.barrel_inertia_transverse + p.rod_inertia_transverse


def mass_matrix(q, p: Params, bodies: BodyJacobians | None = None):
    """Generalised inertia H(q), (3, 3) kg m^2, symmetric positive definite, in omega coordinates.

    H = m_p V_c^T V_c + I_p + sum_i (m_b V_b^T V_b + m_r V_r^T V_r + I_t Omega_L^T Omega_L).
    """
    b = body_jacobians(q, p) if bodies is None else bodies
    h = p.platform_mass * matmul(b.platform_com.T, b.platform_com) + b.platform_inertia
    h = h + p.barrel_mass * _leg_gram(b.barrel_com)
    h = h + p.rod_mass * _leg_gram(b.rod_com)
    h = h + _leg_transverse_inertia(p) * _leg_gram(b.leg_angular)
    return h


def bias_forces(q, omega, p: Params, bodies: BodyJacobians | None = None):
    """Velocity-product forces c(q, omega), (3,) N m: -F* at omegadot = 0 (A6-A10)."""
    b = body_jacobians(q, p) if bodies is None else bodies
    g = b.geometry
    s, l = g.direction, g.length
    # platform: a_c = w x (w x r_c); Euler term w x (I w)
    acc_com = jnp.cross(omega, jnp.cross(omega, b.platform_com_arm))
    c = p.platform_mass * vecmat(acc_com, b.platform_com)
    c = c + jnp.cross(omega, matvec(b.platform_inertia, omega))
    # legs (velocity-product part of A10)
    v_a = jnp.cross(omega, g.upper_arm)
    a_a = jnp.cross(omega, v_a)
    ldot = dot3(s, v_a)
    sdot = (v_a - ldot[:, None] * s) / l[:, None]
    lddot = dot3(s, a_a) + l * dot3(sdot, sdot)
    sddot = (a_a - lddot[:, None] * s - 2 * ldot[:, None] * sdot) / l[:, None]
    acc_barrel = p.barrel_com_offset * sddot
    acc_rod = lddot[:, None] * s + 2 * ldot[:, None] * sdot + (l - p.rod_com_offset)[:, None] * sddot
    alpha_leg = jnp.cross(s, sddot)
    c = c + p.barrel_mass * _leg_transpose_apply(b.barrel_com, acc_barrel)
    c = c + p.rod_mass * _leg_transpose_apply(b.rod_com, acc_rod)
    # omega_L x (I omega_L) = 0 for an axisymmetric leg that does not spin
    c = c + _leg_transverse_inertia(p) * _leg_transpose_apply(b.leg_angular, alpha_leg)
    return c


def _gravity_vector(p: Params):
    z = jnp.zeros_like(p.gravity)
    return jnp.stack([z, z, -p.gravity])


def generalized_active_force(q, p: Params, wrench=None, bodies: BodyJacobians | None = None):
    """T(q), (3,) N m: gravity on all seven bodies plus the external load on the platform (A1-A3).

    The load is the constant ``p.external_force`` (at the platform centre of mass) and
    ``p.external_torque``, both in {N}, plus the optional time-varying ``wrench`` = (force (3,) N,
    torque (3,) N m) given by the caller (e.g. a disturbance of a rollout).
    """
    b = body_jacobians(q, p) if bodies is None else bodies
    grav = _gravity_vector(p)
    force = p.platform_mass * grav + p.external_force
    torque = p.external_torque
    if wrench is not None:
        force = force + wrench[0]
        torque = torque + wrench[1]
    t = vecmat(force, b.platform_com) + torque
    t = t + p.barrel_mass * _leg_transpose_apply(b.barrel_com, jnp.broadcast_to(grav, (3, 3)))
    t = t + p.rod_mass * _leg_transpose_apply(b.rod_com, jnp.broadcast_to(grav, (3, 3)))
    return t


def generalized_inertia_force(q, omega, omegadot, p: Params, bodies: BodyJacobians | None = None):
    """F*(q, omega, omegadot) = -(H omegadot + c), (3,) N m (A6-A8)."""
    b = body_jacobians(q, p) if bodies is None else bodies
    return -(matvec(mass_matrix(q, p, b), omegadot) + bias_forces(q, omega, p, b))


def inverse_dynamics(q, omega, omegadot, p: Params, wrench=None):
    """Actuator forces Q (3,) N for a motion (Eq. 9): Q = -M^{-1} (T + F*), M = J^T.

    Args:
      q: (3,) rad attitude; omega: (3,) rad/s and omegadot: (3,) rad/s^2 in {N}.
      wrench: optional extra (force, torque) on the platform, see ``generalized_active_force``.
    Returns: (3,) N, positive extends the leg; gravity included; the external load is the one in
      ``p`` (zero by default) plus ``wrench``.
    """
    b = body_jacobians(q, p)
    rhs = generalized_active_force(q, p, wrench, b) + generalized_inertia_force(q, omega, omegadot,
                                                                                p, b)
    return -solve3(b.leg_jacobian.T, rhs)


def forward_dynamics(q, omega, actuator_forces, p: Params, wrench=None):
    """Angular acceleration omegadot (3,) rad/s^2 from actuator forces Q (3,) N (Eq. 8 solved):
    H omegadot = J^T Q + T - c."""
    b = body_jacobians(q, p)
    rhs = (vecmat(actuator_forces, b.leg_jacobian) + generalized_active_force(q, p, wrench, b)
           - bias_forces(q, omega, p, b))
    return solve3(mass_matrix(q, p, b), rhs)


def kinetic_energy(q, omega, p: Params):
    """Kinetic energy of all seven bodies, J: (1/2) omega^T H(q) omega."""
    return 0.5 * jnp.sum(omega * matvec(mass_matrix(q, p), omega))


def potential_energy(q, p: Params):
    """Gravitational potential of all seven bodies relative to z = 0, J (no external load)."""
    g = leg_geometry(q, p)
    rot = rotation_matrix(q)
    z_platform = p.joint_height + matvec(rot, p.platform_com)[2]
    # the lower joints B_i lie in the plane z = 0
    z_barrel = p.barrel_com_offset * g.direction[:, 2]
    z_rod = (g.length - p.rod_com_offset) * g.direction[:, 2]
    return p.gravity * (p.platform_mass * z_platform + p.barrel_mass * jnp.sum(z_barrel)
                        + p.rod_mass * jnp.sum(z_rod))
