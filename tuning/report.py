"""Reporting: a plain-text progress bar, the before/after evaluation and table, the loss-curve
plot, the gains JSON, and the robust (held-out plant) comparison.

The evaluation (``evaluate``) is ``ups3s_jax.simulate`` on the paper motion with the prototype
sensors and key PRNGKey(0) by default (the same run as ``ups3s simulate``), and reports model.md 8's
figures: mean and peak z_c from 1 s (after the start transient), peak |yaw error| from 1 s and the
peak |leg force| over the whole run. A diverged run is reported as diverged, with NaN figures.
"""

from __future__ import annotations

import math
import pathlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ups3s_jax.progress import ProgressBar as _Bar

__all__ = ["ProgressBar", "evaluate", "format_table", "plot_loss_curves", "write_gains",
           "robust_comparison", "format_robust_table", "write_json"]


def write_json(path, data) -> pathlib.Path:
    """Strict JSON (``ups3s_jax.control.strict_json``: non-finite numbers as null) written
    atomically (``ups3s_jax.io.atomic_write_text``)."""
    from ups3s_jax.control import strict_json
    from ups3s_jax.io import atomic_write_text

    return atomic_write_text(path, strict_json(data) + "\n")


class ProgressBar(_Bar):
    """``progress(step, total, info)`` callback of the tuner, drawn by the one progress bar
    (:class:`ups3s_jax.progress.ProgressBar`, stderr, with an ETA): step/total, current loss
    (best start), best loss so far, non-finite (skipped) and backtracked steps."""

    def __init__(self, label: str = "", width: int = 24, stream=None):
        super().__init__(label, width, stream)

    def __call__(self, step: int, total: int, info: dict):
        loss = np.asarray(info.get("loss", np.nan), float)
        best = np.asarray(info.get("best_loss", np.nan), float)
        skipped = int(np.sum(info.get("skipped", 0)))
        back = int(np.sum(info.get("backtracked", 0)))
        cur = float(np.nanmin(loss)) if np.any(np.isfinite(loss)) else math.nan
        bst = float(np.nanmin(np.where(np.isfinite(best), best, np.nan))) \
            if np.any(np.isfinite(best)) else math.nan
        self.update(step, total, "steps", rate=f"loss {cur:.4g} best {bst:.4g}",
                    extra=f"non-finite {skipped} backtracked {back}")
        if step >= total:
            self.finish()


def evaluate(controller, gains, duration: float = 10.0, sensors=None, key=None, p=None,
             t_start: float = 1.0, config=None):
    """(trajectory, row) of ``simulate`` with these gains; row: zc_mean, zc_peak, yaw_peak,
    yaw_rate_rms (RMS yaw-rate error, rad/s: shows the ~10 Hz yaw oscillation; from t_start),
    force_peak (whole run), diverged."""
    import ups3s_jax as ups
    from ups3s_jax.metrics import error_summary

    p = ups.default_params() if p is None else p
    traj = ups.simulate(p, controller, gains=gains, duration=duration, sensors=sensors, key=key,
                        config=config or ups.RolloutConfig())
    s = error_summary(traj, t_start=t_start)
    diverged = bool(traj.diverged)
    force = float(np.max(np.abs(np.asarray(traj.actuator_force))))
    t = np.asarray(traj.t)
    e_yaw = np.asarray(traj.q[:, 2] - traj.q_ref[:, 2])
    window = t[1:] >= t_start
    yaw_rate = np.diff(e_yaw)[window] / np.diff(t)[window]
    row = {"zc_mean": float(s.zc_mean), "zc_peak": float(s.zc_peak),
           "yaw_peak": float(np.asarray(s.err_peak)[2]),
           "yaw_rate_rms": float(np.sqrt(np.mean(yaw_rate**2))) if yaw_rate.size else math.nan,
           "force_peak": math.nan if diverged else force, "diverged": diverged}
    return traj, row


def format_table(rows: list[dict], duration: float, t_start: float = 1.0) -> str:
    """Markdown before/after table; rows have label, gains, zc_mean, zc_peak, yaw_peak,
    force_peak, diverged (and optional loss)."""
    head = (f"Paper motion, {duration:g} s, nominal plant, prototype sensors; z_c and yaw from "
            f"t = {t_start:g} s, leg force over the whole run.\n\n"
            "| controller | gains | mean z_c (rad) | peak z_c (rad) | peak yaw error (rad) | "
            "RMS yaw-rate error (rad/s) | peak leg force (N) | tuning loss |\n"
            "|---|---|---:|---:|---:|---:|---:|---:|")
    lines = [head]
    for r in rows:
        if r.get("failed"):
            lines.append(f"| {r['label']} | tuning failed (no trusted finite rollout) "
                         "| | | | | | |")
            continue
        if r.get("diverged"):
            lines.append(f"| {r['label']} | {r['gains']} | diverged | | | | | |")
            continue
        loss = r.get("loss")
        loss = f"{loss:.4g}" if loss is not None and math.isfinite(loss) else ""
        lines.append(f"| {r['label']} | {r['gains']} | {r['zc_mean']:.3e} | {r['zc_peak']:.3e} | "
                     f"{r['yaw_peak']:.3e} | {r.get('yaw_rate_rms', math.nan):.3e} | "
                     f"{r['force_peak']:.0f} | {loss} |")
    return "\n".join(lines)


