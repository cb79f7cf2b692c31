"""Kinematics of the 3UPS/S mechanism (SPEC section 1; paper Eq. 1-7).

Conventions: q = (roll q1 about n1, pitch q2 about n2, yaw q3 about n3), R(q) = Ry(q2) Rx(q1) Rz(q3)
maps {A} components to {N}; omega is the platform angular velocity in {N}, omega = W(q) qdot.
Leg i runs from the lower joint B_i (base) to the upper joint A_i = P + R a_i, P = (0, 0, h).
All functions are pure, accept float32 or float64, and batch under ``jax.vmap``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .linalg import dot3, matmul, matvec, solve3
from .params import Params, home_attitude, lower_joints, upper_joints_platform

__all__ = [
    "rotation_matrix",
    "angular_velocity_map",
    "attitude_rate",
    "LegGeometry",
    "leg_geometry",
    "leg_lengths",
    "leg_jacobian",
    "home_leg_lengths",
    "min_leg_length",
    "actuator_displacement",
    "forward_kinematics",
    "stroke_excess",
    "check_stroke",
]


def _rx(a):
    c, s, o, z = jnp.cos(a), jnp.sin(a), jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([jnp.stack([o, z, z]), jnp.stack([z, c, -s]), jnp.stack([z, s, c])])


def _ry(a):
    c, s, o, z = jnp.cos(a), jnp.sin(a), jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([jnp.stack([c, z, s]), jnp.stack([z, o, z]), jnp.stack([-s, z, c])])


def _rz(a):
    c, s, o, z = jnp.cos(a), jnp.sin(a), jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([jnp.stack([c, -s, z]), jnp.stack([s, c, z]), jnp.stack([z, z, o])])


def rotation_matrix(q):
    """R(q) = Ry(q2) Rx(q1) Rz(q3), (3,) rad -> (3, 3); maps {A} components to {N} (SPEC 1, Eq. 3
    transposed: the paper prints R^T in a row-vector convention)."""
    q = jnp.asarray(q)
    return matmul(matmul(_ry(q[1]), _rx(q[0])), _rz(q[2]))


def angular_velocity_map(q):
    """W(q), (3,) rad -> (3, 3): omega = W(q) qdot, omega in {N} (SPEC 1, Eq. 7).

    Columns: Ry(q2) e1, e2, Ry(q2) Rx(q1) e3. Singular only at |roll| = pi/2.
    """
    q = jnp.asarray(q)
    c1, s1, c2, s2 = jnp.cos(q[0]), jnp.sin(q[0]), jnp.cos(q[1]), jnp.sin(q[1])
    z, o = jnp.zeros_like(c1), jnp.ones_like(c1)
    col1 = jnp.stack([c2, z, -s2])
    col2 = jnp.stack([z, o, z])
    col3 = jnp.stack([s2 * c1, -s1, c2 * c1])
    return jnp.stack([col1, col2, col3], axis=1)


def attitude_rate(q, omega):
    """qdot = W(q)^{-1} omega, (3,), (3,) -> (3,) rad/s."""
    return solve3(angular_velocity_map(q), omega)


class LegGeometry(NamedTuple):
    """Per-leg geometry at attitude q; leading axis = leg (3).

    upper_arm: (3, 3) m, R a_i (from P to A_i) in {N}
    leg_vector: (3, 3) m, d_i = A_i - B_i
    length: (3,) m, l_i = |d_i|
    direction: (3, 3), unit vectors s_i = d_i / l_i
    """

    upper_arm: jax.Array
    leg_vector: jax.Array
    length: jax.Array
    direction: jax.Array


def leg_geometry(q, p: Params) -> LegGeometry:
    """Upper arms R a_i, leg vectors, lengths and unit vectors at q (SPEC 1, Eq. 5-6)."""
    rot = rotation_matrix(q)
    upper_arm = matvec(rot, upper_joints_platform(p))
    centre = jnp.stack([jnp.zeros_like(p.joint_height), jnp.zeros_like(p.joint_height),
                        p.joint_height])
    leg_vector = centre + upper_arm - lower_joints(p)
    length = jnp.sqrt(dot3(leg_vector, leg_vector))
    return LegGeometry(upper_arm, leg_vector, length, leg_vector / length[:, None])


def leg_lengths(q, p: Params):
    """Inverse kinematics l(q): (3,) rad -> (3,) m (Eq. 5)."""
    return leg_geometry(q, p).length


def leg_jacobian(q, p: Params):
    """J(q), (3,) rad -> (3, 3) m: ldot = J omega, row i = (R a_i x s_i)^T (SPEC 1).

    The mapping matrix of Kane's equation (Eq. 8, A4) is M = J^T.
    """
    g = leg_geometry(q, p)
    return jnp.cross(g.upper_arm, g.direction)


def home_leg_lengths(p: Params):
    """Leg lengths at q_home, (3,) m (1.179546 m each with the defaults)."""
    return leg_lengths(home_attitude(p), p)


def min_leg_length(p: Params):
    """L_min = l_home - S/2, scalar m (home is mid-stroke, SPEC 3). Uses leg 1 at home; the three
    home lengths are equal by the 120 degree symmetry of the defaults."""
    return home_leg_lengths(p)[0] - p.stroke / 2


def actuator_displacement(q, p: Params):
    """x1 = l(q) - L_min, (3,) rad -> (3,) m; the stroke is [0, S]."""
    return leg_lengths(q, p) - min_leg_length(p)


def forward_kinematics(lengths, p: Params, q_guess=None, iterations: int = 8):
    """Forward kinematics: leg lengths (3,) m -> attitude q (3,) rad, the solution near the guess.

    Newton's method on l(q) = lengths with the analytic Jacobian dl/dq = J(q) W(q), a fixed number
    of iterations (so it jits), from ``q_guess`` (default: home). Newton converges quadratically:
    from home, 6 iterations reach 1e-12 rad over |roll|, |pitch| <= 0.2 rad; 8 is the default.
    The derivative is taken by the implicit function theorem (``jax.lax.custom_root``), dq/dl =
    (J W)^{-1}, not by differentiating through the iterations.
    """
    lengths = jnp.asarray(lengths)
    q0 = home_attitude(p).astype(lengths.dtype) if q_guess is None else jnp.asarray(q_guess)

    def residual(q):
        return leg_lengths(q, p) - lengths

    def jac(q):
        return matmul(leg_jacobian(q, p), angular_velocity_map(q))

    def solve(f, q_init):
        def body(_, q):
            return q - solve3(jac(q), f(q))
        return jax.lax.fori_loop(0, iterations, body, q_init)

    def tangent_solve(g, y):
        # g is the linearisation of the residual at the solution: a (3,)->(3,) linear map.
        return solve3(jax.jacfwd(g)(y), y)

    return jax.lax.custom_root(residual, q0, solve, tangent_solve)


def stroke_excess(displacement, p: Params):
    """How far each actuator is outside [0, S]: (..., 3) m -> (..., 3) m.

    Negative below 0 (leg too short), positive above S (too long), 0 inside the stroke.
    """
    x1 = jnp.asarray(displacement)
    return jnp.where(x1 < 0, x1, jnp.where(x1 > p.stroke, x1 - p.stroke, 0.0))


def check_stroke(displacements, times, p: Params, what: str = "reference"):
    """Raise ``ValueError`` if any actuator leaves [0, S] along a trajectory (concrete values).

    Args:
      displacements: (N, 3) m, x1 of each leg at each time.
      times: (N,) s.
      what: name of the trajectory in the message.
    Returns: None when every leg stays in its stroke.
    """
    excess = np.asarray(stroke_excess(displacements, p))
    bad = np.argwhere(excess != 0)
    if bad.size:
        k, leg = bad[0]
        e = float(excess[k, leg])
        side = "below 0" if e < 0 else f"above the stroke S = {float(p.stroke):g} m"
        raise ValueError(
            f"{what} takes leg {leg + 1} out of its stroke at t = {float(times[k]):.4f} s: "
            f"x1 = {float(np.asarray(displacements)[k, leg]):.6f} m is {abs(e):.6f} m {side} "
            f"(allowed range [0, {float(p.stroke):g}] m; {int((excess != 0).any(-1).sum())} "
            f"samples out of {len(excess)} violate it)")
