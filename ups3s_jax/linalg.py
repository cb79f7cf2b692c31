"""Closed-form 3x3 linear algebra.

On CPU, ``jnp.linalg.solve`` lowers to a LAPACK call and ``@`` / ``einsum`` to a dot call, which
XLA cannot fuse with the surrounding arithmetic; each costs about a microsecond of dispatch inside
the integrator's inner loop, more than the arithmetic of a 3x3 product. Written as broadcast
multiply-reduce (and 3x3 solves by the adjugate, Cramer's rule) they fuse into a few loops. The matrices solved here (H, J, W, J W) are well conditioned in
the workspace (SPEC 1), where Cramer's rule is as accurate as LU.
"""

from __future__ import annotations

import jax.numpy as jnp

__all__ = ["det3", "inv3", "solve3", "matmul", "matvec", "vecmat", "small_sum", "dot3"]


def small_sum(x, axis):
    """Sum over short axes (length 3 here). One place to change how the hot loop reduces: unrolled
    adds of slices were measured slower on XLA:CPU than ``jnp.sum`` (more, smaller fusions)."""
    return jnp.sum(x, axis=axis)


def dot3(a, b):
    """Dot product over the last axis (length 3), fused."""
    return small_sum(a * b, -1)


def _cofactors(a):
    """Cofactor matrix of a (..., 3, 3)."""
    c00 = a[..., 1, 1] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 1]
    c01 = a[..., 1, 2] * a[..., 2, 0] - a[..., 1, 0] * a[..., 2, 2]
    c02 = a[..., 1, 0] * a[..., 2, 1] - a[..., 1, 1] * a[..., 2, 0]
    c10 = a[..., 0, 2] * a[..., 2, 1] - a[..., 0, 1] * a[..., 2, 2]
    c11 = a[..., 0, 0] * a[..., 2, 2] - a[..., 0, 2] * a[..., 2, 0]
    c12 = a[..., 0, 1] * a[..., 2, 0] - a[..., 0, 0] * a[..., 2, 1]
    c20 = a[..., 0, 1] * a[..., 1, 2] - a[..., 0, 2] * a[..., 1, 1]
    c21 = a[..., 0, 2] * a[..., 1, 0] - a[..., 0, 0] * a[..., 1, 2]
    c22 = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
    return jnp.stack([jnp.stack([c00, c01, c02], -1), jnp.stack([c10, c11, c12], -1),
                      jnp.stack([c20, c21, c22], -1)], -2)


def det3(a):
    """Determinant of a (..., 3, 3)."""
    return dot3(a[..., 0, :], _cofactors(a)[..., 0, :])


def inv3(a):
    """Inverse of a (..., 3, 3) by the adjugate."""
    cof = _cofactors(a)
    det = dot3(a[..., 0, :], cof[..., 0, :])
    return jnp.swapaxes(cof, -1, -2) / det[..., None, None]


def solve3(a, b):
    """x with a x = b for a (3, 3), b (3,)."""
    return matvec(inv3(a), b)


def matmul(a, b):
    """a @ b for small (..., m, k) x (..., k, n) as a fused multiply-reduce (no dot call)."""
    return small_sum(a[..., :, :, None] * b[..., None, :, :], -2)


def matvec(a, v):
    """a @ v for small (..., m, k) x (..., k) as a fused multiply-reduce."""
    return small_sum(a * v[..., None, :], -1)


def vecmat(v, a):
    """v @ a = a^T v for (..., k) x (..., k, n)."""
    return small_sum(v[..., :, None] * a, -2)
