"""Fair baselines: a gradient-free optimiser on the same parameters, and the comparison of best
loss against rollouts spent.

How a gradient is counted
-------------------------
Cost is counted in *forward-rollout equivalents*: the wall time of one compiled value-and-gradient
evaluation divided by the wall time of one compiled forward evaluation of the same objective, both
measured here (``measure_costs``: median of a few repeats after compilation, on the same machine,
same horizon). With forward-mode gradients over n free gains that ratio is roughly 1 + n x (1..2);
it is measured, not assumed. A gradient step of the tuner therefore costs ``ratio`` rollouts, and
the gradient-free optimiser is given ``round(steps x ratio)`` forward evaluations. Compilation is
not counted for either (each compiles once).

Nelder-Mead (scipy.optimize.minimize, method "Nelder-Mead") runs on the same theta as the tuner
(log space for positive gains, the same bounds transform), from the same start (the hand-set
gains), with an initial simplex of step ``initial_step`` (0.3 = the multi-start spread) along
each coordinate. A non-finite loss is given to it as 1e12 (it needs an order) and counted.
"""

from __future__ import annotations

import math
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .optimize import OptimizerConfig, Tuner
from .problem import TuningProblem

__all__ = ["measure_costs", "NelderMeadResult", "nelder_mead", "best_so_far",
           "compare_gradient_vs_gradient_free", "format_comparison_table"]


def measure_costs(problem: TuningProblem, theta=None, key=None, repeats: int = 3,
                  tuner: Tuner | None = None) -> dict:
    """Seconds per compiled forward evaluation and per value-and-gradient evaluation of the
    objective (median of ``repeats`` after one warm-up call each), and their ratio.

    With ``tuner`` (one start), the gradient side is timed on the tuner's own compiled step
    (value and gradient + the optimiser update, whose cost is negligible), so that no second
    gradient program is compiled."""
    theta = jnp.asarray(problem.space.theta0 if theta is None else theta)
    key = jax.random.PRNGKey(0) if key is None else key

    def timed(fn, *args):
        jax.block_until_ready(fn(*args))          # compile + warm
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args))
            ts.append(time.perf_counter() - t0)
        return float(np.median(ts))

    fwd = timed(problem.loss_fn, theta, key)
    if tuner is not None:
        if tuner.n_starts != 1:
            raise ValueError(f"tuner with n_starts = {tuner.n_starts} is not allowed here: "
                             "time the gradient with one start")
        vg = timed(tuner.step, tuner.init_state())
    else:
        vg = timed(problem.value_and_grad_fn, theta, key)
    return {"forward_s": fwd, "value_and_grad_s": vg, "ratio": vg / fwd,
            "n_free": problem.space.size, "grad_mode": problem.grad_mode}


class NelderMeadResult(NamedTuple):
    """losses: (evals,) loss of every evaluation in order (NaN for non-finite ones);
    best_loss, best_theta (n,); n_nonfinite; evals; wall_s; scipy_message."""

    losses: np.ndarray
    best_loss: float
    best_theta: np.ndarray
    n_nonfinite: int
    evals: int
    wall_s: float
    scipy_message: str


def nelder_mead(problem: TuningProblem, max_evals: int, theta0=None, key=None,
                initial_step: float = 0.3, progress=None) -> NelderMeadResult:
    """Minimise the problem's objective with Nelder-Mead for at most ``max_evals`` forward
    evaluations (the key is fixed: the objective is the same function at every call)."""
    from scipy.optimize import minimize

    if not (isinstance(max_evals, int) and max_evals >= 1):
        raise ValueError(f"max_evals = {max_evals!r} is not allowed: must be an integer >= 1")
    theta0 = np.asarray(problem.space.theta0 if theta0 is None else theta0, float)
    key = jax.random.PRNGKey(0) if key is None else key
    losses: list[float] = []
    best = [math.inf, theta0.copy()]
    t0 = time.perf_counter()

    def f(x):
        if len(losses) >= max_evals:     # scipy may overshoot maxfev by a few in one iteration
            return 1e12
        loss = float(problem.loss_fn(jnp.asarray(x), key)[0])
        losses.append(loss if math.isfinite(loss) else math.nan)
        if math.isfinite(loss) and loss < best[0]:
            best[0], best[1] = loss, np.array(x, float)
        if progress is not None:
            progress(len(losses), max_evals, {"loss": loss, "best_loss": best[0],
                                              "elapsed": time.perf_counter() - t0})
        return loss if math.isfinite(loss) else 1e12

    simplex = np.vstack([theta0] + [theta0 + initial_step * e for e in np.eye(theta0.size)])
    res = minimize(f, theta0, method="Nelder-Mead",
                   options={"maxfev": max_evals, "initial_simplex": simplex, "xatol": 1e-6,
                            "fatol": 1e-10})
    arr = np.asarray(losses, float)
    return NelderMeadResult(arr, best[0], best[1], int(np.sum(~np.isfinite(arr))), len(losses),
                            time.perf_counter() - t0, str(res.message))


