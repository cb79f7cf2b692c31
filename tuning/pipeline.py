"""``run_tune``: what ``ups3s tune`` does, as a function.

1. build the tuning problem of the chosen controller (paper motion over ``horizon`` s, nominal
   plant or a fresh batch of plant samples per step, loss of tuning/loss.py) and, unless
   ``pid_baseline`` is false, the same problem for the PID;
2. tune each with the same machinery and budget (``steps`` Adam steps, ``starts`` starts),
   checkpointing to ``out/checkpoint_<name>.npz`` (``resume`` continues from there);
3. evaluate hand-set and tuned gains on an ``eval_duration`` s paper-motion run with the prototype
   sensors (``tuning.report.evaluate``), and for a robust run also on the fixed held-out plant set;
4. write ``<name>_tuned_gains.json`` (loadable by ``ups3s simulate --gains`` / ``ups3s paper
   --gains``), ``loss_curve.png``, before/after tracking plots, ``table.md`` and ``summary.json``.
"""

from __future__ import annotations

import json
import math
import pathlib
import time

import jax
import numpy as np

from ups3s_jax.io import atomic_write_text
from ups3s_jax.provenance import provenance

from .config import TuneConfig
from .optimize import Tuner
from .problem import make_problem
from .report import (ProgressBar, evaluate, format_robust_table, format_table, plot_loss_curves,
                     robust_comparison, write_gains)
from .robust import validation_plants

__all__ = ["run_tune", "plot_before_after"]


def plot_before_after(trajs: dict, path, t_start: float = 1.0) -> pathlib.Path:
    """z_c(t) and yaw error(t) of several {label: trajectory} runs, one figure."""
    from ups3s_jax.plotting import save_figure, subplots

    from ups3s_jax.metrics import comprehensive_error

    path = pathlib.Path(path)
    fig, axes = subplots(2, 1, figsize=(9, 6), sharex=True)
    for label, traj in trajs.items():
        t = np.asarray(traj.t)
        axes[0].plot(t, np.asarray(comprehensive_error(traj)), lw=1, label=label)
        axes[1].plot(t, np.asarray(traj.q[:, 2] - traj.q_ref[:, 2]), lw=1, label=label)
    axes[0].set_ylabel("z_c (rad)")
    axes[0].set_yscale("log")
    axes[1].set_ylabel("yaw error (rad)")
    axes[1].set_xlabel("t (s)")
    for ax in axes:
        ax.axvline(t_start, color="k", ls=":", lw=0.8)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("hand-set vs tuned gains, paper motion (dotted: start of the reported window)")
    fig.tight_layout()
    save_figure(fig, path, 110, bbox_inches=None)
    return path


def _problem(cfg: TuneConfig, name: str, free, bounds, init):
    return make_problem(name, horizon=cfg.horizon, free=free or None, bounds=bounds or None,
                        init=init or None, bound_mode=cfg.bound_mode, sensors=cfg.sensors,
                        loss=cfg.loss, sampler=cfg.robust.sampler,
                        n_plant_samples=cfg.robust.samples, risk=cfg.robust.risk,
                        cvar_alpha=cfg.robust.cvar_alpha, grad_mode=cfg.grad_mode)


