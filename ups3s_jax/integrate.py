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

Solvers as values. The rollout's integrator is a frozen, hashable dataclass (a static part of
``RolloutConfig``, so equal solvers share a compiled program), diffrax-style:

  ``solver.init(rhs, state) -> solver_state``
  ``solver.step(rhs, state, solver_state, h) -> (state, solver_state, error)``
  ``solver.integrate(rhs, state, interval, substeps) -> (state, error)``

``error`` is a pytree like ``state`` holding the local error estimate of the step, or None for a
scheme without one. :class:`RK4` is the classical scheme (the values of :func:`integrate_fixed`,
no estimate); :class:`RK4Embedded` is the same RK4 (identical states, bit for bit) with the
third-order embedded estimate of the FSAL pair ``b_hat = (1/6, 1/3, 1/3, 0, 1/6)`` (the fifth
stage is the rate at the step's end, the next step's first stage): ``err = (h/6) (k4 - k5)``,
the local error of the third-order solution, an upper estimate of RK4's. It costs one extra
right-hand side per call of ``integrate`` (the rate at the end of the interval). The choice of
scheme is measured in docs/model.md section 6.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

__all__ = ["rk4_step", "rk4_step_looped", "integrate_fixed", "Solver", "RK4", "RK4Embedded",
           "SOLVERS", "batch_any"]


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


# ---------------------------------------------------------------------------------------------
# solvers as values


def _rk4_stages_from(rhs, state, k1, h, stage_loop: bool):
    """RK4 step from a given first stage k1 = rhs(state): returns (new state, k4). Same arithmetic
    as :func:`rk4_step` / :func:`rk4_step_looped` (the same stage states and left-to-right sum)."""
    if not stage_loop:
        k2 = rhs(_axpy(state, k1, 0.5 * h))
        k3 = rhs(_axpy(state, k2, 0.5 * h))
        k4 = rhs(_axpy(state, k3, h))
        new = jax.tree.map(lambda s, a, b, c, d: s + (h / 6.0) * (a + 2.0 * b + 2.0 * c + d),
                           state, k1, k2, k3, k4)
        return new, k4
    leaves = jax.tree.leaves(state)
    dtype = jnp.result_type(*leaves) if leaves else jnp.float32
    shift = jnp.asarray([0.5, 0.5, 1.0], dtype) * h
    weight = jnp.asarray([2.0, 2.0, 1.0], dtype)

    def stage(i, carry):
        k_prev, total = carry
        k = rhs(_axpy(state, k_prev, shift[i]))
        return k, jax.tree.map(lambda t, kk: t + weight[i] * kk, total, k)

    k4, total = jax.lax.fori_loop(0, 3, stage, (k1, k1))
    return jax.tree.map(lambda s, t: s + (h / 6.0) * t, state, total), k4


