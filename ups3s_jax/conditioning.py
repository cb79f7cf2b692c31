"""Is a rollout's mean z_c determined by the model at all? A trajectory-level check.

The in-scan accuracy diagnostic (``rollout.integrate_tick``, ``Trajectory.resolved``) bounds each
tick's local error. It cannot see a loop that amplifies every small perturbation along the run:
a closed loop whose valves saturate in a self-sustained swing, or whose quantised sensor reading
flips to the other side of a quantisation step when the state moves by a few ulp. There the mean
z_c of the 16x finer step itself moves by more than 1 % under start perturbations far below any
sensor's resolution (docs/model.md section 6, "The 1 % rule, restated"), so no step size makes
one rollout's value right to 1 %: the number is not determined by the model to that band.

:class:`ConditioningCheck` measures that directly. Beside the rollout it runs ``M`` twins of it,
the same plant, gains, noise and step, with the start's yaw offset by ``yaw_offsets`` (rad;
default -1e-5 and +1e-5, 56x below the inclinometer's noise, so physically the same start), and
reports the largest relative deviation of a twin's mean z_c from the rollout's (``spread``). A
rollout whose spread exceeds ``tolerance`` (default 5e-3, half the 1 % verification band) is
*ill-conditioned*: its mean z_c is one draw of a sensitive loop, not a value to 1 %. A well
conditioned loop moves in proportion to the offset (1e-5 rad moves a nominal rollout's mean z_c
by ~1e-5 relative), so the check separates the two kinds by orders of magnitude
(docs/model.md section 6, "The conditioning check").

It costs ``M`` extra rollouts (a 64 x 10 s sweep: 2.7x the plain one, docs/performance.md; the
twins run vmapped, in the same compiled program), so it is opt-in: ``run_sweep(..., conditioning=ConditioningCheck())`` (CLI
``ups3s sweep --conditioning``) adds the per-sample metrics ``zc_mean_spread`` and
``well_conditioned``; ``simulation.check_conditioning`` (CLI ``ups3s simulate --conditioning``)
checks one simulation.
"""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from .control.base import ReferenceSample
from .metrics import comprehensive_error, window_mask, window_stats
from .params import Params
from .plant import PlantState, initial_state
from .rollout import RolloutConfig, run_closed_loop, run_from_rest

__all__ = ["ConditioningCheck", "perturbed_starts", "twin_window_means", "relative_spread",
           "twin_mean_zc", "conditioning_line", "MAX_YAW_OFFSET"]

# rad: the largest start offset the check accepts (a check, not a different start: the
# inclinometer's noise is 5.6e-4 rad)
MAX_YAW_OFFSET = 1e-3


class ConditioningCheck(NamedTuple):
    """The twins of a rollout (hashable: a static part of the compiled programs).

    yaw_offsets: rad, the start's yaw offset of each twin (tuple of M floats, each nonzero,
    |offset| <= ``MAX_YAW_OFFSET``; default (-1e-5, +1e-5)); tolerance: the largest relative
    spread of mean z_c (twin against rollout) of a well-conditioned rollout (0 < tolerance < 1;
    default 5e-3, half the 1 % band of docs/model.md section 6).
    """

    yaw_offsets: tuple = (-1e-5, 1e-5)
    tolerance: float = 5e-3

    def check(self) -> "ConditioningCheck":
        """Raise ValueError naming the field, value and allowed range; return self."""
        offsets = self.yaw_offsets
        if not isinstance(offsets, tuple) or not offsets:
            raise ValueError(f"ConditioningCheck.yaw_offsets = {offsets!r} is not allowed: must "
                             "be a non-empty tuple of floats (rad)")
        for i, d in enumerate(offsets):
            if isinstance(d, bool) or not isinstance(d, (int, float)) or not math.isfinite(d) \
                    or d == 0 or abs(d) > MAX_YAW_OFFSET:
                raise ValueError(f"ConditioningCheck.yaw_offsets[{i}] = {d!r} rad is not "
                                 f"allowed: must be a nonzero number with |offset| <= "
                                 f"{MAX_YAW_OFFSET:g} rad")
        tol = self.tolerance
        if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not 0 < tol < 1:
            raise ValueError(f"ConditioningCheck.tolerance = {tol!r} is not allowed: must be a "
                             "number with 0 < tolerance < 1 (relative spread of mean z_c)")
        return self


