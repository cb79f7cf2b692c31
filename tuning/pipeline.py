"""``run_tune``: what ``ups3s tune`` does, as a function.

1. build the tuning problem of the chosen controller (paper motion over ``horizon`` s, nominal
   plant or a fresh batch of plant samples per step, loss of tuning/loss.py) and, unless
   ``pid_baseline`` is false, the same problem for the PID;
2. tune each with :func:`tuning.tune`, the same method and budget (``method``, default the
   measured best; ``max_time_s`` wall seconds each, compile excluded, and/or ``max_evals``),
   checkpointing to ``out/checkpoint_<name>.npz`` (``resume`` continues from there); a
   controller whose tuning found no trusted finite rollout is reported as failed and gets no
   tuned gains file;
3. evaluate hand-set and tuned gains on an ``eval_duration`` s paper-motion run with the prototype
   sensors (``tuning.report.evaluate``), and for a robust run also on the fixed held-out plant set;
4. write ``<name>_tuned_gains.json`` (loadable by ``ups3s simulate --gains`` / ``ups3s paper
   --gains``), ``loss_curve.png``, before/after tracking plots, ``table.md`` and ``summary.json``
   (strict JSON: non-finite numbers are null).
"""

from __future__ import annotations

import json
import math
import pathlib
import time

import jax
import numpy as np

from ups3s_jax.control import strict_json
from ups3s_jax.io import atomic_write_text
from ups3s_jax.provenance import provenance

from .config import TuneConfig
from .methods import tune
from .problem import make_problem
from .report import (ProgressBar, evaluate, format_robust_table, format_table, plot_loss_curves,
                     robust_comparison, write_gains, write_json)
from .robust import validation_plants

__all__ = ["run_tune", "plot_before_after"]


def plot_before_after(trajs: dict, t_start: float = 1.0):
    """A Figure of z_c(t) and yaw error(t) of several {label: trajectory} runs."""
    from ups3s_jax.metrics import comprehensive_error
    from ups3s_jax.plotting import subplots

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
    return fig


def _problem(cfg: TuneConfig, name: str, free, bounds, init):
    from ups3s_jax.control import get_controller

    from .config import yaw_settings
    from .params import GainSpace

    ctrl = get_controller(name)
    loss, constraints = cfg.loss, cfg.constraints
    if cfg.yaw != "rate-term":
        start = GainSpace(ctrl.default_gains(), free or None, None, init or None, None,
                          cfg.bound_mode, ctrl.name)
        loss, constraints, bounds = yaw_settings(cfg, name, loss, constraints, bounds,
                                                 start.positive_start())
    return make_problem(name, horizon=cfg.horizon, free=free or None, bounds=bounds or None,
                        init=init or None, bound_mode=cfg.bound_mode, sensors=cfg.sensors,
                        loss=loss, sampler=cfg.robust.sampler,
                        n_plant_samples=cfg.robust.samples, risk=cfg.robust.risk,
                        cvar_alpha=cfg.robust.cvar_alpha, grad_mode=cfg.grad_mode,
                        constraints=constraints)


def method_from_config(cfg: TuneConfig, problem):
    """The Method value of ``cfg.method`` ("default": :func:`tuning.methods.default_method`;
    Adam takes the [optimizer] settings, ``starts``, ``start_sigma`` and ``steps``)."""
    from .methods import METHODS, Adam, default_method

    o = cfg.optimizer
    adam = Adam(learning_rate=o.learning_rate, warmup_steps=o.warmup_steps,
                final_fraction=o.final_fraction, clip_norm=o.clip_norm, b1=o.b1, b2=o.b2,
                n_starts=cfg.starts, start_sigma=cfg.start_sigma, steps=cfg.steps)
    name = cfg.method
    if name == "default":
        m = default_method(problem)
        return adam if isinstance(m, Adam) else m
    return adam if name == "adam" else METHODS[name]()