@dataclasses.dataclass(frozen=True)
class Solver:
    """A fixed-step scheme for ``state' = rhs(state)`` (abstract; see the module docstring).
    Subclasses are frozen dataclasses: hashable values, equal when their fields are equal.

    ``stage_loop`` (argument of ``step`` / ``integrate``): run the stages as a loop over one
    copy of ``rhs`` (smaller program, faster compile); ``unroll``: unroll factor of the loop
    over the substeps."""

    name = "abstract"
    has_error_estimate = False

    def init(self, rhs, state):
        return None

    def step(self, rhs, state, solver_state, h, stage_loop: bool = True):
        raise NotImplementedError

    def integrate(self, rhs, state, interval, substeps: int, unroll: int = 1,
                  stage_loop: bool = True):
        """``substeps`` steps of ``interval / substeps`` s: (state, error), error the pytree of
        the largest |local error estimate| per component over the substeps (None if the scheme
        has none)."""
        if substeps < 1:
            raise ValueError(f"substeps = {substeps} is not allowed: must be an integer >= 1")
        h = interval / substeps
        solver_state = self.init(rhs, state)
        state, solver_state, err = self.step(rhs, state, solver_state, h, stage_loop)
        if substeps == 1:
            return state, err

        def body(_, carry):
            s, ss, e = carry
            s, ss, e_new = self.step(rhs, s, ss, h, stage_loop)
            if e is not None:
                e_new = jax.tree.map(jnp.maximum, e, e_new)
            return s, ss, e_new

        state, _, err = jax.lax.fori_loop(0, substeps - 1, body, (state, solver_state, err),
                                          unroll=unroll)
        return state, err

    def integrate_checked(self, rhs, state, interval, substeps: int, error_norm,
                          refine_substeps: int = 0, tolerance=jnp.inf, unroll: int = 1,
                          stage_loop: bool = True):
        """One control period with the accuracy check: (state, error, refined). ``error`` is
        ``error_norm`` (a function of an error pytree -> scalar, (B,) under vmap) of the largest
        local error estimate, NaN for a scheme without one; where it exceeds ``tolerance`` and
        ``refine_substeps`` > ``substeps`` the period is integrated again with
        ``refine_substeps`` steps (``refined`` True; ``error`` is then the fine pass's). Under
        vmap the batch runs the fine pass where any sample needs it (:func:`batch_any`)."""
        new, err = self.integrate(rhs, state, interval, substeps, unroll, stage_loop)
        if err is None:
            e = jnp.full(jnp.shape(error_norm(jax.tree.map(jnp.zeros_like, state))), jnp.nan)
            return new, e, jnp.zeros(jnp.shape(e), bool)
        e = error_norm(err)
        if refine_substeps <= substeps:
            return new, e, jnp.zeros(jnp.shape(e), bool)
        over = e > tolerance
        fine, e_fine = jax.lax.cond(
            batch_any(over),
            lambda: tuple(map(lambda x: x, _norm_pair(self.integrate(
                rhs, state, interval, refine_substeps, unroll, stage_loop), error_norm))),
            lambda: (new, e))
        return (jax.tree.map(lambda a, b: jnp.where(over, a, b), fine, new),
                jnp.where(over, e_fine, e), over)


@dataclasses.dataclass(frozen=True)
class RK4(Solver):
    """Classical RK4 (the rollout's scheme before the error estimate; states identical to
    :func:`integrate_fixed`); no error estimate (``error`` is None)."""

    name = "rk4"

    def step(self, rhs, state, solver_state, h, stage_loop: bool = True):
        stepper = rk4_step_looped if stage_loop else rk4_step
        return stepper(rhs, state, h), None, None


@dataclasses.dataclass(frozen=True)
class RK4Embedded(Solver):
    """Classical RK4 with the FSAL third-order embedded error estimate (module docstring).

    The solver state is the rate at the current state (the first stage), so a substep costs
    four right-hand sides (k2, k3, k4 and the rate at its end, which is the next substep's k1)
    and a call of ``integrate`` one more (the first k1). The states are those of :class:`RK4`;
    ``error`` holds |h/6 (k4 - k5)| per component.

    :meth:`integrate_checked` (what the rollout calls) runs the control period as one loop over
    right-hand-side evaluations (``_fsal_rk4_pass``; ``stage_loop`` is ignored), and its
    refinement as a second such loop behind a ``cond``."""

    name = "rk4_embedded"
    has_error_estimate = True

    def init(self, rhs, state):
        return rhs(state)

    def step(self, rhs, state, k1, h, stage_loop: bool = True):
        new, k4 = _rk4_stages_from(rhs, state, k1, h, stage_loop)
        k5 = rhs(new)
        err = jax.tree.map(lambda a, b: jnp.abs((h / 6.0) * (a - b)), k4, k5)
        return new, k5, err

    def integrate_checked(self, rhs, state, interval, substeps: int, error_norm,
                          refine_substeps: int = 0, tolerance=jnp.inf, unroll: int = 1,
                          stage_loop: bool = True):
        if substeps < 1:
            raise ValueError(f"substeps = {substeps} is not allowed: must be an integer >= 1")
        new, err, k1 = _fsal_rk4_pass(rhs, state, interval / substeps, substeps, error_norm)
        refined = jnp.zeros(jnp.shape(err), bool)
        if refine_substeps <= substeps:
            return new, err, refined
        over = err > tolerance
        # the fine pass is a second loop (a second copy of the right-hand side in the program)
        # behind a cond that the batch takes only where some sample needs it; a skipped branch
        # costs nothing, unlike skipped iterations of one long loop (each copies the carry)
        fine, fine_err, _ = jax.lax.cond(
            batch_any(over),
            lambda: _fsal_rk4_pass(rhs, state, interval / refine_substeps, refine_substeps,
                                   error_norm, k1),
            lambda: (new, err, k1))
        return (jax.tree.map(lambda f, c: jnp.where(over, f, c), fine, new),
                jnp.where(over, fine_err, err), over)