def perturbed_starts(state0: PlantState, yaw_offsets) -> PlantState:
    """``state0`` and its twins stacked on a leading axis of 1 + M: row 0 the start itself,
    row i the start with its yaw (q[2], rad) offset by ``yaw_offsets[i-1]``."""
    d = jnp.concatenate([jnp.zeros(1, state0.q.dtype),
                         jnp.asarray(yaw_offsets, state0.q.dtype)])
    stacked = jax.tree.map(lambda a: jnp.broadcast_to(a, (d.shape[0],) + a.shape), state0)
    return stacked._replace(q=stacked.q.at[:, 2].add(d))


def twin_window_means(p: Params, controller, gains: Any, refs: ReferenceSample, key,
                      sensor_config, t_start, config: RolloutConfig, check: ConditioningCheck,
                      disturbance=None):
    """Mean z_c (rad, from ``t_start`` s; NaN where diverged) of the twins, (M,): the rollout
    from rest with the start's yaw offset by each of ``check.yaw_offsets`` (the same plant,
    gains, noise key, disturbance and step), vmapped, and only their mean z_c (only q enters
    it, so the rest of each twin's record is never derived). The rollout itself runs as it
    runs without the check, so a checked sweep's metrics are the unchecked sweep's, bit for
    bit."""
    state0 = initial_state(refs.q[0], p, config.plant)
    starts = jax.tree.map(lambda a: a[1:], perturbed_starts(state0, check.yaw_offsets))
    win = window_mask(refs.t, t_start)

    def one(s):
        tr = run_closed_loop(p, controller, gains, refs, s, key, sensor_config, config,
                             disturbance)
        zc = window_stats(comprehensive_error(tr), win).mean
        return jnp.where(tr.diverged, jnp.nan, zc)

    return jax.vmap(one)(starts)


def relative_spread(base, twins):
    """max_i |twins_i - base| / |base| (a scalar; ``twins`` (M,)): inf where a twin is not
    finite (diverged) and the base is; NaN where the base is not finite."""
    base = jnp.asarray(base)
    twins = jnp.asarray(twins, base.dtype)
    rel = jnp.abs(twins - base) / jnp.maximum(jnp.abs(base), jnp.finfo(base.dtype).tiny)
    rel = jnp.where(jnp.isfinite(twins), rel, jnp.inf)
    return jnp.where(jnp.isfinite(base), jnp.max(rel), jnp.nan)


@functools.partial(jax.jit, static_argnames=("controller", "config", "check"))
def twin_mean_zc(p: Params, controller, gains, refs: ReferenceSample, key, sensor_config,
                 t_start, config: RolloutConfig, check: ConditioningCheck):
    """(mean z_c (1 + M,) rad from ``t_start`` s, NaN where diverged; diverged (1 + M,)) of the
    rollout from rest (row 0, as ``rollout.run_from_rest`` runs it) and its twins
    (:func:`twin_window_means`); compiled once per controller, config and check."""
    tr = run_from_rest(p, controller, gains, refs, key, sensor_config, config)
    win = window_mask(refs.t, t_start)
    base = jnp.where(tr.diverged, jnp.nan, window_stats(comprehensive_error(tr), win).mean)
    twins = twin_window_means(p, controller, gains, refs, key, sensor_config, t_start, config,
                              check)
    return (jnp.concatenate([base[None], twins]),
            jnp.concatenate([jnp.asarray(tr.diverged)[None], jnp.isnan(twins)]))


def conditioning_line(result: dict) -> str:
    """One summary line for ``simulation.check_conditioning``'s result."""
    offs = ", ".join(f"{d:+.0e}" for d in result["yaw_offsets"])
    if result["diverged"]:
        return "conditioning: not checked (the rollout diverged)"
    if result["well_conditioned"]:
        return (f"conditioning: mean z_c determined (twins with start yaw {offs} rad move it by "
                f"{result['spread']:.1e} <= {result['tolerance']:.0e})")
    return (f"conditioning: ILL-CONDITIONED - twins with start yaw {offs} rad move mean z_c by "
            f"{result['spread']:.1e} > {result['tolerance']:.0e}: the value is one draw of a "
            "sensitive loop, not determined to that band by any step (docs/model.md section 6)")
