"""Closed-form 3-vector and 3x3 linear algebra, on *components*.

Why components. The mechanism works on tiny arrays ((3,), (3, 3), (3 legs, 3, 3)). On XLA:CPU
such arrays compile to many small loops (every reduction ends a fusion; a ``dot`` or LAPACK call
costs about a microsecond of dispatch), and under ``jax.vmap`` the batch axis is the outermost,
so the length-3 axes are innermost and SIMD is wasted. Here a vector is a tuple of three arrays
(its components) and a 3x3 matrix a tuple of three rows, so every operation is elementwise on
arrays of the caller's shape: () for one state, (B,) under ``vmap`` (the batch is then the only,
innermost axis, and XLA fuses long chains of arithmetic into few loops). The public kinematic and
dynamic functions stack the components into ordinary arrays at their boundary; the plant and the
rollout keep them as components inside the integrator.

Naming: ``v*`` act on vector tuples, ``m*`` on matrix tuples; ``as_vec`` / ``as_mat`` split an
array (..., 3) / (..., 3, 3) into components and ``stack_vec`` / ``stack_mat`` stack them back.

The array helpers at the end (``det3``, ``inv3``, ``solve3``, ``matmul``, ``matvec``, ``vecmat``,
``dot3``) are the same operations on arrays (..., 3) / (..., 3, 3), written through the component
forms. 3x3 systems are solved by the adjugate (Cramer's rule): the matrices solved here (H, J, W,
J W) are well conditioned in the workspace (model.md 2), where it is as accurate as LU.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = [
    # components
    "as_vec", "stack_vec", "as_mat", "stack_mat", "materialize", "unstack_last", "broadcast_last",
    "vadd", "vsub", "vscale", "vneg", "vdot", "vcross", "vnorm",
    "mtranspose", "mmatvec", "mvecmat", "mmatmul", "mscale", "madd", "mskew", "mouter",
    "mgram", "mdet", "minv", "msolve",
    # arrays
    "det3", "inv3", "solve3", "matmul", "matvec", "vecmat", "small_sum", "dot3",
]


# ---------------------------------------------------------------------------------------------
# conversion

def as_vec(a):
    """(..., 3) array -> tuple of three (...) arrays."""
    a = jnp.asarray(a)
    return (a[..., 0], a[..., 1], a[..., 2])


def stack_vec(v):
    """Tuple of three arrays -> (..., 3) array."""
    return jnp.stack(jnp.broadcast_arrays(*v), -1)


def as_mat(a):
    """(..., 3, 3) array -> tuple of three row tuples."""
    a = jnp.asarray(a)
    return tuple((a[..., i, 0], a[..., i, 1], a[..., i, 2]) for i in range(3))


def stack_mat(m):
    """Tuple of three row tuples -> (..., 3, 3) array."""
    return jnp.stack([stack_vec(r) for r in m], -2)


def unstack_last(x):
    """The entries of ``x`` along its last axis, as a tuple of arrays (``x[..., i]`` each).

    Written with ``lax.split`` rather than indexing: the values are the same, but reverse mode
    transposes a split into one ``concatenate`` of the cotangents, where it transposes each
    ``x[..., i]`` into a ``pad`` of the full array; XLA:CPU keeps each of those pads as a kernel
    of its own (87 of the 269 kernels of the plant right-hand side's VJP at B = 1,
    docs/performance.md)."""
    x = jnp.asarray(x)
    n = x.shape[-1]
    return tuple(jnp.reshape(v, v.shape[:-1])
                 for v in jax.lax.split(x, [1] * n, axis=x.ndim - 1))


def broadcast_last(x, n: int = 3):
    """``x`` (...) repeated along a new last axis of length ``n``: (..., n).

    Equal to broadcasting ``x[..., None]`` against an (..., n) array, but as a ``concatenate``,
    whose reverse mode is slices and adds (fused into the consumers) instead of a ``reduce``
    (a kernel of its own on XLA:CPU)."""
    x = jnp.asarray(x)[..., None]
    return jnp.concatenate([x] * n, axis=-1)


def materialize(values, ref):
    """``values`` unchanged (an exact identity for finite ``ref``), but evaluated once.

    XLA's fusion pass re-computes "cheap" producers (sin, cos, multiplies, ...) inside every
    consumer fusion instead of storing them; for a value used by many fusions that multiplies its
    cost (and the program size). The values are stacked into one array and divided by
    ``1 + (ref - ref)``, a runtime 1.0 that XLA cannot fold (floating-point x - x is not
    simplified: it is NaN for inf); a division counts as expensive, so the result is stored once
    (one kernel: XLA:CPU has no multi-output fusion) and the consumers read slices of it.
    Division by exactly 1.0 is exact; the derivative passes unchanged (the divisor is under
    ``stop_gradient``: its derivative is 0, and autodiff then spends nothing on it).

    Shapes: leading axes are batch axes shared with ``ref``; values with fewer axes are aligned
    at the front (a per-sample scalar of shape S packs with per-leg values of shape S + (3,)).
    Returns a tuple of arrays of the common (broadcast) shape.
    """
    # the runtime 1.0 is a constant to autodiff (its derivative is 0 anyway): without the
    # stop_gradient reverse mode still computes the cotangents of ``ref`` and of the divisor
    # (a reduce over the packed values and its own kernels per call)
    one = jax.lax.stop_gradient(1.0 + (ref - ref))
    vals = [jnp.asarray(v) for v in values]
    nd = max([v.ndim for v in vals] + [one.ndim])

    def pad(x):
        return jnp.reshape(x, x.shape + (1,) * (nd - x.ndim))

    one = pad(one)
    vals = jnp.broadcast_arrays(one, *(pad(v) for v in vals))[1:]
    if len(vals) == 1:
        return (vals[0] / one,)
    # stacked on a new leading axis (each value a contiguous block) and unstacked by a split,
    # whose reverse mode is one concatenate, not one pad per value: the right-hand side's VJP at
    # B = 1 15 % faster than with the values on the last axis (docs/performance.md)
    packed = jnp.stack(vals, 0) / one[None]
    return tuple(jnp.reshape(v, v.shape[1:])
                 for v in jax.lax.split(packed, [1] * len(vals), axis=0))


# ---------------------------------------------------------------------------------------------
# vectors

def vadd(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def vsub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def vscale(s, a):
    """s a for a scalar (array) s."""
    return (s * a[0], s * a[1], s * a[2])


def vneg(a):
    return (-a[0], -a[1], -a[2])


def vdot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def vcross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def vnorm(a):
    return jnp.sqrt(vdot(a, a))


# ---------------------------------------------------------------------------------------------
# matrices (tuples of rows)

def mtranspose(m):
    return tuple((m[0][j], m[1][j], m[2][j]) for j in range(3))


def mmatvec(m, v):
    """m v."""
    return tuple(vdot(r, v) for r in m)


def mvecmat(v, m):
    """v^T m = m^T v."""
    return tuple(v[0] * m[0][j] + v[1] * m[1][j] + v[2] * m[2][j] for j in range(3))


def mmatmul(a, b):
    """a b."""
    return tuple(mvecmat(r, b) for r in a)


def mscale(s, m):
    return tuple(vscale(s, r) for r in m)


def madd(a, b):
    return tuple(vadd(r, q) for r, q in zip(a, b))


def mskew(v):
    """[v]x, so that mmatvec(mskew(v), w) = v x w."""
    x, y, z = v
    o = jnp.zeros_like(x)
    return ((o, -z, y), (z, o, -x), (-y, x, o))


def mouter(a, b):
    """a b^T."""
    return tuple(vscale(ai, b) for ai in a)


def mgram(m):
    """m^T m (symmetric: the upper triangle is computed, the lower one mirrors it exactly)."""
    g = {}
    for i in range(3):
        for j in range(i, 3):
            g[i, j] = m[0][i] * m[0][j] + m[1][i] * m[1][j] + m[2][i] * m[2][j]
    return tuple(tuple(g[min(i, j), max(i, j)] for j in range(3)) for i in range(3))


def _cofactor_rows(m):
    """Rows of the adjugate adj(m) = cofactor(m)^T, so that m adj(m) = det(m) I."""
    (a, b, c), (d, e, f), (g, h, i) = m
    return ((e * i - f * h, c * h - b * i, b * f - c * e),
            (f * g - d * i, a * i - c * g, c * d - a * f),
            (d * h - e * g, b * g - a * h, a * e - b * d))


def mdet(m):
    adj = _cofactor_rows(m)
    return m[0][0] * adj[0][0] + m[0][1] * adj[1][0] + m[0][2] * adj[2][0]


def minv(m):
    """m^{-1} by the adjugate."""
    adj = _cofactor_rows(m)
    det = m[0][0] * adj[0][0] + m[0][1] * adj[1][0] + m[0][2] * adj[2][0]
    return tuple(tuple(x / det for x in r) for r in adj)


def msolve(m, v):
    """x with m x = v (Cramer's rule: adj(m) v / det(m), one division per component)."""
    adj = _cofactor_rows(m)
    det = m[0][0] * adj[0][0] + m[0][1] * adj[1][0] + m[0][2] * adj[2][0]
    return tuple(vdot(r, v) / det for r in adj)


# ---------------------------------------------------------------------------------------------
# the same on arrays (..., 3) and (..., 3, 3)

def small_sum(x, axis):
    """Sum over short axes (length 3 here), ``jnp.sum``."""
    return jnp.sum(x, axis=axis)


def dot3(a, b):
    """Dot product over the last axis (length 3)."""
    return vdot(as_vec(a), as_vec(b))


def det3(a):
    """Determinant of a (..., 3, 3)."""
    return mdet(as_mat(a))


def inv3(a):
    """Inverse of a (..., 3, 3) by the adjugate."""
    return stack_mat(minv(as_mat(a)))


def solve3(a, b):
    """x with a x = b for a (..., 3, 3), b (..., 3)."""
    return stack_vec(msolve(as_mat(a), as_vec(b)))


def matmul(a, b):
    """a @ b for (..., 3, 3) x (..., 3, 3)."""
    return stack_mat(mmatmul(as_mat(a), as_mat(b)))


def matvec(a, v):
    """a @ v for (..., 3, 3) x (..., 3)."""
    return stack_vec(mmatvec(as_mat(a), as_vec(v)))


def vecmat(v, a):
    """v @ a = a^T v for (..., 3) x (..., 3, 3)."""
    return stack_vec(mvecmat(as_vec(v), as_mat(a)))
