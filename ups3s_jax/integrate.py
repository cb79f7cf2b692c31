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

    :meth:`integrate_checked` (what the rollout calls) runs the whole control period, and its
    optional refinement, as one loop over right-hand-side evaluations: the program holds the
    right-hand side once (compile time as for the RK4 stage loop; ``stage_loop`` is ignored)."""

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
        fine = refine_substeps if refine_substeps > substeps else 0
        n_coarse = 1 + 4 * substeps                 # k1, then k2 k3 k4 k5 per substep
        n_total = n_coarse + 4 * fine               # the refinement reuses the tick's k1
        leaves = jax.tree.leaves(state)
        dtype = jnp.result_type(*leaves) if leaves else jnp.float32
        h_coarse = jnp.asarray(interval / substeps, dtype)
        h_fine = jnp.asarray(interval / max(fine, 1), dtype)
        # stage s of a substep: state y_sub + a_s h k_prev + b_s h total; s = 3 is the rate at
        # the substep's end (k5 = next k1); evaluation 0 (the tick's k1) is an s = 3 at y0
        a_tab = jnp.asarray([0.5, 0.5, 1.0, 0.0], dtype)
        b_tab = jnp.asarray([0.0, 0.0, 0.0, 1.0 / 6.0], dtype)
        w_tab = jnp.asarray([2.0, 2.0, 1.0, 0.0], dtype)
        tmap = jax.tree.map
        zero = tmap(jnp.zeros_like, state)
        err0 = jnp.zeros(jnp.shape(error_norm(zero)), dtype)
        false = jnp.zeros(jnp.shape(err0), bool)

        def evaluate(j, c):
            y_sub, k_prev, total, k4, err, h, k1_0, refining, y_c, err_c = c
            fine_phase = j >= n_coarse
            s = jnp.where(j == 0, 3, jnp.where(fine_phase, (j - n_coarse) % 4, (j - 1) % 4))
            a, b = a_tab[s] * h, b_tab[s] * h
            k = rhs(tmap(lambda y, kp, t: (y + a * kp) + b * t, y_sub, k_prev, total))
            at_end = s == 3
            new_y = tmap(lambda y, kp, t: jnp.where(at_end, (y + a * kp) + b * t, y),
                         y_sub, k_prev, total)
            step_err = error_norm(tmap(lambda u, v: jnp.abs((h / 6.0) * (u - v)), k4, k))
            err = jnp.where(at_end & (j > 0), jnp.maximum(err, step_err), err)
            total = tmap(lambda t, kk: jnp.where(at_end, kk, t + w_tab[s] * kk), total, k)
            k4 = tmap(lambda old, kk: jnp.where(s == 2, kk, old), k4, k)
            k1_0 = tmap(lambda old, kk: jnp.where(j == 0, kk, old), k1_0, k)
            return (new_y, k, total, k4, err, h, k1_0, refining, y_c, err_c)

        def body(j, c):
            if fine:
                # the end of the coarse pass: keep its result, restart where its estimate is over
                c = jax.lax.cond(j == n_coarse, lambda c: _restart(c, state, h_fine, tolerance),
                                 lambda c: c, c)
                return jax.lax.cond((j < n_coarse) | batch_any(c[7]),
                                    lambda c: evaluate(j, c), lambda c: c, c)
            return evaluate(j, c)

        carry = (state, zero, zero, zero, err0, h_coarse, zero, false, state, err0)
        carry = jax.lax.fori_loop(0, n_total, body, carry, unroll=unroll)
        y_end, err = carry[0], carry[4]
        if not fine:
            return y_end, err, false
        refining, y_c, err_c = carry[7], carry[8], carry[9]
        return (tmap(lambda f, c: jnp.where(refining, f, c), y_end, y_c),
                jnp.where(refining, err, err_c), refining)


def _restart(c, y0, h_fine, tolerance):
    """After the coarse pass: save its (state, error); samples over ``tolerance`` start again
    from the tick's start with the fine step (their k1 is the tick's first rate)."""
    y_sub, k_prev, total, k4, err, h, k1_0, _, _, _ = c
    refining = err > tolerance
    sel = lambda a, b: jax.tree.map(lambda u, v: jnp.where(refining, u, v), a, b)  # noqa: E731
    return (sel(y0, y_sub), sel(k1_0, k_prev), sel(k1_0, total), k4,
            jnp.where(refining, jnp.zeros_like(err), err), jnp.where(refining, h_fine, h), k1_0,
            refining, y_sub, err)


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