def _fsal_rk4_pass(rhs, y0, h, substeps: int, error_norm, k1=None):
    """``substeps`` RK4 steps of h from y0 with the FSAL third-order estimate, as one loop over
    right-hand-side evaluations (k1, then k2 k3 k4 k5 per step; k5 is the next step's k1;
    ``k1`` given: the first evaluation is skipped). Returns (state, largest ``error_norm`` of
    (h/6)(k4 - k5) over the steps, the k1 at y0). The stage states and the weighted sum are
    those of :func:`rk4_step_looped`, so the states are RK4's bit for bit."""
    leaves = jax.tree.leaves(y0)
    dtype = jnp.result_type(*leaves) if leaves else jnp.float32
    h = jnp.asarray(h, dtype)
    # stage s of a step: y_sub + (a_s h) k_prev + (b_s h) total; s = 3 is the step's end (k5)
    a_tab = jnp.asarray([0.5, 0.5, 1.0, 0.0], dtype) * h
    b_tab = jnp.asarray([0.0, 0.0, 0.0, 1.0 / 6.0], dtype) * h
    w_tab = jnp.asarray([2.0, 2.0, 1.0, 0.0], dtype)
    tmap = jax.tree.map
    err0 = jnp.zeros(jnp.shape(error_norm(tmap(jnp.zeros_like, y0))), dtype)
    # without k1, evaluation 0 is an end-of-step stage at y0 with zero rates (y0 + 0 + 0): the
    # right-hand side stays one copy in the program
    first = 1 if k1 is None else 0

    def body(j, c):
        y_sub, k_prev, total, k4, err, k_first = c
        s = (j - first) % 4 if first == 0 else jnp.where(j == 0, 3, (j - 1) % 4)
        a, b = a_tab[s], b_tab[s]
        y_stage = tmap(lambda y, kp, t: (y + a * kp) + b * t, y_sub, k_prev, total)
        k = rhs(y_stage)
        at_end = s == 3
        step_err = error_norm(tmap(lambda u, v: jnp.abs((h / 6.0) * (u - v)), k4, k))
        err = jnp.where(at_end & (j >= first), jnp.maximum(err, step_err), err)
        y_sub = tmap(lambda y, ys: jnp.where(at_end, ys, y), y_sub, y_stage)
        total = tmap(lambda t, kk: jnp.where(at_end, kk, t + w_tab[s] * kk), total, k)
        k4 = tmap(lambda old, kk: jnp.where(s == 2, kk, old), k4, k)
        if first:
            k_first = tmap(lambda old, kk: jnp.where(j == 0, kk, old), k_first, k)
        return (y_sub, k, total, k4, err, k_first)

    start = tmap(jnp.zeros_like, y0) if k1 is None else k1
    y_end, _, _, _, err, k1 = jax.lax.fori_loop(0, first + 4 * substeps, body,
                                                (y0, start, start, start, err0, start))
    return y_end, err, k1


SOLVERS = {"rk4": RK4, "rk4_embedded": RK4Embedded}


def _norm_pair(result, error_norm):
    state, err = result
    return state, error_norm(err)


@jax.custom_batching.custom_vmap
def batch_any(flag):
    """``flag`` (bool) unchanged for one sample; under ``vmap`` the any() over the batch, as an
    unbatched scalar. A ``lax.cond`` on it stays a real branch inside a vmapped rollout (a batched
    predicate would turn it into a select that evaluates both branches for every sample): the
    batch takes the costly branch only at a tick where some sample needs it, and each sample then
    keeps its own branch's result with ``jnp.where(flag, ...)``. Not differentiable (a bool)."""
    return flag


@batch_any.def_vmap
def _batch_any_vmap(axis_size, in_batched, flag):
    return jnp.any(flag), False