def best_so_far(losses) -> np.ndarray:
    """Running minimum of a loss sequence (NaN treated as +inf)."""
    x = np.where(np.isfinite(losses), losses, np.inf)
    return np.minimum.accumulate(x)


def compare_gradient_vs_gradient_free(problem: TuningProblem, steps: int = 30,
                                      optimizer: OptimizerConfig | None = None,
                                      fractions=(0.1, 0.25, 0.5, 1.0), costs: dict | None = None,
                                      label: str | None = None, progress=None) -> dict:
    """Adam (the tuner, one start from the hand-set gains) for ``steps`` steps against
    Nelder-Mead given the same budget in forward-rollout equivalents (module docstring).

    Returns {"label", "costs", "budget", "rows": [{"rollouts", "adam", "nelder_mead"}...],
    "adam_curve": (rollouts (steps,), best loss), "nm_curve": (rollouts (evals,), best loss),
    "hand_set_loss", "adam_best_theta", "nm_best_theta", "adam_skipped", "nm_nonfinite"}.
    """
    label = label or problem.controller.name
    tuner = Tuner(problem, steps, optimizer, n_starts=1)
    costs = measure_costs(problem, tuner=tuner) if costs is None else costs
    ratio = costs["ratio"]
    res = tuner.run(progress=progress)
    adam_best = res.history["best_loss"][:, 0]
    adam_x = ratio * np.arange(1, steps + 1)
    budget = int(round(steps * ratio))
    nm = nelder_mead(problem, budget, progress=progress)
    nm_best = best_so_far(nm.losses)
    nm_x = np.arange(1, nm.evals + 1)
    rows = []
    for frac in fractions:
        b = frac * budget
        ka = int(np.searchsorted(adam_x, b, side="right"))
        kn = int(np.searchsorted(nm_x, b, side="right"))
        rows.append({"rollouts": round(b), "adam": float(adam_best[ka - 1]) if ka else math.nan,
                     "adam_steps": ka,
                     "nelder_mead": float(nm_best[kn - 1]) if kn else math.nan,
                     "nm_evals": kn})
    return {"label": label, "costs": costs, "budget": budget, "rows": rows,
            "adam_curve": (adam_x, adam_best), "nm_curve": (nm_x, nm_best),
            "hand_set_loss": float(res.history["loss"][0, 0]),
            "adam_best_theta": res.best_theta, "nm_best_theta": nm.best_theta,
            "adam_best_gains": problem.space.describe(res.best_theta),
            "nm_best_gains": problem.space.describe(nm.best_theta),
            "adam_skipped": int(res.n_skipped[0]), "nm_nonfinite": nm.n_nonfinite,
            "adam_wall_s": res.wall_s, "nm_wall_s": nm.wall_s}


def format_comparison_table(results: list[dict]) -> str:
    """Markdown table of best loss against rollouts spent, one block per result."""
    lines = []
    for r in results:
        c = r["costs"]
        lines.append(f"### {r['label']}: best loss vs rollouts spent (forward-rollout "
                     f"equivalents; 1 gradient = {c['ratio']:.2f} rollouts, measured: forward "
                     f"{c['forward_s'] * 1e3:.1f} ms, value+grad {c['value_and_grad_s'] * 1e3:.1f} ms, "
                     f"{c['n_free']} free gains, {c['grad_mode']} mode)")
        lines.append("")
        lines.append(f"hand-set loss {r['hand_set_loss']:.4g}; budget {r['budget']} rollouts")
        lines.append("")
        lines.append("| rollouts | Adam steps | Adam best loss | NM evals | Nelder-Mead best loss |")
        lines.append("|---:|---:|---:|---:|---:|")
        for row in r["rows"]:
            lines.append(f"| {row['rollouts']} | {row['adam_steps']} | {row['adam']:.4g} | "
                         f"{row['nm_evals']} | {row['nelder_mead']:.4g} |")
        lines.append("")
    return "\n".join(lines)


def plot_comparison(results: list[dict]):
    """A Figure of best loss vs rollouts spent (log y), Adam and Nelder-Mead, one panel per
    result."""
    from ups3s_jax.plotting import subplots

    fig, axes = subplots(1, len(results), figsize=(5.5 * len(results), 4), squeeze=False)
    for ax, r in zip(axes[0], results):
        ax.semilogy(*r["adam_curve"], "o-", ms=3, label="Adam (gradient)")
        ax.semilogy(*r["nm_curve"], "-", label="Nelder-Mead")
        ax.axhline(r["hand_set_loss"], color="k", ls=":", lw=1, label="hand-set")
        ax.set_xlabel("forward-rollout equivalents spent")
        ax.set_ylabel("best loss so far")
        ax.set_title(r["label"])
        ax.grid(alpha=0.3, which="both")
        ax.legend()
    fig.tight_layout()
    return fig