def run_tune(cfg: TuneConfig, log=print, progress: bool = True) -> dict:
    """Run the whole ``ups3s tune`` job (module docstring); returns a summary dict with the
    table, rows, files, wall times, the tuning results and ``status`` ("ok", or "failed" when
    some controller's tuning found no trusted finite rollout: its gains are then not written
    as tuned, and the table and summary say so)."""
    from ups3s_jax.plotting import plot_trajectory, save_figure, save_figures

    t_all = time.perf_counter()
    out = pathlib.Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(cfg.controller, cfg.free, cfg.bounds, cfg.init)]
    if cfg.pid_baseline and cfg.controller != "pid":
        jobs.append(("pid", cfg.pid.get("free"), cfg.pid.get("bounds"), cfg.pid.get("init")))
    results, problems, files = {}, {}, []
    plant = ("nominal plant" if cfg.robust.samples == 0 else
             f"{cfg.robust.samples} plant samples per step ({cfg.robust.risk})")
    budget = dict(max_time_s=cfg.max_time_s or None, max_evals=cfg.max_evals or None)
    for name, free, bounds, init in jobs:
        problem = _problem(cfg, name, free, bounds, init)
        problems[name] = problem
        method = method_from_config(cfg, problem)
        ckpt = out / f"checkpoint_{problem.controller.name}.npz"
        spent = (f"{cfg.max_time_s:g} s" if cfg.max_time_s else "") + \
            (f"{' / ' if cfg.max_time_s else ''}{cfg.max_evals} evaluations"
             if cfg.max_evals else "")
        log(f"tuning {problem.controller.name}: {method.name}, free {problem.space.names}, "
            f"{cfg.horizon:g} s horizon, budget {spent or f'{cfg.steps} steps'} (compile "
            f"excluded), {cfg.sensors} sensors, {plant}"
            + (", constraints " + ", ".join(f"{n} {getattr(problem.constraints, n):g}"
                                            for n in problem.constraints.active)
               if problem.constraints.size else "")
            + " (compiling first: ~20-60 s)")
        bar = ProgressBar(f"  {problem.controller.name:>8s}") if progress else None
        res = tune(problem, method, progress=bar, seed=cfg.seed, checkpoint=ckpt,
                   resume=cfg.resume, log=log, checkpoint_every_calls=cfg.checkpoint_every,
                   **budget)
        if bar is not None:
            bar.finish()
        files.append(ckpt)
        results[name] = res
        if res.ok:
            log(f"  {problem.controller.name}: best loss {res.best_loss:.4g} (hand-set "
                f"{res.start_loss:.4g}); {res.n_evals} evaluations, {res.n_failed} failed "
                f"(diverged or unresolved); stopped: {res.stop_reason}; compile "
                f"{res.compile_total_s:.0f} s, tuning {_tuning_s(res):.0f} s")
        else:
            log(f"  {problem.controller.name}: {res.message}. No tuned gains file is written "
                "for it; try a shorter horizon, tighter bounds or other start gains.")
        if res.feasibility is not None:
            log(f"  constraints: {_feasibility_line(res.feasibility)}")

    log(f"evaluating hand-set and tuned gains: {cfg.eval_duration:g} s paper motion, prototype "
        "sensors")
    rows, trajs = [], {}
    for name, _, _, _ in jobs:
        problem, res = problems[name], results[name]
        ctrl = problem.controller
        cands = [("hand-set", ctrl.default_gains(), res.start_loss)]
        if res.ok:
            cands.append(("tuned", res.best_gains, res.best_loss))
        for label, gains, loss in cands:
            traj, row = evaluate(ctrl, gains, cfg.eval_duration)
            row.update(label=ctrl.name, gains=label, loss=loss)
            rows.append(row)
            trajs[f"{ctrl.name} {label}"] = traj
        if not res.ok:
            rows.append({"label": ctrl.name, "gains": "tuning failed", "failed": True,
                         "message": res.message})
    table = format_table(rows, cfg.eval_duration)
    main = problems[cfg.controller].controller.name

    for name, _, _, _ in jobs:
        problem, res = problems[name], results[name]
        if not res.ok:
            continue
        files.append(write_gains(out / f"{problem.controller.name}_tuned_gains.json",
                                 problem.controller.name, res.best_gains,
                                 {"tuning": {"status": res.status, "loss": res.best_loss,
                                             "hand_set_loss": res.start_loss,
                                             "method": repr(res.method),
                                             "free": problem.space.names,
                                             "horizon_s": cfg.horizon,
                                             "evaluations": res.n_evals,
                                             "sensors": cfg.sensors,
                                             "plant_samples": cfg.robust.samples,
                                             "feasibility": res.feasibility},
                                  "provenance": provenance(controller=problem.controller,
                                                           gains=res.best_gains, seed=cfg.seed,
                                                           config=_jsonable(cfg))}))
    files.append(save_figure(plot_loss_curves({problems[n].controller.name: results[n].history
                                               for n, _, _, _ in jobs}),
                             out / "loss_curve.png", 110, bbox_inches=None))
    files.append(save_figure(plot_before_after(trajs), out / "tracking_before_after.png", 110,
                             bbox_inches=None))
    labels = ("hand-set", "tuned") if results[cfg.controller].ok else ("hand-set",)
    for label in labels:
        files += save_figures(plot_trajectory(
            trajs[f"{main} {label}"], title=f"{main}, {label} gains, {cfg.eval_duration:g} s"),
            out, prefix=f"{main}_{label.replace('-', '_')}_")
    robust_stats = None
    if cfg.robust.samples > 0:
        log(f"held-out validation: {cfg.robust.validation_samples} fixed plant samples, "
            f"{cfg.eval_duration:g} s each")
        robust_stats = {}
        for name, _, _, _ in jobs:
            problem, res = problems[name], results[name]
            ev = make_problem(problem.controller, horizon=cfg.eval_duration,
                              space=problem.space, sensors="prototype")
            plants = validation_plants(cfg.robust.validation_samples, ev.nominal,
                                       cfg.robust.sampler)
            cands = {f"{problem.controller.name} hand-set": problem.controller.default_gains()}
            if res.ok:
                cands[f"{problem.controller.name} tuned"] = res.best_gains
            robust_stats.update(robust_comparison(ev, cands, plants))
        table += "\n\n" + format_robust_table(robust_stats)
    status = "ok" if all(r.ok for r in results.values()) else "failed"
    if status != "ok":
        table += "\n\n" + "\n".join(f"**{problems[n].controller.name}: {r.message}.**"
                                    for n, r in results.items() if not r.ok)
    atomic_write_text(out / "table.md", table + "\n")
    files.append(out / "table.md")
    wall = time.perf_counter() - t_all
    if robust_stats:
        for st in robust_stats.values():
            st.pop("per_sample", None)
    summary = {"status": status, "config": _jsonable(cfg),
               "provenance": provenance(seed=cfg.seed), "rows": rows, "wall_s": wall,
               "tuning": {problems[n].controller.name: {
                   **results[n].summary(),
                   "best_gains": (problems[n].space.describe(results[n].best_theta)
                                  if results[n].ok else None),
                   "free": problems[n].space.names}
                   for n, _, _, _ in jobs},
               "robust": robust_stats}
    files.append(write_json(out / "summary.json", summary))
    return {"table": table, "rows": rows, "files": files, "wall_s": wall, "results": results,
            "problems": problems, "robust": robust_stats, "status": status}


def _tuning_s(res) -> float:
    e = res.history.get("elapsed_s")
    return float(e[-1]) if e is not None and len(e) else 0.0


def _feasibility_line(feas: dict) -> str:
    parts = []
    for k, v in feas.items():
        if k in ("feasible", "tolerance"):
            continue
        val = "n/a" if v["value"] is None else f"{v['value']:.4g}"
        parts.append(f"{k} {val} {v['unit']} (limit {v['limit']:.4g}: "
                     f"{'ok' if v['satisfied'] else 'VIOLATED'})")
    return "; ".join(parts) + ("" if feas["feasible"] else " - NOT feasible")


def _jsonable(cfg: TuneConfig) -> dict:
    import dataclasses

    d = dataclasses.asdict(cfg)
    d["optimizer"] = cfg.optimizer._asdict()
    d["constraints"] = dataclasses.asdict(cfg.constraints)
    d["loss"] = cfg.loss._asdict()
    d["robust"] = {**{k: v for k, v in dataclasses.asdict(cfg.robust).items() if k != "sampler"},
                   "sampler": cfg.robust.sampler._asdict()}
    return json.loads(strict_json(d))
