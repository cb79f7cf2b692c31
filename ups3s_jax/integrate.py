"""Fixed-step integrators for the plant between control samples.

The plant is integrated with a fixed step inside ``jax.lax.scan``, so one compiled program serves
every rollout of a given shape and reverse-mode gradients pass through it. The choice of scheme
and step is measured in ``docs/model.md`` (section "Integrator").
"""

from __future__ import annotations

import jax

__all__ = ["rk4_step", "integrate_fixed"]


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


def integrate_fixed(rhs, state, interval, substeps: int, unroll: int = 1):
    """Integrate ``state' = rhs(state)`` over ``interval`` seconds with ``substeps`` RK4 steps."""
    h = interval / substeps
    if substeps == 1:
        return rk4_step(rhs, state, h)
    return jax.lax.fori_loop(0, substeps, lambda _, s: rk4_step(rhs, s, h), state, unroll=unroll)