def run_tune(cfg: TuneConfig, log=print, progress: bool = True) -> dict:
    """Run the whole ``ups3s tune`` job (module docstring); returns a summary dict with the
    table, rows, files, wall times and the tuning results."""
    import ups3s_jax as ups
    from ups3s_jax.plotting import plot_trajectory, save_figures

    t_all = time.perf_counter()
    out = pathlib.Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(cfg.controller, cfg.free, cfg.bounds, cfg.init)]
    if cfg.pid_baseline and cfg.controller != "pid":
        jobs.append(("pid", cfg.pid.get("free"), cfg.pid.get("bounds"), cfg.pid.get("init")))
    results, problems, files = {}, {}, []
    plant = ("nominal plant" if cfg.robust.samples == 0 else
             f"{cfg.robust.samples} plant samples per step ({cfg.robust.risk})")
    for name, free, bounds, init in jobs:
        problem = _problem(cfg, name, free, bounds, init)
        problems[name] = problem
        tuner = Tuner(problem, cfg.steps, cfg.optimizer, n_starts=cfg.starts,
                      start_sigma=cfg.start_sigma, seed=cfg.seed)
        ckpt = out / f"checkpoint_{problem.controller.name}.npz"
        log(f"tuning {problem.controller.name}: free {problem.space.names}, {cfg.horizon:g} s "
            f"horizon, {cfg.steps} steps x {tuner.n_starts} start(s), {cfg.sensors} sensors, "
            f"{plant}, {cfg.grad_mode}-mode gradients (the first step compiles)")
        bar = ProgressBar(f"  {problem.controller.name:>8s}") if progress else None
        if cfg.resume and not ckpt.exists():
            log(f"  resume: no checkpoint {ckpt}; starting fresh")
        if cfg.resume and ckpt.exists():
            log(f"  resuming from {ckpt}")
            res = tuner.resume(ckpt, checkpoint_every=cfg.checkpoint_every, progress=bar)
        else:
            res = tuner.run(checkpoint=ckpt, checkpoint_every=cfg.checkpoint_every,
                            progress=bar)
        files.append(ckpt)
        results[name] = res
        log(f"  {problem.controller.name}: best loss {res.best_loss:.4g} (start {res.best_start}; "
            f"hand-set {float(res.history['loss'][0, 0]):.4g}); non-finite (skipped) steps "
            f"{res.n_skipped.tolist()}, backtracked {res.n_backtracked.tolist()}, "
            f"{res.wall_s:.0f} s")
        if tuner.n_starts > 1:
            lo, med, hi = res.spread["best_loss"]
            log(f"  spread of the best loss over {tuner.n_starts} starts: min {lo:.4g}, median "
                f"{med:.4g}, max {hi:.4g}")

    # evaluation on the nominal plant with the prototype sensors
    log(f"evaluating hand-set and tuned gains: {cfg.eval_duration:g} s paper motion, prototype "
        "sensors")
    rows, trajs = [], {}
    for name, _, _, _ in jobs:
        problem, res = problems[name], results[name]
        ctrl = problem.controller
        for label, gains, loss in (("hand-set", ctrl.default_gains(),
                                    float(res.history["loss"][0, 0])),
                                   ("tuned", res.best_gains, res.best_loss)):
            traj, row = evaluate(ctrl, gains, cfg.eval_duration)
            row.update(label=ctrl.name, gains=label, loss=loss)
            rows.append(row)
            trajs[f"{ctrl.name} {label}"] = traj
    table = format_table(rows, cfg.eval_duration)
    main = problems[cfg.controller].controller.name

    # files
    for name, _, _, _ in jobs:
        problem, res = problems[name], results[name]
        files.append(write_gains(out / f"{problem.controller.name}_tuned_gains.json",
                                 problem.controller.name, res.best_gains,
                                 {"tuning": {"loss": res.best_loss,
                                             "hand_set_loss": float(res.history["loss"][0, 0]),
                                             "free": problem.space.names,
                                             "horizon_s": cfg.horizon, "steps": res.steps,
                                             "starts": int(res.n_skipped.shape[0]),
                                             "sensors": cfg.sensors,
                                             "plant_samples": cfg.robust.samples},
                                  "provenance": provenance(controller=problem.controller,
                                                           gains=res.best_gains, seed=cfg.seed,
                                                           config=_jsonable(cfg))}))
    files.append(plot_loss_curves({problems[n].controller.name: results[n].history
                                   for n, _, _, _ in jobs}, out / "loss_curve.png"))
    files.append(plot_before_after(trajs, out / "tracking_before_after.png"))
    for label in ("hand-set", "tuned"):
        files += save_figures(plot_trajectory(
            trajs[f"{main} {label}"], title=f"{main}, {label} gains, {cfg.eval_duration:g} s"),
            out, prefix=f"{main}_{label.replace('-', '_')}_")
    robust_stats = None
    if cfg.robust.samples > 0:
        log(f"held-out validation: {cfg.robust.validation_samples} fixed plant samples, "
            f"{cfg.eval_duration:g} s each")
        robust_stats = {}
        for name, _, _, _ in jobs:
            problem = problems[name]
            ev = make_problem(problem.controller, horizon=cfg.eval_duration,
                              space=problem.space, sensors="prototype")
            plants = validation_plants(cfg.robust.validation_samples, ev.nominal,
                                       cfg.robust.sampler)
            stats = robust_comparison(ev, {f"{problem.controller.name} hand-set":
                                           problem.controller.default_gains(),
                                           f"{problem.controller.name} tuned":
                                           results[name].best_gains}, plants)
            robust_stats.update(stats)
        table += "\n\n" + format_robust_table(robust_stats)
    atomic_write_text(out / "table.md", table + "\n")
    files.append(out / "table.md")
    wall = time.perf_counter() - t_all
    summary = {"config": _jsonable(cfg), "provenance": provenance(seed=cfg.seed),
               "rows": rows, "wall_s": wall,
               "tuning": {problems[n].controller.name: {
                   "best_loss": results[n].best_loss, "best_start": results[n].best_start,
                   "best_gains": problems[n].space.describe(results[n].best_theta),
                   "hand_set_loss": float(results[n].history["loss"][0, 0]),
                   "spread": results[n].spread, "n_skipped": results[n].n_skipped.tolist(),
                   "n_backtracked": results[n].n_backtracked.tolist(),
                   "steps": results[n].steps, "wall_s": results[n].wall_s,
                   "gradient_evaluations": results[n].gradient_evaluations}
                   for n, _, _, _ in jobs},
               "robust": robust_stats}
    if robust_stats:
        for s in robust_stats.values():
            s.pop("per_sample", None)
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2, default=_default))
    files.append(out / "summary.json")
    return {"table": table, "rows": rows, "files": files, "wall_s": wall, "results": results,
            "problems": problems, "robust": robust_stats}


def _default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


def _jsonable(cfg: TuneConfig) -> dict:
    import dataclasses

    d = dataclasses.asdict(cfg)
    d["optimizer"] = cfg.optimizer._asdict()
    d["loss"] = cfg.loss._asdict()
    d["robust"] = {**{k: v for k, v in dataclasses.asdict(cfg.robust).items() if k != "sampler"},
                   "sampler": cfg.robust.sampler._asdict()}
    return json.loads(json.dumps(d, default=_default))