def plot_loss_curves(histories: dict):
    """A Figure of the loss and best loss so far for each {label: history}; log y. A ``tuning.tune`` history
    (one entry per objective evaluation, with ``elapsed_s``) is drawn against wall seconds
    (compile excluded); a Tuner history (steps x starts) against the step, best start. Failed
    evaluations (NaN) are gaps; a history with no finite loss at all is named in the legend
    ("all rollouts failed") instead of raising. Save it with ``ups3s_jax.plotting.save_figure``."""
    from ups3s_jax.plotting import subplots

    fig, ax = subplots(figsize=(7, 4))
    xlabel = "optimiser step"
    drawn = False
    for label, h in histories.items():
        loss = np.asarray(h.get("loss", []), float)
        best = np.asarray(h.get("best_loss", []), float)
        if loss.ndim == 2:
            last = best[-1] if best.size else np.full(loss.shape[1], np.nan)
            finite_last = np.where(np.isfinite(last), last, np.nan)
            start = int(np.nanargmin(finite_last)) if np.any(np.isfinite(finite_last)) else 0
            loss = loss[:, start]
            best = best[:, start] if best.size else loss
        if "elapsed_s" in h:
            x = np.asarray(h["elapsed_s"], float)
            xlabel = "wall seconds (compile excluded)"
        else:
            x = np.arange(len(loss))
        best = np.where(np.isfinite(best), best, np.nan) if best.size else best
        if not np.any(np.isfinite(loss)):
            ax.plot([], [], " ", label=f"{label}: all {len(loss)} rollouts failed (no loss)")
            continue
        line, = ax.semilogy(x, loss, "o", ms=2, label=f"{label}: loss")
        if best.size and np.any(np.isfinite(best)):
            ax.semilogy(x, best, "-", color=line.get_color(), lw=1.2,
                        label=f"{label}: best so far")
        drawn = True
    if not drawn:
        ax.set_yscale("linear")
        ax.text(0.5, 0.5, "no finite tuning loss: every rollout failed", ha="center",
                va="center", transform=ax.transAxes)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("tuning loss")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def write_gains(path, controller_name: str, gains, extra: dict | None = None) -> pathlib.Path:
    """A gains file (``ups3s_jax.control.save_gains``) with ``extra`` top-level keys (loadable
    by ``ups3s simulate --gains`` and ``ups3s paper --gains``)."""
    from ups3s_jax.control import save_gains

    return save_gains(path, controller_name, gains, **(extra or {}))


