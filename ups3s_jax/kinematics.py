"""Kinematics of the 3UPS/S mechanism (docs/model.md section 2; paper Eq. 1-7).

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

from .linalg import (as_vec, broadcast_last, materialize, mmatmul, msolve, solve3, stack_mat,
                     stack_vec, unstack_last, vcross, vnorm, vscale)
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
    "rotation_components",
    "angular_velocity_components",
    "attitude_rate_components",
    "LegComponents",
    "leg_geometry_components",
    "leg_jacobian_components",
    "leg_sum",
]


# ---------------------------------------------------------------------------------------------
# component forms (see ``linalg``): q and every vector a tuple of three arrays (components).
# Per-leg quantities carry the three legs on their last axis: a per-leg vector is a tuple of three
# (..., 3 legs) arrays, a per-leg scalar one (..., 3 legs) array. Shapes: () / (3,) for one
# attitude, (B,) / (B, 3) under ``vmap``. The public functions below stack them at their boundary.


def leg_sum(x):
    """Sum over the leg axis (last, length 3), written as adds of its entries (fused, no reduce;
    the entries taken by ``linalg.unstack_last``, whose reverse mode is one concatenate)."""
    a, b, c = unstack_last(x)
    return a + b + c


def _leg_constants(p: Params):
    """Joint positions as per-leg vectors: (B, a), each a tuple of three (3 legs,) arrays."""
    lower = lower_joints(p)
    upper = upper_joints_platform(p)
    return (tuple(lower[..., :, k] for k in range(3)), tuple(upper[..., :, k] for k in range(3)))


def _trig(q):
    """(cos q1, sin q1, cos q2, sin q2, cos q3, sin q3), each evaluated once per call site.

    XLA's fusion pass counts sin and cos of reals as cheap and re-computes them inside every fusion
    that uses them (about 13 copies of each in the plant right-hand side), but on CPU an f64
    sin/cos is a scalar libm call (~20 ns per element, not vectorised). Dividing by a runtime 1.0
    (an exact identity) routes them through a division, which XLA counts as expensive and does
    not duplicate, so they are computed once and read from memory (see ``linalg.materialize``).
    """
    return materialize((jnp.cos(q[0]), jnp.sin(q[0]), jnp.cos(q[1]), jnp.sin(q[1]),
                        jnp.cos(q[2]), jnp.sin(q[2])), q[0] + q[1] + q[2])


def rotation_components(q):
    """R(q) = Ry(q2) Rx(q1) Rz(q3) as a tuple of rows, q a tuple (q1, q2, q3); products written
    out (R = [[c2 c3 + s2 s1 s3, s2 s1 c3 - c2 s3, s2 c1], [c1 s3, c1 c3, -s1],
    [c2 s1 s3 - s2 c3, s2 s3 + c2 s1 c3, c2 c1]])."""
    c1, s1, c2, s2, c3, s3 = _trig(q)
    s2s1, c2s1 = s2 * s1, c2 * s1
    return ((c2 * c3 + s2s1 * s3, s2s1 * c3 - c2 * s3, s2 * c1),
            (c1 * s3, c1 * c3, -s1),
            (c2s1 * s3 - s2 * c3, s2 * s3 + c2s1 * c3, c2 * c1))


def angular_velocity_components(q):
    """W(q) as a tuple of rows (columns Ry(q2) e1, e2, Ry(q2) Rx(q1) e3)."""
    c1, s1, c2, s2, _, _ = _trig(q)
    z, o = jnp.zeros_like(c1), jnp.ones_like(c1)
    return ((c2, z, s2 * c1), (z, o, -s1), (-s2, z, c2 * c1))


def attitude_rate_components(q, omega):
    """qdot = W(q)^{-1} omega on components, in closed form: det W = cos(q1), and
    qdot1 = c2 w1 - s2 w3, qdot3 = (s2 w1 + c2 w3) / c1, qdot2 = w2 + s1 qdot3."""
    c1, s1, c2, s2, _, _ = _trig(q)
    w1, w2, w3 = omega
    qd3 = (s2 * w1 + c2 * w3) / c1
    return (c2 * w1 - s2 * w3, w2 + s1 * qd3, qd3)


class LegComponents(NamedTuple):
    """:class:`LegGeometry` on components: per-leg vectors (tuples of three (..., 3 legs)
    arrays) and per-leg scalars ((..., 3 legs) arrays); plus the rotation R (tuple of rows) it
    was computed with (None when unknown)."""

    rotation: tuple
    upper_arm: tuple
    leg_vector: tuple
    length: jax.Array
    direction: tuple


def leg_geometry_components(q, p: Params) -> LegComponents:
    """Leg geometry at q = (q1, q2, q3) (components); see :func:`leg_geometry`."""
    rot = rotation_components(q)
    lower, upper = _leg_constants(p)
    # per-sample R entries against per-leg joint vectors: one (..., 3 legs) array per component
    # (broadcast_last: reverse mode sums the legs by adds, not by a reduce kernel)
    arm = tuple(broadcast_last(r[0]) * upper[0] + broadcast_last(r[1]) * upper[1]
                + broadcast_last(r[2]) * upper[2] for r in rot)
    h = jnp.asarray(p.joint_height)[..., None]
    d = (arm[0] - lower[0], arm[1] - lower[1], (h + arm[2]) - lower[2])
    length = vnorm(d)
    inv_length = 1.0 / length
    return LegComponents(rot, arm, d, length, vscale(inv_length, d))


def leg_jacobian_components(g: LegComponents):
    """Rows of J as a per-leg vector: J_i = R a_i x s_i."""
    return vcross(g.upper_arm, g.direction)


def _stack_legs(vector):
    """Per-leg vector (three (..., 3 legs) arrays) -> (..., 3 legs, 3) array."""
    return jnp.stack(jnp.broadcast_arrays(*vector), -1)


def _stack_scalars(values):
    """Per-leg scalar -> (..., 3) array (already one)."""
    return values


# ---------------------------------------------------------------------------------------------
# public array forms


def rotation_matrix(q):
    """R(q) = Ry(q2) Rx(q1) Rz(q3), (3,) rad -> (3, 3); maps {A} components to {N} (Eq. 3
    transposed: the paper prints R^T in a row-vector convention)."""
    return stack_mat(rotation_components(as_vec(q)))


def angular_velocity_map(q):
    """W(q), (3,) rad -> (3, 3): omega = W(q) qdot, omega in {N} (Eq. 7).

    Columns: Ry(q2) e1, e2, Ry(q2) Rx(q1) e3. Singular only at |roll| = pi/2.
    """
    return stack_mat(angular_velocity_components(as_vec(q)))


def attitude_rate(q, omega):
    """qdot = W(q)^{-1} omega, (3,), (3,) -> (3,) rad/s."""
    return stack_vec(attitude_rate_components(as_vec(q), as_vec(omega)))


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
    """Upper arms R a_i, leg vectors, lengths and unit vectors at q (Eq. 5-6)."""
    g = leg_geometry_components(as_vec(q), p)
    return LegGeometry(_stack_legs(g.upper_arm), _stack_legs(g.leg_vector), g.length,
                       _stack_legs(g.direction))


def leg_lengths(q, p: Params):
    """Inverse kinematics l(q): (3,) rad -> (3,) m (Eq. 5)."""
    return leg_geometry_components(as_vec(q), p).length


def leg_jacobian(q, p: Params):
    """J(q), (3,) rad -> (3, 3) m: ldot = J omega, row i = (R a_i x s_i)^T (model.md 2).

    The mapping matrix of Kane's equation (Eq. 8, A4) is M = J^T.
    """
    return _stack_legs(leg_jacobian_components(leg_geometry_components(as_vec(q), p)))


def home_leg_lengths(p: Params):
    """Leg lengths at q_home, (3,) m (1.179546 m each with the defaults)."""
    return leg_lengths(home_attitude(p), p)


def min_leg_length(p: Params):
    """L_min = l_home - S/2 per leg, (3,) m (home is mid-stroke, model.md 0): x1_i = l_i - L_min,i.

    The three values are equal for the symmetric defaults (120 degree legs); a swept geometry may
    make them differ, and each leg then has its own mid-stroke home."""
    return home_leg_lengths(p) - jnp.asarray(p.stroke)[..., None] / 2


def actuator_displacement(q, p: Params):
    """x1 = l(q) - L_min, (3,) rad -> (3,) m; the stroke is [0, S]."""
    return leg_lengths(q, p) - min_leg_length(p)


def forward_kinematics(lengths, p: Params, q_guess=None, iterations: int = 8,
                       with_residual: bool = False):
    """Forward kinematics: leg lengths (3,) m -> attitude q (3,) rad, the solution near the guess.

    Newton's method on l(q) = lengths with the analytic Jacobian dl/dq = J(q) W(q), a fixed number
    of iterations (so it jits), from ``q_guess`` (default: home). Newton converges quadratically:
    from home, 6 iterations reach 1e-12 rad over |roll|, |pitch| <= 0.2 rad; 8 is the default.
    The derivative is taken by the implicit function theorem (``jax.lax.custom_root``), dq/dl =
    (J W)^{-1}, not by differentiating through the iterations.

    Non-convergence (leg lengths no attitude near the guess reaches, e.g. all three 1.0 m when
    home is 1.18 m): with ``with_residual=True`` it returns ``(q, residual)``, residual =
    l(q) - lengths (3,) m after the iterations (jit / vmap friendly; the gradient of q is the
    same implicit one, valid only where the residual is ~0). Called on concrete arrays (outside
    jit / vmap / grad) without it, a residual above ``max(1e-9 m, 1000 eps |l|)`` raises
    ``ValueError`` naming the lengths and the residual, instead of returning a meaningless q.
    Traced calls (the controllers' inner loop) are not checked: ask for the residual there.
    """
    lengths = jnp.asarray(lengths)
    q0 = home_attitude(p).astype(lengths.dtype) if q_guess is None else jnp.asarray(q_guess)

    def residual(q):
        return leg_lengths(q, p) - lengths

    def newton_step(_, q):
        # one geometry evaluation per step: residual l(q) - lengths and dl/dq = J W
        qc = as_vec(q)
        g = leg_geometry_components(qc, p)
        jac = leg_jacobian_components(g)
        jw = mmatmul(tuple(tuple(j[..., i] for j in jac) for i in range(3)),
                     angular_velocity_components(qc))
        r = g.length - lengths
        return q - stack_vec(msolve(jw, as_vec(r)))

    def solve(f, q_init):
        del f  # the residual is evaluated by newton_step, sharing the leg geometry with J W
        # unrolled (a static, small count): a nested while loop per control tick would cost
        # XLA:CPU a loop dispatch each tick and keep the steps from fusing with their neighbours
        q = q_init
        for i in range(iterations):
            q = newton_step(i, q)
        return q

    def tangent_solve(g, y):
        # g is the linearisation of the residual at the solution: a (3,)->(3,) linear map.
        return solve3(jax.jacfwd(g)(y), y)

    q = jax.lax.custom_root(residual, q0, solve, tangent_solve)
    if with_residual:
        return q, residual(jax.lax.stop_gradient(q))
    if not isinstance(q, jax.core.Tracer):
        _check_converged(np.asarray(residual(q)), np.asarray(lengths), np.asarray(q), iterations)
    return q


def _check_converged(res, lengths, q, iterations):
    """ValueError when the concrete Newton residual shows no solution was found."""
    eps = np.finfo(res.dtype).eps if np.issubdtype(res.dtype, np.floating) else 2.2e-16
    tol = max(1e-9, 1000 * eps * float(np.max(np.abs(lengths), initial=1.0)))
    worst = float(np.max(np.abs(res))) if res.size else 0.0
    if not np.isfinite(worst) or worst > tol:
        raise ValueError(
            f"forward_kinematics did not converge: leg lengths {np.array2string(lengths, precision=6)} m "
            f"are not reached by any attitude near the guess (after {iterations} Newton "
            f"iterations |l(q) - lengths| = {worst:.3g} m > {tol:.1g} m; q = "
            f"{np.array2string(q, precision=4)} rad is meaningless). Check the lengths (the home "
            "leg length is home_leg_lengths(p)), or pass with_residual=True to get the residual "
            "instead of this error")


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
