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
right-hand side per call of ``integrate`` (the rate at the end of the interval). :class:`ETDRK4`
(an option) is exponential time-differencing RK4 with a diagonal linear part supplied by the
caller (the rollout: each chamber's pressure Jacobian), classical RK4 where that part is zero,
with the same estimate in exponential form. The choice of scheme is measured in docs/model.md
section 6.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from jax.ad_checkpoint import checkpoint_name

__all__ = ["rk4_step", "rk4_step_looped", "integrate_fixed", "Solver", "RK4", "RK4Embedded",
           "ETDRK4", "etd_weights", "SOLVERS", "batch_any", "STAGE_STATE"]

# The name (``jax.ad_checkpoint.checkpoint_name``, an identity) of the state at which each
# right-hand side of a stage loop is evaluated (:func:`rk4_step_looped`, the default solver's
# loop): a reverse-mode checkpoint whose policy saves it (``rollout.loop_ticks``) stores these
# few values per evaluation instead of recomputing the tick's stages in the backward pass.
STAGE_STATE = "ups3s_stage_state"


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
        k = rhs(checkpoint_name(_axpy(state, k_prev, shift[i]), STAGE_STATE))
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
    # with ``stage_loop``, every right-hand-side evaluation of ``integrate_checked`` runs inside
    # a loop (the rollout then rematerialises each evaluation in reverse mode, see
    # ``rollout.integrate_tick``)
    evaluations_in_loop = True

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
                          stage_loop: bool = True, linear=None, switch_error=None):
        """One control period with the accuracy check: (state, error, refined). ``error`` is
        ``error_norm`` (a function of an error pytree -> scalar, (B,) under vmap) of the largest
        local error estimate, NaN for a scheme without one; where it exceeds ``tolerance`` and
        ``refine_substeps`` > ``substeps`` the period is integrated again with
        ``refine_substeps`` steps (``refined`` True; ``error`` is then the fine pass's). Under
        vmap the batch runs the fine pass where any sample needs it (:func:`batch_any`).

        ``switch_error`` (optional): ``(start, end, substeps) -> scalar``, an estimate (scaled
        as ``error_norm``'s) of the error of a pass of ``substeps`` steps from ``start`` to
        ``end`` in a term that switches faster than a step resolves, which the embedded
        estimate does not see (the rollout's: Coulomb friction reversals,
        ``plant.friction_switch_error_components``); ``error`` is then the larger of the two,
        for the check and the refinement alike."""
        new, err = self.integrate(rhs, state, interval, substeps, unroll, stage_loop)
        if err is None:
            e = jnp.full(jnp.shape(error_norm(jax.tree.map(jnp.zeros_like, state))), jnp.nan)
            return new, e, jnp.zeros(jnp.shape(e), bool)
        e = _with_switch(error_norm(err), switch_error, state, new, substeps)
        if refine_substeps <= substeps:
            return new, e, jnp.zeros(jnp.shape(e), bool)
        over = e > tolerance

        def fine_pass():
            f, ef = _norm_pair(self.integrate(rhs, state, interval, refine_substeps, unroll,
                                              stage_loop), error_norm)
            return f, _with_switch(ef, switch_error, state, f, refine_substeps)

        fine, e_fine = jax.lax.cond(batch_any(over), fine_pass, lambda: (new, e))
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
    right-hand-side evaluations (``_fsal_rk4_pass``: one copy of the right-hand side in the loop,
    one for the last evaluation after it), and its
    refinement as a second such loop behind a ``cond``. With ``stage_loop=False`` the stages are
    written out instead (``_fsal_rk4_unrolled``: a loop over the substeps, or no loop with
    ``unroll >= substeps``); the same arithmetic, states equal to round-off (1 ulp: XLA fuses
    the two programs differently), a faster forward and reverse pass for a longer compile
    (measured in docs/performance.md)."""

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
                          stage_loop: bool = True, linear=None, switch_error=None):
        if substeps < 1:
            raise ValueError(f"substeps = {substeps} is not allowed: must be an integer >= 1")
        if stage_loop:
            fsal = _fsal_rk4_pass
        else:
            def fsal(rhs, y0, h, n, norm, k1=None):
                return _fsal_rk4_unrolled(rhs, y0, h, n, norm, k1, unroll)
        new, err, k1 = fsal(rhs, state, interval / substeps, substeps, error_norm)
        err = _with_switch(err, switch_error, state, new, substeps)
        refined = jnp.zeros(jnp.shape(err), bool)
        if refine_substeps <= substeps:
            return new, err, refined
        over = err > tolerance

        def fine_pass():
            f, ef, _ = fsal(rhs, state, interval / refine_substeps, refine_substeps, error_norm,
                            k1)
            return f, _with_switch(ef, switch_error, state, f, refine_substeps)

        # the fine pass is a second loop (a second copy of the right-hand side in the program)
        # behind a cond that the batch takes only where some sample needs it; a skipped branch
        # costs nothing, unlike skipped iterations of one long loop (each copies the carry)
        fine, fine_err = jax.lax.cond(batch_any(over), fine_pass, lambda: (new, err))
        return (jax.tree.map(lambda f, c: jnp.where(over, f, c), fine, new),
                jnp.where(over, fine_err, err), over)


def _packing(y0):
    """(pack, unpack) for pytrees shaped like ``y0``: all leaves raveled into one 1-D array of
    their common dtype, and back (a split, whose reverse mode is one concatenate)."""
    leaves, treedef = jax.tree.flatten(y0)
    dtype = jnp.result_type(*leaves)
    shapes = [jnp.shape(x) for x in leaves]
    sizes = [math.prod(sh) for sh in shapes]

    def pack(tree):
        return jnp.concatenate([jnp.reshape(jnp.broadcast_to(jnp.asarray(x, dtype), sh), (-1,))
                                for x, sh in zip(jax.tree.leaves(tree), shapes)])

    def unpack(flat):
        parts = jax.lax.split(flat, sizes)
        return jax.tree.unflatten(treedef, [jnp.reshape(v, sh) for v, sh in zip(parts, shapes)])

    return pack, unpack


def _fsal_rk4_pass(rhs, y0, h, substeps: int, error_norm, k1=None):
    """``substeps`` RK4 steps of h from y0 with the FSAL third-order estimate, as one loop over
    right-hand-side evaluations (k1, then k2 k3 k4 k5 per step; k5 is the next step's k1;
    ``k1`` given: the first evaluation is skipped). Returns (state, largest ``error_norm`` of
    (h/6)(k4 - k5) over the steps, the k1 at y0). The stage states and the weighted sum are
    those of :func:`rk4_step_looped`, so the states are RK4's bit for bit.

    The loop carries each pytree (state, rates, weighted sum) packed into one array: the stage
    arithmetic and its selection by ``jnp.where`` are then one operation per carry instead of
    one per leaf (the plant state has ten leaves; at B = 1 each was a kernel of its own,
    docs/performance.md). The same elementwise arithmetic in the same order."""
    leaves = jax.tree.leaves(y0)
    dtype = jnp.result_type(*leaves) if leaves else jnp.float32
    h = jnp.asarray(h, dtype)
    # stage s of a step: y_sub + (a_s h) k_prev + (b_s h) total; s = 3 is the step's end (k5)
    a_tab = jnp.asarray([0.5, 0.5, 1.0, 0.0], dtype) * h
    b_tab = jnp.asarray([0.0, 0.0, 0.0, 1.0 / 6.0], dtype) * h
    w_tab = jnp.asarray([2.0, 2.0, 1.0, 0.0], dtype)
    pack, unpack = _packing(y0)
    err0 = jnp.zeros(jnp.shape(error_norm(jax.tree.map(jnp.zeros_like, y0))), dtype)
    # without k1, evaluation 0 is an end-of-step stage at y0 with zero rates (y0 + 0 + 0): the
    # right-hand side stays one copy in the program
    first = 1 if k1 is None else 0

    def body(j, c):
        y_sub, k_prev, total, k4, err, k_first = c
        s = (j - first) % 4 if first == 0 else jnp.where(j == 0, 3, (j - 1) % 4)
        a, b = a_tab[s], b_tab[s]
        y_stage = checkpoint_name((y_sub + a * k_prev) + b * total, STAGE_STATE)
        k = pack(rhs(unpack(y_stage)))
        at_end = s == 3
        step_err = error_norm(unpack(jnp.abs((h / 6.0) * (k4 - k))))
        err = jnp.where(at_end & (j >= first), jnp.maximum(err, step_err), err)
        y_sub = jnp.where(at_end, y_stage, y_sub)
        total = jnp.where(at_end, k, total + w_tab[s] * k)
        k4 = jnp.where(s == 2, k, k4)
        if first:
            k_first = jnp.where(j == 0, k, k_first)
        return (y_sub, k, total, k4, err, k_first)

    y0_flat = pack(y0)
    start = jnp.zeros_like(y0_flat) if k1 is None else pack(k1)
    evaluations = first + 4 * substeps
    carry = jax.lax.fori_loop(0, evaluations - 1, body,
                              (y0_flat, start, start, start, err0, start))
    # The last evaluation (the rate at the end of the last step) feeds only the error estimate,
    # which is not differentiated: outside the loop, reverse mode drops it (its recomputation
    # and its pullback), where inside the loop every iteration's pullback runs, with a zero
    # cotangent for this one. The same body, so the same arithmetic; the program holds a second
    # copy of the right-hand side (docs/performance.md).
    y_end, _, _, _, err, k1 = body(evaluations - 1, carry)
    return unpack(y_end), err, unpack(k1)



def _fsal_rk4_unrolled(rhs, y0, h, substeps: int, error_norm, k1=None, unroll: int = 1):
    """:func:`_fsal_rk4_pass` with each substep's stages written out (no stage selection): a
    loop over the substeps (``unroll`` as ``fori_loop``'s), or, with ``unroll >= substeps``,
    no loop at all. The same stage states and weighted sums; same returns."""
    tmap = jax.tree.map
    leaves = jax.tree.leaves(y0)
    dtype = jnp.result_type(*leaves) if leaves else jnp.float32
    h = jnp.asarray(h, dtype)
    k_first = rhs(y0) if k1 is None else k1

    def one(y, k):
        y, k4 = _rk4_stages_from(rhs, y, k, h, False)
        k = rhs(y)
        return y, k, error_norm(tmap(lambda u, v: jnp.abs((h / 6.0) * (u - v)), k4, k))

    if unroll >= substeps:
        y, k, err = one(y0, k_first)
        for _ in range(substeps - 1):
            y, k, step_err = one(y, k)
            err = jnp.maximum(err, step_err)
        return y, err, k_first

    def body(_, c):
        y, k, err = c
        y, k, step_err = one(y, k)
        return y, k, jnp.maximum(err, step_err)

    err0 = jnp.zeros(jnp.shape(error_norm(tmap(jnp.zeros_like, y0))), dtype)
    y, _, err = jax.lax.fori_loop(0, substeps, body, (y0, k_first, err0), unroll=unroll)
    return y, err, k_first

# ---------------------------------------------------------------------------------------------
# exponential time differencing with a diagonal linear part


def _series(poly, exp_poly, power, degree):
    """Taylor coefficients (ascending, ``degree + 1`` of them) of
    ``(poly(z) + e^z exp_poly(z)) / z^power`` (exact rationals -> floats); the numerator's first
    ``power`` coefficients vanish."""
    import math
    from fractions import Fraction

    n = degree + power + 1
    num = [Fraction(0)] * n
    for i, c in enumerate(poly):
        num[i] += c
    for i, c in enumerate(exp_poly):
        for k in range(n - i):
            num[i + k] += Fraction(c, math.factorial(k))
    assert all(x == 0 for x in num[:power])
    return [float(x) for x in num[power:]]


# the Cox-Matthews ETDRK4 weights (Cox & Matthews, J. Comput. Phys. 176, 430-455, 2002, Eq. 26),
# z = h lambda: phi(z) = (e^z - 1) / z and, times h, the weights of N(y), N(a) + N(b), N(c)
_PHI = ((-1,), (1,), 1)
_W1 = ((-4, -1), (4, -3, 1), 3)
_W2 = ((4, 2), (-4, 2), 3)       # 2 (2 + z + e^z (z - 2)) / z^3: the factor 2 included
_W3 = ((-4, -3, -1), (4, -1), 3)
_SERIES_DEGREE = 12
_SERIES = {k: _series(*k, _SERIES_DEGREE) for k in (_PHI, _W1, _W2, _W3)}
# |z| below which the series is used (the closed forms cancel there: relative error ~ 10 eps /
# |z|^3, 1e-14 at |z| = 0.5 in float64); the truncation error of degree 12 at |z| = 0.5 is
# ~1e-14 of the weight (measured against long-double closed forms: 1.5e-10 at |z| = 1)
_SERIES_RADIUS = 0.5


def _exp_weight(z, ez, which):
    """``(poly(z) + e^z exp_poly(z)) / z^power`` for ``which`` = (poly, exp_poly, power), given
    ez = e^z: the closed form away from 0, the Taylor series near it (both finite everywhere, so
    the unused branch of the ``where`` gives no NaN gradient)."""
    poly, exp_poly, power = which
    small = jnp.abs(z) < _SERIES_RADIUS
    zs = jnp.where(small, 2.0 * _SERIES_RADIUS, z)
    ezs = jnp.where(small, 1.0, ez)
    num = (sum(c * zs ** i for i, c in enumerate(poly))
           + ezs * sum(c * zs ** i for i, c in enumerate(exp_poly)))
    closed = num / zs ** power
    coeffs = _SERIES[which]
    series = coeffs[-1] * jnp.ones_like(z)
    for c in coeffs[-2::-1]:
        series = series * z + c
    return jnp.where(small, series, closed)


def etd_weights(d, h):
    """The ETDRK4 coefficients of one component with linear coefficient ``d`` (1/s; an array or
    the Python float 0.0 for a component integrated without a linear part) and step ``h``:
    (e^(h d), e^(h d / 2), h/2 phi(h d / 2), h w1, h w2, h w3). With d = 0 they are RK4's
    (1, 1, h/2, h/6, h/3, h/6) exactly."""
    if isinstance(d, float) and d == 0.0:
        return 1.0, 1.0, 0.5 * h, h / 6.0, h / 3.0, h / 6.0
    z = d * h
    e2 = jnp.exp(0.5 * z)
    e1 = e2 * e2
    return (e1, e2, 0.5 * h * _exp_weight(0.5 * z, e2, _PHI), h * _exp_weight(z, e1, _W1),
            h * _exp_weight(z, e1, _W2), h * _exp_weight(z, e1, _W3))


def _nonlinear(k, d, y):
    """N = f - d y per component (d the Python 0.0: N = f)."""
    return k if isinstance(d, float) and d == 0.0 else k - d * y


def _etd_rk4_step(rhs, y, k1, d, h):
    """One Cox-Matthews ETDRK4 step of y' = d y + N(y) (d diagonal, frozen over the step; N = f -
    d y), from k1 = f(y): returns (y_new, N(c) the last stage's, h w3 per component). With d = 0
    this is the classical RK4 step (stage states y + h/2 k1, y + h/2 k2, y + h k3)."""
    tmap = jax.tree.map
    leaves, treedef = jax.tree.flatten(d)
    w = [etd_weights(dd, h) for dd in leaves]
    e1, e2, hphi, hw1, hw2, hw3 = (jax.tree.unflatten(treedef, [ww[i] for ww in w])
                                   for i in range(6))
    n1 = tmap(_nonlinear, k1, d, y)
    a = tmap(lambda e, yy, c, n: e * yy + c * n, e2, y, hphi, n1)
    na = tmap(_nonlinear, rhs(a), d, a)
    b = tmap(lambda e, yy, c, n: e * yy + c * n, e2, y, hphi, na)
    nb = tmap(_nonlinear, rhs(b), d, b)
    c = tmap(lambda e, aa, ph, n_b, n_1: e * aa + ph * (2.0 * n_b - n_1), e2, a, hphi, nb, n1)
    nc = tmap(_nonlinear, rhs(c), d, c)
    new = tmap(lambda e, yy, c1, c2, c3, m1, ma, mb, mc: e * yy + c1 * m1 + c2 * (ma + mb)
               + c3 * mc, e1, y, hw1, hw2, hw3, n1, na, nb, nc)
    return new, nc, hw3


@dataclasses.dataclass(frozen=True)
class ETDRK4(Solver):
    """Exponential time differencing RK4 (Cox & Matthews 2002) with a diagonal linear part, the
    per-chamber pressure Jacobian (docs/model.md section 6): per step, y' = D y + N(y) with D
    the diagonal that ``linear(y) -> (f(y), D)`` returns at the step's start (a pytree like the
    state; the Python float 0.0 for components without a linear part, which are then integrated
    by classical RK4 exactly) and N = f - D y. Stiff, nearly scalar modes (a chamber's pressure
    relaxing through an open land in its laminar range) are integrated exactly for frozen N,
    so the step is not limited by them.

    Error estimate: the FSAL pair of :class:`RK4Embedded` in the exponential form,
    err = h w3(hD) (N(c) - N(y_new)) with N(y_new) = f(y_new) - D y_new, which is
    (h/6)(k4 - k5) for D = 0. A step costs four evaluations (``linear`` once, ``rhs`` three
    times) and the estimate one more (f at the step's end, which is the next substep's first
    stage). ``integrate_checked`` needs ``linear``; without it D = 0 (classical RK4 with the
    estimate)."""

    name = "etdrk4"
    has_error_estimate = True
    evaluations_in_loop = False      # its stages are written out (a loop over substeps only)

    def integrate(self, rhs, state, interval, substeps: int, unroll: int = 1,
                  stage_loop: bool = True, linear=None):
        if substeps < 1:
            raise ValueError(f"substeps = {substeps} is not allowed: must be an integer >= 1")
        return self._pass(rhs, state, interval / substeps, substeps, lambda e: e, linear,
                          unroll, tree_error=True)[:2]

    def _pass(self, rhs, y0, h, substeps, error_norm, linear, unroll=1, tree_error=False):
        tmap = jax.tree.map
        if linear is None:
            linear = lambda y: (rhs(y), tmap(lambda _: 0.0, y))  # noqa: E731
        k1, d = linear(y0)

        def one(y, k1, d, last):
            new, nc, hw3 = _etd_rk4_step(rhs, y, k1, d, h)
            k5, d5 = (rhs(new), None) if last else linear(new)
            err = tmap(lambda w, m, k, dd, yy: jnp.abs(w * (m - _nonlinear(k, dd, yy))),
                       hw3, nc, k5, d, new)
            return new, k5, d5, err if tree_error else error_norm(err)

        if substeps == 1:
            new, _, _, err = one(y0, k1, d, True)
            return new, err

        def body(_, carry):
            y, k, dd, e = carry
            new, k5, d5, e_new = one(y, k, dd, False)
            return new, k5, d5, tmap(jnp.maximum, e, e_new)

        # all substeps in the loop (one copy of each stage in the program); the error starts at 0
        shape = jax.eval_shape(lambda: one(y0, k1, d, False)[3])
        zero = tmap(lambda sd: jnp.zeros(sd.shape, sd.dtype), shape)
        new, _, _, err = jax.lax.fori_loop(0, substeps, body, (y0, k1, d, zero), unroll=unroll)
        return new, err

    def integrate_checked(self, rhs, state, interval, substeps: int, error_norm,
                          refine_substeps: int = 0, tolerance=jnp.inf, unroll: int = 1,
                          stage_loop: bool = True, linear=None, switch_error=None):
        if substeps < 1:
            raise ValueError(f"substeps = {substeps} is not allowed: must be an integer >= 1")
        new, err = self._pass(rhs, state, interval / substeps, substeps, error_norm, linear,
                              unroll)
        err = _with_switch(err, switch_error, state, new, substeps)
        refined = jnp.zeros(jnp.shape(err), bool)
        if refine_substeps <= substeps:
            return new, err, refined
        over = err > tolerance

        def fine_pass():
            f, ef = self._pass(rhs, state, interval / refine_substeps, refine_substeps,
                               error_norm, linear, unroll)
            return f, _with_switch(ef, switch_error, state, f, refine_substeps)

        fine, fine_err = jax.lax.cond(batch_any(over), fine_pass, lambda: (new, err))
        return (jax.tree.map(lambda f, c: jnp.where(over, f, c), fine, new),
                jnp.where(over, fine_err, err), over)


SOLVERS = {"rk4": RK4, "rk4_embedded": RK4Embedded, "etdrk4": ETDRK4}


def _with_switch(err, switch_error, start, end, substeps: int):
    """The pass's error estimate with the switching-term estimate (``integrate_checked``): the
    larger of the two, or ``err`` without one."""
    if switch_error is None:
        return err
    return jnp.maximum(err, switch_error(start, end, substeps))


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
