"""Fixed-step integrators for the plant between control samples.

The plant is integrated with a fixed step inside ``jax.lax.scan``, so one compiled program serves
every rollout of a given shape and reverse-mode gradients pass through it. The choice of scheme
and step is measured in ``docs/model.md`` (section "Integrator").

Compile time. The plant right-hand side is about a thousand scalar operations; the classical RK4
step written out inlines it four times, and XLA's compile time grows with the program size. With
``stage_loop=True`` (the default of :func:`integrate_fixed`) the four stages run as a
``fori_loop`` over one copy of the right-hand side, with the stage coefficients read from a table.
The arithmetic is the same, in the same order (stage states s + (c_i h) k_{i-1}, the weighted sum
k1 + 2 k2 + 2 k3 + k4 accumulated left to right, then s + (h/6) sum), so the result is identical
to :func:`rk4_step`; see docs/performance.md for the compile-time and run-time effect.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["rk4_step", "rk4_step_looped", "integrate_fixed"]


def _axpy(state, rate, h):
    return jax.tree.map(lambda s, r: s + h * r, state, rate)


def rk4_step(rhs, state, h):
    """One classical Runge-Kutta step of ``state' = rhs(state)`` for any pytree state; h in s."""
    k1 = rhs(state)
    k2 = rhs(_axpy(state, k1, 0.5 * h))
    k3 = rhs(_axpy(state, k2, 0.5 * h))
    k4 = rhs(_axpy(state, k3, h))
    return jax.tree.map(lambda s, a, b, c, d: s + (h / 6.0) * (a + 2.0 * b + 2.0 * c + d),
                        state, k1, k2, k3, k4)


def rk4_step_looped(rhs, state, h):
    """:func:`rk4_step` with the four stages in a ``fori_loop`` over one copy of ``rhs`` (same
    arithmetic in the same order; the program holds the right-hand side once instead of four
    times)."""
    leaves = jax.tree.leaves(state)
    dtype = jnp.result_type(*leaves) if leaves else jnp.float32
    # stage i evaluates rhs at state + (c_i h) k_{i-1} and adds w_i k_i to the sum
    shift = jnp.asarray([0.0, 0.5, 0.5, 1.0], dtype) * h
    weight = jnp.asarray([1.0, 2.0, 2.0, 1.0], dtype)
    zero = jax.tree.map(jnp.zeros_like, state)

    def stage(i, carry):
        k_prev, total = carry
        k = rhs(_axpy(state, k_prev, shift[i]))
        # stage 0: total = 0 + 1 * k1 = k1 exactly, as in a + 2 b + 2 c + d
        total = jax.tree.map(lambda t, kk: jnp.where(i == 0, kk, t + weight[i] * kk), total, k)
        return k, total

    _, total = jax.lax.fori_loop(0, 4, stage, (zero, zero))
    return jax.tree.map(lambda s, t: s + (h / 6.0) * t, state, total)


def integrate_fixed(rhs, state, interval, substeps: int, unroll: int = 1,
                    stage_loop: bool = True):
    """Integrate ``state' = rhs(state)`` over ``interval`` seconds with ``substeps`` RK4 steps.

    ``unroll``: unroll factor of the loop over the substeps; ``stage_loop``: run the four RK4
    stages as a loop over one copy of ``rhs`` (:func:`rk4_step_looped`, smaller program, faster
    compile) instead of inlining four copies (:func:`rk4_step`)."""
    h = interval / substeps
    step = rk4_step_looped if stage_loop else rk4_step
    if substeps == 1:
        return step(rhs, state, h)
    return jax.lax.fori_loop(0, substeps, lambda _, s: step(rhs, s, h), state, unroll=unroll)