def robust_comparison(problem, gains_by_label: dict, plants, key=None,
                      t_start: float = 1.0, refine_substeps: int | None = 8,
                      unresolved_pressure: float | None = None, on_result=None) -> dict:
    """Compare gains on a fixed batch of plants (the held-out set).

    For each {label: gains}, the problem's rollout (its horizon, sensors, controller built from
    nominal parameters) on every plant sample; per sample the mean and the peak z_c from
    ``t_start`` (pass a horizon > t_start). Returns {label: {"mean", "p95", "worst" of the
    per-sample mean z_c, "worst_peak" of the peaks, "n_diverged", "diverged" (indices),
    "n_unresolved", "unresolved" (indices: the samples the step's accuracy diagnostic flags at
    the problem's step, before any refinement), "n_refined", "refined" (indices),
    "refine_substeps", "per_sample"}}. As in the sweeps, a
    diverged sample is a failure: it is counted and listed, and excluded from the statistics,
    which are over the samples that did not diverge (NaN if none); its per-sample value is +inf.

    Refinement, as in the sweeps (``run_sweep``): the samples the rollout's step may not resolve
    (diverged, or flagged by the rollout's accuracy diagnostic, ``Trajectory.resolved`` False;
    for a solver without an estimate, a chamber below ``unresolved_pressure``, default
    ``ups3s_jax.rollout.UNRESOLVED_PRESSURE_PA``) are run again with ``refine_substeps`` RK4
    substeps per tick (same plants and noise keys), and those results are reported instead; a
    sample still diverged then counts as diverged. (Until 2026-12-25 only the pressure rule
    triggered it, which the gas-law chamber model never meets: in effect only diverged samples
    were rerun; docs/tuning.md.) Without it a soft-oil sample's cavitating
    chamber can make the held-out figures of one set of gains an integration artefact
    (docs/tuning.md). ``refine_substeps`` None or 0, or not above the problem's substeps: off.
    ``problem`` needs ``rollout_gains(gains, plant, key)``, and for refinement ``config`` and
    ``with_config(config)``. ``on_result(label, stats)``, if given, is called as each label's
    statistics are done (one compiled program serves every label: a caller checkpoints there).
    """
    from ups3s_jax.metrics import comprehensive_error
    from ups3s_jax.rollout import UNRESOLVED_PRESSURE_PA

    key = jax.random.PRNGKey(0) if key is None else key
    threshold = UNRESOLVED_PRESSURE_PA if unresolved_pressure is None else unresolved_pressure
    b = jax.tree.leaves(plants)[0].shape[0]
    keys = jax.random.split(key, b)

    def evaluator(prob):
        def one(gains, p, k):
            traj = prob.rollout_gains(gains, p, k)
            z = comprehensive_error(traj)
            mask = traj.t >= t_start
            n = jnp.maximum(jnp.sum(mask), 1)
            bad = traj.diverged | ~jnp.all(jnp.isfinite(traj.q))
            mean = jnp.where(bad, jnp.inf, jnp.sum(jnp.where(mask, z, 0.0)) / n)
            peak = jnp.where(bad, jnp.inf, jnp.max(jnp.where(mask, z, -jnp.inf)))
            low = jnp.minimum(jnp.min(traj.pressure_a), jnp.min(traj.pressure_b))
            flagged = (jnp.zeros((), bool) if traj.resolved is None   # no estimate
                       else ~jnp.asarray(traj.resolved, bool))
            return mean, peak, bad, low, flagged

        return jax.jit(jax.vmap(one, in_axes=(None, 0, 0)))

    def run(fn, gains, idx=None):
        p, k = (plants, keys) if idx is None else (jax.tree.map(lambda a: a[idx], plants),
                                                    keys[idx])
        return [np.array(x) for x in jax.device_get(fn(gains, p, k))]

    batched = evaluator(problem)
    fine = None
    if refine_substeps and refine_substeps > problem.config.substeps:
        fine = evaluator(problem.with_config(problem.config._replace(substeps=refine_substeps)))
    out = {}
    for label, gains in gains_by_label.items():
        mean, peak, bad, low, flagged = run(batched, gains)
        unresolved = flagged.astype(bool) & ~bad
        suspect = bad | unresolved | (np.nan_to_num(low, nan=-np.inf) < threshold)
        refined = np.flatnonzero(suspect) if fine is not None else np.zeros(0, int)
        if refined.size:
            mean[refined], peak[refined], bad[refined], _, _ = run(fine, gains, refined)
        nd = int(np.sum(bad))
        ok_mean, ok_peak = mean[~bad], peak[~bad]
        some = ok_mean.size > 0
        out[label] = {"mean": float(np.mean(ok_mean)) if some else math.nan,
                      "p95": float(np.percentile(ok_mean, 95)) if some else math.nan,
                      "worst": float(np.max(ok_mean)) if some else math.nan,
                      "worst_peak": float(np.max(ok_peak)) if some else math.nan,
                      "n_diverged": nd, "n": int(b), "diverged": np.flatnonzero(bad).tolist(),
                      "n_unresolved": int(unresolved.sum()),
                      "unresolved": np.flatnonzero(unresolved).tolist(),
                      "n_refined": int(refined.size), "refined": refined.tolist(),
                      "refine_substeps": int(refine_substeps) if fine is not None else 0,
                      "unresolved_pressure_pa": float(threshold), "per_sample": mean.tolist()}
        if on_result is not None:
            on_result(label, out[label])
    return out


def format_robust_table(stats: dict, t_start: float = 1.0) -> str:
    refine = max((s.get("refine_substeps", 0) for s in stats.values()), default=0)
    low = min((s.get("unresolved_pressure_pa", 0.0) for s in stats.values()), default=0.0)
    note = (f"; samples the rollout's step may not resolve (diverged, flagged by its accuracy "
            f"diagnostic, or, for a solver without one, a chamber below {low / 1e3:g} kPa) rerun "
            f"with {refine} RK4 substeps per tick" if refine else "")
    lines = [f"Held-out plant samples: per-sample mean z_c from t = {t_start:g} s (rad); "
             f"statistics over the samples that did not diverge, diverged ones counted{note}\n",
             "| gains | mean | 95th percentile | worst | worst peak z_c | diverged |"
             + (" rerun finer |" if refine else ""),
             "|---|---:|---:|---:|---:|---:|" + ("---:|" if refine else "")]
    for label, s in stats.items():
        lines.append(f"| {label} | {s['mean']:.3e} | {s['p95']:.3e} | {s['worst']:.3e} | "
                     f"{s['worst_peak']:.3e} | {s['n_diverged']}/{s['n']} |"
                     + (f" {s.get('n_refined', 0)} |" if refine else ""))
    return "\n".join(lines)
