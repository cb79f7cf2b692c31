"""Long-running comparisons (minutes on a 2-core CPU), not part of the tests.

    python -m tuning.compare gradient-free [--controllers compound,pid] [--horizon 2] [--steps 20]
    python -m tuning.compare robust [--controller compound] [--horizon 2] [--steps 12]
                                    [--samples 4] [--validation 16]
    python -m tuning.compare robust-diagnosis [STUDY_JSON] [--plants 48] [--toward LABEL]
    python -m tuning.compare robust-line [STUDY_JSON] [--start P:LABEL] [--end P:LABEL]
                                         [--horizons 2,4,10]
    python -m tuning.compare rescore [STUDY_JSON] [--problems robust-3s,...] [--validation 256]
    python -m tuning.compare methods [--problems compound,pid,rich,robust] [--budget 120]
                                     [--seeds 3] [--budgets rich=90] [--starts 3]
                                     [--robust-samples 16] [--out benchmarks/results]

methods: every method of tuning/methods.py (adam, lbfgs, gauss-newton, nelder-mead, cma-es) at
equal wall time per run (compile excluded and reported) on (i) the 7-gain compound problem, (ii)
PID, (iii) the 50+-parameter controller, (iv) robust compound (a batch of ROBUST_SAMPLES = 16
plant samples, scored on the fixed held-out plants over 10 s; "robust-cvar": the same trained on
each batch's worst quarter; "robust-geomean": on each batch's geometric mean; "robust-4s",
"robust-3s": over 4 s, 3 s; "robust-3s-cvar": the tail over 3 s; "robust-3s-reverse": over
3 s with reverse-mode gradients); positive gains bounded to
hand-set /10..x10 on (i), (iii), (iv) (METHOD_PROBLEMS); stochastic runs over 3 seeds (median,
spread); ``--starts K``: every method also from K - 1 perturbed starts. Writes
tuning_methods.md / .json / .png (best loss against wall time) and each problem's tuned gains
as a gains file (tuning_methods_<problem>_gains.json).

gradient-free: for each controller, Adam (tuner, hand-set start) for ``steps`` steps against
Nelder-Mead given the same number of forward-rollout equivalents (tuning/baselines.py explains
the count), same problem (ideal sensors: a deterministic loss both can be compared on), same
log-space parameters and start. Writes a markdown table and a plot of best loss vs rollouts.

robust: the same controller tuned on the nominal plant and robustly (``samples`` fresh plant
samples per step, mean or CVaR), same steps, then both (and the hand-set gains) evaluated on the
fixed held-out plant set (tuning/robust.py): mean, 95th percentile and worst of the per-sample
mean z_c from 1 s, worst peak z_c, diverged count.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import jax

from ups3s_jax.control import save_gains
from ups3s_jax.io import atomic_write_text
from ups3s_jax.plotting import save_figure
from ups3s_jax.rollout import RolloutConfig

from .loss import LossConfig
from .params import BOUND_FACTOR

__all__ = ["gradient_free_study", "nominal_vs_robust", "methods_study", "yaw_study", "main",
           "METHOD_PROBLEMS", "robust_diagnosis", "robust_line", "rescore_held_out"]


def gradient_free_study(controllers=("compound", "pid"), horizon: float = 2.0, steps: int = 20,
                        out="out/tuning_comparison", sensors: str = "ideal",
                        grad_mode: str = "forward", log=print) -> dict:
    """Run :func:`tuning.baselines.compare_gradient_vs_gradient_free` per controller; write
    ``gradient_vs_gradient_free.md``, ``.json`` and ``.png`` in ``out``."""
    from .baselines import (compare_gradient_vs_gradient_free, format_comparison_table,
                            plot_comparison)
    from .problem import make_problem
    from .report import ProgressBar

    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results = []
    for name in controllers:
        t0 = time.perf_counter()
        problem = make_problem(name, horizon=horizon, sensors=sensors, grad_mode=grad_mode)
        log(f"{name}: {horizon:g} s horizon, free {problem.space.names}, {grad_mode}-mode "
            "gradients; timing forward and gradient evaluations (compiles both)")
        r = compare_gradient_vs_gradient_free(problem, steps,
                                              progress=ProgressBar(f"  {name}"))
        r["wall_s"] = time.perf_counter() - t0
        results.append(r)
        log(f"  ratio {r['costs']['ratio']:.2f}; Adam best {r['rows'][-1]['adam']:.4g}, "
            f"Nelder-Mead best {r['rows'][-1]['nelder_mead']:.4g} at {r['budget']} rollouts "
            f"({r['wall_s']:.0f} s)")
    table = format_comparison_table(results)
    atomic_write_text(out / "gradient_vs_gradient_free.md", table + "\n")
    plot = save_figure(plot_comparison(results), out / "gradient_vs_gradient_free.png", 110,
                       bbox_inches=None)
    slim = [{k: v for k, v in r.items() if k not in ("adam_curve", "nm_curve", "adam_best_theta",
                                                      "nm_best_theta")} for r in results]
    atomic_write_text(out / "gradient_vs_gradient_free.json", json.dumps(slim, indent=2, default=str))
    return {"table": table, "results": results, "plot": plot}


def nominal_vs_robust(controller: str = "compound", horizon: float = 2.0, steps: int = 12,
                      samples: int = 4, validation: int = 16, risk: str = "mean",
                      eval_horizon: float | None = None, sensors: str = "ideal",
                      out="out/tuning_comparison", log=print, check_substeps: int = 8) -> dict:
    """Tune nominally and robustly with the same steps; compare on the held-out set, at the
    default RK4 step and again at ``check_substeps`` substeps per tick (0: not), which shows
    whether a held-out failure is the plant's or the step's (docs/model.md section 6). Writes
    nominal_vs_robust_<controller>.md / .json (+ _substeps<N>.md) and the tuned gains
    (_gains.json)."""
    from .optimize import Tuner
    from .problem import make_problem
    from .report import ProgressBar, format_robust_table, robust_comparison
    from .robust import validation_plants

    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tuned = {}
    for label, n in (("nominal-tuned", 0), (f"robust-tuned ({samples} samples/step, {risk})",
                                            samples)):
        problem = make_problem(controller, horizon=horizon, sensors=sensors, n_plant_samples=n,
                               risk=risk)
        t0 = time.perf_counter()
        res = Tuner(problem, steps).run(progress=ProgressBar(f"  {label[:14]}"))
        log(f"  {label}: best loss {res.best_loss:.4g}, skipped {res.n_skipped.tolist()}, "
            f"{time.perf_counter() - t0:.0f} s")
        tuned[label] = res.best_gains
        space = problem.space
    ev = make_problem(controller, horizon=eval_horizon or horizon, space=space, sensors=sensors)
    plants = validation_plants(validation, ev.nominal)
    candidates = {"hand-set": ev.controller.default_gains(), **tuned}
    # the raw default-step figures (no rerun of unresolved samples): the check below shows what
    # the step does to them
    stats = robust_comparison(ev, candidates, plants, refine_substeps=0)
    table = format_robust_table(stats)
    atomic_write_text(out / f"nominal_vs_robust_{controller}.md", table + "\n")
    atomic_write_text(out / f"nominal_vs_robust_{controller}.json", json.dumps(stats, indent=2))
    recommended = [k for k in candidates if k.startswith("robust")][0]
    save_gains(out / f"nominal_vs_robust_{controller}_gains.json", ev.controller,
               candidates[recommended], candidates=candidates, recommended=recommended)
    result = {"table": table, "stats": stats, "gains": tuned}
    if check_substeps:
        fine = make_problem(controller, horizon=eval_horizon or horizon, space=space,
                            sensors=sensors, config=RolloutConfig(substeps=check_substeps))
        stats_fine = robust_comparison(fine, candidates, plants)
        result["table_fine"] = format_robust_table(stats_fine)
        result["stats_fine"] = stats_fine
        atomic_write_text(out / f"nominal_vs_robust_{controller}_substeps{check_substeps}.md", 
            f"Same gains and held-out plants, RK4 with {check_substeps} substeps per tick\n\n"
            + result["table_fine"] + "\n")
    return result


# ------------------------------------------------------------------------- yaw study


def yaw_study(zeta_min: float = -0.04, horizon: float = 2.0, max_evals: int = 150,
              eval_duration: float = 10.0, out="benchmarks/results", log=print,
              variants=None, bound_factor: float | None = 10.0, tag: str = "") -> dict:
    """Does the yaw-mode damping constraint keep the tuned 7-gain compound gains from ringing in
    yaw better than the loss's yaw-rate term? Gauss-Newton (the default), the same start and
    evaluation budget (``max_evals``, load-independent) on the 2 s problem of the methods
    benchmark (ideal sensors) with: the yaw-rate term (today's loss, w_yaw_rate 10); neither;
    the constraint yaw damping >= ``zeta_min`` instead of the term; and both. Each result on the
    ``eval_duration`` s paper motion (tuning.report.evaluate: nominal plant, prototype sensors):
    mean / peak z_c, RMS yaw-rate error, peak leg force, and the linearised closed loop's yaw
    damping ratio and gain margin (tuning.constraints.loop_values). Writes
    ``tuning_yaw_study<tag>.md`` / ``.json`` in ``out``. ``bound_factor``: every positive free
    gain is bounded to [hand-set / f, hand-set x f] (sigmoid bounds; None: unbounded; measured:
    unbounded, the constrained run drove K2 to 0, a degenerate controller that the simulator
    refuses)."""
    import dataclasses

    import numpy as np

    from .constraints import Constraints, loop_values
    from .loss import LossConfig
    from .methods import GaussNewton, tune
    from .params import hand_set_bounds
    from .problem import make_problem
    from .report import evaluate, write_json

    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    base = LossConfig()
    no_rate = base._replace(w_yaw_rate=0.0)
    damp = Constraints(yaw_damping_min=zeta_min)
    all_variants = {
        "yaw-rate term (w_yaw_rate 10)": (base, Constraints()),
        "neither (w_yaw_rate 0)": (no_rate, Constraints()),
        f"yaw damping >= {zeta_min:g} (w_yaw_rate 0)": (no_rate, damp),
        f"both (w_yaw_rate 10, damping >= {zeta_min:g})": (base, damp),
    }
    names = list(all_variants) if variants is None else [
        k for k in all_variants if any(k.startswith(v) for v in variants)]
    rows = {}
    base_problem = make_problem("compound", horizon=horizon, sensors="ideal")
    bounds = (hand_set_bounds(base_problem.space.positive_start(), bound_factor)
              if bound_factor else None)
    ctrl = base_problem.controller
    study = {"zeta_min": zeta_min, "horizon_s": horizon, "max_evals": max_evals,
             "eval_duration_s": eval_duration, "bound_factor": bound_factor, "rows": rows}
    with_hand = variants is None or any(v.startswith("hand") for v in variants)
    for label in (["hand-set"] if with_hand else []) + names:
        t0 = time.perf_counter()
        if label == "hand-set":
            problem = base_problem
            gains, info = ctrl.default_gains(), {}
        else:
            loss, cons = all_variants[label]
            problem = make_problem("compound", horizon=horizon, sensors="ideal", loss=loss,
                                   constraints=cons, bounds=bounds)
            try:
                res = tune(problem, GaussNewton(), max_evals=max_evals)
            except Exception as err:          # one broken variant must not lose the study
                log(f"{label}: raised {err!r}")
                rows[label] = {"error": repr(err)}
                continue
            gains = res.best_gains
            info = {"status": res.status, "best_loss": res.best_loss,
                    "n_evals": res.n_evals, "n_failed": res.n_failed,
                    "stop_reason": res.stop_reason, "compile_s": res.compile_total_s,
                    "feasibility": res.feasibility,
                    "gains": problem.space.describe(res.best_theta)}
        try:
            _, row = evaluate(ctrl, gains, eval_duration)
        except ValueError as err:       # gains the simulator refuses (e.g. a gain of 0)
            log(f"{label}: {err}")
            rows[label] = {"error": str(err), **info}
            continue
        lq = np.asarray(jax.device_get(loop_values(problem.nominal, ctrl, gains)), float)
        row.update(yaw_damping=float(lq[0]), gain_margin=float(lq[1]), **info,
                   wall_s=time.perf_counter() - t0)
        rows[label] = row
        log(f"{label}: mean z_c {row['zc_mean']:.3e}, peak {row['zc_peak']:.3e}, yaw-rate RMS "
            f"{row['yaw_rate_rms']:.3e}, force {row['force_peak']:.0f} N, zeta {lq[0]:.3f}, "
            f"gm {lq[1]:.2f} ({row['wall_s']:.0f} s)")
        write_json(out / f"tuning_yaw_study{tag}.json", study)      # after every row
    table = format_yaw_table(study)
    atomic_write_text(out / f"tuning_yaw_study{tag}.md", table + "\n")
    return {"table": table, "study": study}


def format_yaw_table(study: dict) -> str:
    """Markdown table of :func:`yaw_study`."""
    import math

    def f(x, fmt):
        return "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) \
            else format(x, fmt)

    lines = [f"Compound (7 gains), Gauss-Newton, {study['max_evals']} evaluations on "
             f"{study['horizon_s']:g} s (ideal sensors); evaluated on "
             f"{study['eval_duration_s']:g} s of the paper motion (nominal plant, prototype "
             "sensors, from t = 1 s); yaw damping and gain margin of the linearised loop at "
             "home.", "",
             "| tuned with | tuning loss | mean z_c (rad) | peak z_c (rad) | RMS yaw-rate error "
             "(rad/s) | peak leg force (N) | yaw damping ratio | gain margin | feasible |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---|"]
    for label, r in study["rows"].items():
        if r.get("error"):
            lines.append(f"| {label} | {r['error']} | | | | | | | |")
            continue
        if r.get("diverged"):
            lines.append(f"| {label} | diverged | | | | | | | |")
            continue
        feas = r.get("feasibility")
        lines.append(f"| {label} | {f(r.get('best_loss'), '.4g')} | {f(r['zc_mean'], '.3e')} | "
                     f"{f(r['zc_peak'], '.3e')} | {f(r['yaw_rate_rms'], '.3e')} | "
                     f"{f(r['force_peak'], '.0f')} | {f(r['yaw_damping'], '.3f')} | "
                     f"{f(r['gain_margin'], '.2f')} | "
                     f"{'' if feas is None else ('yes' if feas['feasible'] else 'NO')} |")
    return "\n".join(lines)


# ------------------------------------------------------------------------- methods benchmark

# The four problems of ``python -m tuning.compare methods`` (name: make_problem arguments; the
# horizon is set by the study). "rich" is the 50+-parameter controller family. bound_factor:
# every positive free gain bounded to [hand-set / f, hand-set x f] (tuning.params
# hand_set_bounds, the rule ``ups3s tune``'s yaw default uses), because unbounded the tuners
# drove K2, C and K1 to 1e-300..1e-17 on these three problems (docs/tuning.md), a controller
# that a gains file refuses; the signed entries (h_v, the network weights of the rich family)
# stay unbounded: 0 or either sign is a valid value of each. PID is left unbounded like
# ``ups3s tune``'s PID (its tuned kp, ki stay near the hand-set values).
RICH_CONTROLLER = "compound_ff"
ROBUST_SAMPLES = 16
ROBUST_CVAR_ALPHA = 0.25
METHOD_PROBLEMS = {
    "compound": dict(controller="compound", sensors="ideal", bound_factor=BOUND_FACTOR),
    "pid": dict(controller="pid", sensors="ideal"),
    # forward mode: one compiled Jacobian program serves L-BFGS and Gauss-Newton; reverse mode
    # compiled > 15 min for this controller on the loaded 2-core machine
    "rich": dict(controller=RICH_CONTROLLER, sensors="ideal", grad_mode="forward",
                 bound_factor=BOUND_FACTOR),
    "robust": dict(controller="compound", sensors="ideal", n_plant_samples=ROBUST_SAMPLES,
                   bound_factor=BOUND_FACTOR),
    # the robust problem trained on its tail: each batch's loss is the mean of its worst
    # quarter (risk "cvar", tuning/problem.py aggregate_terms) instead of the batch mean, since
    # the held-out score is a 95th percentile (docs/tuning.md, issue 16 (iv)); same plants,
    # bounds, batch and held-out scoring as "robust" (Gauss-Newton needs risk "mean")
    "robust-cvar": dict(controller="compound", sensors="ideal", n_plant_samples=ROBUST_SAMPLES,
                        bound_factor=BOUND_FACTOR, risk="cvar", cvar_alpha=ROBUST_CVAR_ALPHA),
    # ... and on the geometric mean of each batch (risk "geomean"): the per-plant loss is
    # heavy-tailed (48 plants at the hand-set gains: mean 193, median 66), and on the straight
    # line from batch-mean Adam's point to tail-trained CMA-ES's the 48-plant mean rises
    # (33.6 -> 56.5) while the geometric mean, the median and the plants' 95th percentile of
    # mean z_c fall (docs/tuning.md, "(iv) robust")
    "robust-geomean": dict(controller="compound", sensors="ideal",
                           n_plant_samples=ROBUST_SAMPLES, bound_factor=BOUND_FACTOR,
                           risk="geomean"),
    # ... and over a 4 s horizon (twice the study's 2 s; "horizon" overrides the study's):
    # on the 48-plant third set, the straight line from batch-mean Adam's point to
    # tail-trained CMA-ES's is almost flat in the 2 s batch-mean loss (33.6 -> 34.0 -> 30.2)
    # but falls 6x over 4 s (479 -> 80) and 4x over 10 s (2019 -> 515): what separates them
    # builds up after 2 s, where the 2 s loss cannot see it (docs/tuning.md, "(iv) robust")
    "robust-4s": dict(controller="compound", sensors="ideal", n_plant_samples=ROBUST_SAMPLES,
                      bound_factor=BOUND_FACTOR, horizon=4.0),
    # ... and over 3 s: more steps in the budget than over 4 s (Adam: 35 steps over 4 s, ~65
    # over 2 s), seeing part of what builds up after 2 s
    "robust-3s": dict(controller="compound", sensors="ideal", n_plant_samples=ROBUST_SAMPLES,
                      bound_factor=BOUND_FACTOR, horizon=3.0),
    # ... and on the tail over 3 s: CMA-ES's best objective over 2 s (the CVaR) at the horizon
    # where Adam did best, so that CMA-ES has its best settings there too
    "robust-3s-cvar": dict(controller="compound", sensors="ideal",
                           n_plant_samples=ROBUST_SAMPLES, bound_factor=BOUND_FACTOR,
                           horizon=3.0, risk="cvar", cvar_alpha=ROBUST_CVAR_ALPHA),
    # ... and over 3 s with reverse-mode gradients: since the tick checkpoint saves the stage
    # states (docs/performance.md), value_and_grad of this batch of 16 costs 1.16 s against
    # jacfwd's 2.43 s over the 7 gains (same loss, gradients 4e-11 apart), so Adam gets about
    # twice the steps in the same wall time; "auto" would pick forward mode for 7 gains
    "robust-3s-reverse": dict(controller="compound", sensors="ideal",
                              n_plant_samples=ROBUST_SAMPLES, bound_factor=BOUND_FACTOR,
                              horizon=3.0, grad_mode="reverse"),
    # ... and on each batch's mean without its worst plant (risk "trimmed", 1 of 16): on the
    # 256 held-out plants every tuned set puts a few per cent of the plants (soft oil, E' 2-3e8
    # Pa, with a heavy payload, 1.5-2x) in a regime 2-4x worse than the rest, at 2 and at 8
    # substeps alike; the 95th percentile is low where that group stays under 5 % and the
    # rest is low, which the batch mean, weighing the group ~10x per plant, does not reward
    # (docs/tuning.md, "(iv) robust")
    "robust-3s-reverse-trim": dict(controller="compound", sensors="ideal",
                                   n_plant_samples=ROBUST_SAMPLES, bound_factor=BOUND_FACTOR,
                                   horizon=3.0, grad_mode="reverse", risk="trimmed",
                                   cvar_alpha=1.0 / ROBUST_SAMPLES),
    # ... and on the held-out score's window: the loss from t = 1 s (the scoring's window)
    # instead of 0.2 s, so that the first second's transient (the plant starts at rest against
    # the sample's external torque step), which the score ignores, does not weigh in
    "robust-3s-reverse-w1": dict(controller="compound", sensors="ideal",
                                 n_plant_samples=ROBUST_SAMPLES, bound_factor=BOUND_FACTOR,
                                 horizon=3.0, grad_mode="reverse",
                                 loss=LossConfig(t_start=1.0)),
}


def method_problem(pname: str, horizon: float = 2.0, n_plant_samples: int | None = None):
    """The TuningProblem ``pname`` of :data:`METHOD_PROBLEMS` over ``horizon`` s (or its own
    ``horizon`` where it has one; the bounds of its ``bound_factor``; ``n_plant_samples``
    overrides the robust problem's batch)."""
    from ups3s_jax.control import get_controller

    from .params import GainSpace, hand_set_bounds
    from .problem import make_problem

    spec = dict(METHOD_PROBLEMS[pname])
    spec.setdefault("grad_mode", "auto")
    factor = spec.pop("bound_factor", None)
    horizon = spec.pop("horizon", horizon)
    if n_plant_samples is not None and spec.get("n_plant_samples"):
        spec["n_plant_samples"] = int(n_plant_samples)
    if factor:
        ctrl = get_controller(spec["controller"])
        start = GainSpace(ctrl.default_gains(), controller_name=ctrl.name)
        spec["bounds"] = hand_set_bounds(start.positive_start(), factor)
    return make_problem(horizon=horizon, **spec)


START_SIGMA = 0.5


def perturbed_start(space, index: int, sigma: float = START_SIGMA):
    """Start ``index`` of the methods benchmark (theta (n,)): 0 is the hand-set start; k > 0
    multiplies every free entry's hand-set value by its own log-normal factor exp(sigma z), z ~
    N(0, 1) drawn by numpy's generator seeded with k (signs kept, zeros stay zero), then moves
    it inside its bounds (by 0.1 % of the box's log width, or of its width) if it fell out."""
    import math

    import numpy as np

    if index == 0:
        return np.asarray(space.theta0, float)
    z = np.random.default_rng(int(index)).standard_normal(space.size)
    d = space.describe(space.theta0)
    out = {}
    for e, zi in zip(space.entries, z):
        v = d[e.name] * math.exp(sigma * zi)
        if e.lo is not None:
            if e.kind == "log":
                w = 1e-3 * math.log(e.hi / e.lo)
                v = min(max(v, e.lo * math.exp(w)), e.hi * math.exp(-w))
            else:
                w = 1e-3 * (e.hi - e.lo)
                v = min(max(v, e.lo + w), e.hi - w)
        out[e.name] = v
    return _theta_from_described(space, out)


def _method_values():
    from .methods import CMAES, LBFGS, Adam, GaussNewton, NelderMead

    return {"adam": Adam(), "lbfgs": LBFGS(), "gauss-newton": GaussNewton(),
            # without the Broyden updates that GaussNewton() makes from 16 parameters on
            "gauss-newton-plain": GaussNewton(broyden=0),
            "gauss-newton-b10": GaussNewton(broyden=10), "gauss-newton-b20": GaussNewton(broyden=20),
            "nelder-mead": NelderMead(), "cma-es": CMAES(),
            # twice the learning rate (robust problem: Adam's seeds agreed within 2 % at 0.1)
            "adam-lr0.2": Adam(learning_rate=0.2),
            # stochastic problems: a fresh batch of plant samples per Jacobian
            "gauss-newton-resample": GaussNewton(resample=True),
            # ... and sample averaging across iterations: the models of the ~20 latest batches
            # aggregated, each trial judged on a batch of its own (GaussNewton.aggregate)
            "gauss-newton-avg": GaussNewton(resample=True, aggregate=0.95, max_step=1.0),
            # 4 damping values per Jacobian as one batch of trial rollouts
            "gauss-newton-4": GaussNewton(trials=4),
            # a failed batch (an unresolved sample) sends Adam back to the last resolved point
            # with half the step instead of redrawing where it failed (Adam.on_failure; at lr
            # 0.2 over 3 s with reverse mode two seeds spent 36 and 57 of 103 steps failing)
            "adam-retreat": Adam(on_failure="retreat"),
            "adam-lr0.2-retreat": Adam(learning_rate=0.2, on_failure="retreat"),
            "adam-lr0.3-retreat": Adam(learning_rate=0.3, on_failure="retreat"),
            # a failed batch computed again at 8 RK4 substeps (same plants), the held-out
            # scoring's refinement: skipping it would keep only the batches whose plants all
            # resolved, i.e. drop the hard plants where they stop resolving (Adam.refine_substeps)
            "adam-refine": Adam(refine_substeps=8),
            "adam-lr0.2-refine": Adam(learning_rate=0.2, refine_substeps=8),
            # ... returning the mean of the last half's resolved iterates (Adam.average): on
            # 256 held-out plants the tail average of the 5 final runs above had a third of the
            # final iterates' spread; this row measures it as a configuration chosen beforehand
            "adam-lr0.2-refine-avg0.5": Adam(learning_rate=0.2, refine_substeps=8, average=0.5),
            # CMA-ES with a larger population (cma's default for 7 parameters is 9)
            "cma-es-pop16": CMAES(popsize=16)}


def _row_key(run: dict) -> str:
    """The table row of a stored run: its method, plus " start K" for a start other than 0."""
    return run["method"] + (f" start {run['start']}" if run.get("start") else "")


def _row_keys(runs, order=()) -> list:
    """Row keys of ``runs`` in ``order`` first, then in the order the runs came."""
    keys = [k for k in order if any(_row_key(r) == k for r in runs)]
    for r in runs:
        if _row_key(r) not in keys:
            keys.append(_row_key(r))
    return keys


def _run_label(run: dict) -> str:
    """A stored run's label in held-out tables and gains files ("cma-es seed 1 start 2")."""
    return (f"{run['method']} seed {run['seed']}"
            + (f" start {run['start']}" if run.get("start") else ""))


def _bounds_of(space) -> dict:
    return {e.name: [e.lo, e.hi] for e in space.entries if e.lo is not None}


def _load() -> float:
    import os

    return os.getloadavg()[0]


def _require_float64(what: str):
    """RuntimeError unless JAX runs in float64: the stored gains go through the gain space's
    jnp transform, which in float32 would round every written gain to ~7 digits (and change
    its digest) without a word."""
    if not jax.config.jax_enable_x64:
        raise RuntimeError(f"{what} needs float64: call jax.config.update('jax_enable_x64', "
                           "True) first (in float32 every stored gain would be rounded to "
                           "~7 digits)")


def save_run_gains(path, problem, runs, held_out: dict | None = None) -> pathlib.Path:
    """A gains file (ups3s_jax.control.save_gains, which validates every set) holding the tuned
    gains of every ok run of one problem of the methods benchmark as candidates (labels
    :func:`_run_label`), the lowest-loss run recommended (with ``held_out`` scores: the lowest
    held-out 95th percentile). Float64 only (:func:`_require_float64`)."""
    import jax.numpy as jnp

    _require_float64("save_run_gains")

    ok = [r for r in runs if r["status"] == "ok" and r["best_loss"] is not None]
    if not ok:
        return None
    cands = {_run_label(r): problem.space.to_gains(
        jnp.asarray(_theta_from_described(problem.space, r["gains"]))) for r in ok}
    scored = [r for r in ok if held_out and _run_label(r) in held_out]
    best = _run_label(min(scored, key=lambda r: held_out[_run_label(r)]["p95"]) if scored
                      else min(ok, key=lambda r: r["best_loss"]))
    return save_gains(path, problem.controller, cands[best], candidates=cands,
                      recommended=best)


def _curve(res, points: int = 200):
    """(elapsed_s, best_loss) downsampled to at most ``points`` (JSON-able lists)."""
    import numpy as np

    t = np.asarray(res.history["elapsed_s"], float)
    b = np.asarray(res.history["best_loss"], float)
    if t.size > points:
        idx = np.unique(np.linspace(0, t.size - 1, points).astype(int))
        t, b = t[idx], b[idx]
    return t.tolist(), b.tolist()


def _time_to(res, level: float) -> float:
    """Wall seconds (compile excluded) at which the best loss first reached ``level`` (inf:
    never)."""
    import math

    import numpy as np

    b = np.asarray(res.history["best_loss"], float)
    hit = np.flatnonzero(b <= level)
    return float(res.history["elapsed_s"][hit[0]]) if hit.size else math.inf


def methods_study(problems=("compound", "pid", "rich", "robust"), methods=None,
                  budget_s: float = 120.0, seeds: int = 3, horizon: float = 2.0,
                  validation: int = 16, eval_duration: float = 10.0,
                  out="benchmarks/results", log=print, budgets: dict | None = None,
                  cma_sigma0: dict | None = None, starts: int = 1,
                  start_sigma: float = START_SIGMA, robust_samples: int | None = None,
                  start_indices=None) -> dict:
    """Every method on every problem at equal wall time (``budget_s`` per run, compile
    excluded and reported; ``budgets`` {problem: s} overrides per problem). Stochastic runs
    (CMA-ES everywhere; every method on the robust problem, whose plant draws depend on the
    seed) are repeated over ``seeds`` seeds: median and spread. Writes
    ``tuning_methods.md``, ``.json`` and ``.png`` in ``out``. Held-out scoring: the robust
    problem's final gains on ``validation`` fixed plant samples over ``eval_duration`` s
    (mean, 95th percentile); the rich controller against the 7-gain compound one on the
    ``eval_duration`` s paper motion (tuning.report.evaluate: nominal plant, prototype
    sensors). ``cma_sigma0`` {problem: sigma0}: CMA-ES's initial step there (its best setting
    differs with the dimension: docs/tuning.md). ``starts``: every method also runs (one seed)
    from starts 1 .. starts - 1 (rows "METHOD start K"; ``start_indices``: run exactly these
    starts, 0 = the hand-set one with its seeds). Start k is :func:`perturbed_start` (sigma
    ``start_sigma``) of draw k, or, if that start's rollout is not a trusted finite one (no
    method can move from it), of draw k + 1000, k + 2000, ... (the draws used and their
    start losses are stored in the study's ``start_draws``). ``robust_samples``: the robust problem's batch (default ``ROBUST_SAMPLES``).
    Each problem's tuned gains (every run, the best one recommended) are written as a gains
    file, ``tuning_methods_<problem>_gains.json`` (which validates them)."""
    import dataclasses
    import math

    import jax.numpy as jnp
    import numpy as np

    from .methods import CMAES, Evaluator, tune
    from .problem import make_problem
    from .report import evaluate, robust_comparison, write_json
    from .robust import validation_plants

    methods = methods or list(_method_values())
    values = _method_values()
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    study = {"budget_s": budget_s, "budgets": budgets or {}, "seeds": seeds,
             "horizon_s": horizon, "starts": starts, "start_sigma": start_sigma,
             "problems": {}}
    best_gains = {}
    for pname in problems:
        problem = method_problem(pname, horizon, robust_samples)
        budget = (budgets or {}).get(pname, budget_s)
        programs: dict = {}
        runs = []
        stochastic_problem = problem.n_plant_samples > 0
        indices = list(range(starts)) if start_indices is None else list(start_indices)
        thetas = {0: np.asarray(problem.space.theta0, float)}
        draws = {}
        if any(k > 0 for k in indices):
            probe = Evaluator(problem, programs=programs)   # compiles the shared "f" program
            for k in (k for k in indices if k > 0):
                for j in range(20):
                    th = perturbed_start(problem.space, k + 1000 * j, start_sigma)
                    v = probe.f(th)
                    if math.isfinite(v):
                        break
                thetas[k] = th
                draws[k] = {"draw": k + 1000 * j, "start_loss": v, "rejected_draws": j}
                log(f"{pname}: start {k} = draw {k + 1000 * j} (sigma {start_sigma:g}), "
                    f"start loss {v:.4g}, {j} draws rejected")
        for mname in methods:
            method = values[mname]
            if isinstance(method, CMAES) and pname in (cma_sigma0 or {}):
                # a step other than the default is part of the row's name, so that rows of
                # a settings search stay apart when studies are merged
                method = dataclasses.replace(method, sigma0=float(cma_sigma0[pname]))
                if method.sigma0 != CMAES().sigma0:
                    mname = f"{mname} sigma0 {method.sigma0:g}"
            if stochastic_problem and mname in ("lbfgs", "nelder-mead"):
                continue        # their fixed-batch (SAA) runs are left out to fit the time
            n_seeds = seeds if (method.stochastic or stochastic_problem) else 1
            for start, seed in ([(0, sd) for sd in range(n_seeds)] if 0 in indices else []) + [
                    (k, 0) for k in indices if k > 0]:
                t0 = time.perf_counter()
                label = f"{mname} seed {seed}" + (f" start {start}" if start else "")
                try:
                    res = tune(problem, method, max_time_s=budget, seed=seed,
                               programs=programs,
                               theta0=thetas[start])
                except Exception as err:       # one broken run must not lose the study
                    log(f"{pname:9s} {label}: raised {err!r}; left out")
                    continue
                wall = time.perf_counter() - t0
                t, b = _curve(res)
                run = {"method": mname, "method_value": repr(method), "seed": seed,
                       "start": start,
                       "best_loss": res.best_loss,
                       "start_loss": res.start_loss, "n_evals": res.n_evals,
                       "n_failed": res.n_failed, "stop_reason": res.stop_reason,
                       "compile_s": res.compile_s, "wall_s": wall,
                       "tuning_s": float(res.history["elapsed_s"][-1])
                       if res.n_evals else 0.0, "status": res.status,

                       "gains": problem.space.describe(res.best_theta), "curve": [t, b],
                       "terms": res.terms}
                runs.append((run, res))
                # the other points the run offers (Adam on a stochastic problem: its final
                # theta and tail averages of its iterates) as rows of their own, "METHOD
                # [LABEL]", same run, same budget: a paired comparison of what to return
                for alt, th in res.alternatives.items():
                    if np.array_equal(np.asarray(th, float), res.best_theta):
                        continue
                    alt_res = dataclasses.replace(
                        res, best_theta=np.asarray(th, float),
                        best_gains=problem.space.to_gains(jnp.asarray(th)))
                    runs.append(({**run, "method": f"{mname} [{alt}]", "derived_from": label,
                                  "gains": problem.space.describe(alt_res.best_theta)},
                                 alt_res))
                log(f"{time.strftime('%H:%M:%S')} load {_load():.2f} {pname:9s} {label}: "
                    f"best {res.best_loss:.5g} "
                    f"(start {res.start_loss:.4g}), {res.n_evals} evals, {res.n_failed} "
                    f"failed, {run['tuning_s']:.0f} s + compile "
                    f"{sum(res.compile_s.values()):.0f} s; {res.stop_reason}")
        finite = [r["best_loss"] for r, _ in runs if math.isfinite(r["best_loss"])]
        best_any = min(finite) if finite else math.nan
        rows = []
        for key in _row_keys([r for r, _ in runs]):
            mine = [(r, res) for r, res in runs if _row_key(r) == key]
            mname = mine[0][0]["method"]
            losses = np.array([r["best_loss"] for r, _ in mine], float)
            t1 = np.array([_time_to(res, best_any * 1.01) for _, res in mine])
            rows.append({"method": key, "n_runs": len(mine),
                         "median": float(np.median(losses)), "min": float(np.min(losses)),
                         "max": float(np.max(losses)),
                         "evals_median": float(np.median([r["n_evals"] for r, _ in mine])),
                         "failed_median": float(np.median([r["n_failed"] for r, _ in mine])),
                         "time_to_1pct_median_s": float(np.median(t1)),
                         "compile_s": sum(v[2] for k, v in programs.items()
                                          if _program_of(mname, k))})
        entry = {"budget_s": budget, "free": problem.space.names,
                 "n_free": problem.space.size, "bounds": _bounds_of(problem.space),
                 "n_plant_samples": problem.n_plant_samples, "start_draws": draws,
                 "horizon_s": problem.horizon,
                 "grad_mode": problem.effective_grad_mode, "best_any": best_any,
                 "compile_s": {k: v[2] for k, v in programs.items()}, "rows": rows,
                 "runs": [r for r, _ in runs]}
        # held-out scoring
        if stochastic_problem:
            ev = make_problem(problem.controller, horizon=eval_duration, space=problem.space,
                              sensors="ideal")
            plants = validation_plants(validation, ev.nominal)
            cands = {"hand-set": problem.controller.default_gains()}
            for r, res in runs:
                if res.ok:
                    cands[_run_label(r)] = res.best_gains
            stats = robust_comparison(ev, cands, plants)
            for st in stats.values():
                st.pop("per_sample", None)
            entry["held_out"] = stats
            for row in rows:
                mine = [stats[_run_label(r)] for r, _ in runs
                        if _row_key(r) == row["method"] and _run_label(r) in stats]
                row["held_out_p95_median"] = float(np.median([v["p95"] for v in mine]))
                row["held_out_mean_median"] = float(np.median([v["mean"] for v in mine]))
        else:
            ok = [(r, res) for r, res in runs if res.ok]
            if ok:
                r, res = min(ok, key=lambda x: x[0]["best_loss"])
                best_gains[pname] = (problem.controller, res.best_gains, r["method"])
        study["problems"][pname] = entry
        save_run_gains(out / f"tuning_methods_{pname}_gains.json", problem, entry["runs"],
                       entry.get("held_out"))
        write_json(out / "tuning_methods.json", study)
        log(format_methods_table({pname: entry}))
    # rich vs compound on the 10 s evaluation
    if "rich" in best_gains and "compound" in best_gains:
        ev_rows = {}
        for pname in ("compound", "rich"):
            ctrl, gains, mname = best_gains[pname]
            for label, g in (("hand-set", ctrl.default_gains()), (f"tuned ({mname})", gains)):
                _, row = evaluate(ctrl, g, eval_duration)
                ev_rows[f"{ctrl.name} {label}"] = row
        study["rich_vs_compound"] = ev_rows
    write_json(out / "tuning_methods.json", study)
    table = format_methods_table(study["problems"], study.get("rich_vs_compound"),
                                 eval_duration)
    (out / "tuning_methods.md").write_text(table + "\n")
    save_figure(plot_methods(study), out / "tuning_methods.png", 110, bbox_inches=None)
    return {"table": table, "study": study}


def _theta_from_described(space, described: dict):
    """theta (n,) from ``GainSpace.describe`` values (gain units) as stored in the study JSON."""
    import numpy as np

    def inv(e, v):
        # a log-space gain stored as 0.0 underflowed exp(theta) (theta < -745, unbounded
        # tuning drove it there): map it to exp(-700) ~ 1e-304, the same gain for the loop,
        # which the gains check (> 0) accepts and XLA does not flush to zero
        if e.kind == "log" and v == 0.0:
            return -700.0
        return space._inverse(e, v)

    return np.asarray([inv(e, float(described[e.name])) for e in space.entries])


def rich_vs_compound(study: dict, eval_duration: float = 10.0, horizon: float = 2.0) -> dict:
    """The best-loss run of the "compound" and the "rich" problems of ``study`` (and their
    hand-set gains; for the rich problem also the best run from each other start) on the
    ``eval_duration`` s paper motion (tuning.report.evaluate: nominal plant, prototype
    sensors): {label: row}."""
    import jax.numpy as jnp

    from .report import evaluate

    rows = {}
    for pname in ("compound", "rich"):
        e = study["problems"][pname]
        ok = [r for r in e["runs"] if r["status"] == "ok" and r["best_loss"] is not None]
        best = [min(ok, key=lambda r: r["best_loss"])]
        if pname == "rich":
            for k in sorted({r.get("start", 0) for r in ok} - {best[0].get("start", 0)}):
                best.append(min((r for r in ok if r.get("start", 0) == k),
                                key=lambda r: r["best_loss"]))
        problem = method_problem(pname, horizon)
        ctrl = problem.controller
        cands = [("hand-set", ctrl.default_gains())]
        for b in best:
            theta = _theta_from_described(problem.space, b["gains"])
            where = f", start {b['start']}" if b.get("start") else ""
            cands.append((f"tuned ({b['method']}, seed {b['seed']}{where})",
                          problem.space.to_gains(jnp.asarray(theta))))
        for label, g in cands:
            _, row = evaluate(ctrl, g, eval_duration)
            rows[f"{ctrl.name} {label}"] = row
    return rows


def merge_studies(paths, out="benchmarks/results", eval_duration: float = 10.0,
                  replace=(), note: str = "") -> dict:
    """Merge study JSONs written by :func:`methods_study` (e.g. problems run in separate
    processes), add the rich-vs-compound evaluation when both are there, and write
    tuning_methods.md / .json / .png in ``out``. ``replace``: (problem, method, path) triples:
    that method's runs on that problem from the study at path (:func:`replace_method_runs`).
    ``note``: a paragraph put above the tables (and stored as the study's "note"), e.g. which
    problems were rerun when and at what load."""
    from .report import write_json

    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    study = None
    stale = False           # a later study replaced the compound or rich runs
    for path in paths:
        s = json.loads(pathlib.Path(path).read_text())
        if study is None:
            study = s
        else:
            study["problems"].update(s["problems"])
            stale |= bool({"compound", "rich"} & set(s["problems"]))
    for problem, method, path in replace:
        replace_method_runs(study, json.loads(pathlib.Path(path).read_text()), problem, method)
        stale |= problem in ("compound", "rich")
    if {"compound", "rich"} <= set(study["problems"]) and (stale
                                                          or not study.get("rich_vs_compound")):
        study["rich_vs_compound"] = rich_vs_compound(study, eval_duration,
                                                     study.get("horizon_s", 2.0))
    if note:
        study["note"] = note
    for pname, e in study["problems"].items():
        save_run_gains(out / f"tuning_methods_{pname}_gains.json",
                       method_problem(pname, study.get("horizon_s", 2.0),
                                      e.get("n_plant_samples")), e["runs"], e.get("held_out"))
    write_json(out / "tuning_methods.json", study)
    table = format_methods_table(study["problems"], study.get("rich_vs_compound"),
                                 eval_duration)
    if study.get("note"):
        table = study["note"] + "\n\n" + table
    (out / "tuning_methods.md").write_text(table + "\n")
    save_figure(plot_methods(study), out / "tuning_methods.png", 110, bbox_inches=None)
    return {"table": table, "study": study}


def rescore_held_out(study_path="benchmarks/results/tuning_methods.json", problems=None,
                     validation: int = 256, eval_duration: float = 10.0,
                     out="benchmarks/results", log=print) -> dict:
    """Score every stored run of the study's stochastic (robust) problems on a larger held-out
    set: the same fixed draw as :func:`methods_study`'s scoring (``validation_plants``), with
    ``validation`` plants over ``eval_duration`` s, and the same statistics
    (``robust_comparison``: per-plant mean z_c from 1 s, 95th percentile, refinement of the
    samples the step may not resolve).

    Why: the methods benchmark scores on 16 plants by default, where the 95th percentile is
    (by linear interpolation, index 0.95 x 15 = 14.25) the second-worst plant plus a quarter of
    the gap to the worst, so one plant moves a row. Writes (and resumes from)
    ``tuning_methods_rescore_<validation>.json`` in ``out``: each run's statistics under
    "problem: label", written as each is done, so an interrupted rescore keeps what it scored;
    a label already there is not scored again. Also writes the markdown table (per problem and
    method: median [min, max] over seeds of the held-out p95 and mean z_c).
    Returns {"table", "scores"}."""
    from ups3s_jax.control import get_controller

    from .problem import make_problem
    from .report import robust_comparison, write_json
    from .robust import validation_plants

    _require_float64("rescore_held_out")
    study = json.loads(pathlib.Path(study_path).read_text())
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"tuning_methods_rescore_{validation}.json"
    store = (json.loads(path.read_text()) if path.exists()
             else {"study": str(study_path), "validation": validation,
                   "eval_duration_s": eval_duration, "scores": {}})
    if store["validation"] != validation or store["eval_duration_s"] != eval_duration:
        raise ValueError(f"{path} holds validation={store['validation']}, eval_duration_s="
                         f"{store['eval_duration_s']}; asked validation={validation}, "
                         f"eval_duration={eval_duration}")
    names = [p for p, e in study["problems"].items()
             if e.get("n_plant_samples") and (problems is None or p in problems)]
    if problems is not None:
        unknown = sorted(set(problems) - set(names))
        if unknown:
            raise ValueError(f"problems {unknown}: not stochastic problems of {study_path} "
                             f"(allowed: {[p for p, e in study['problems'].items() if e.get('n_plant_samples')]})")
    by_controller: dict = {}
    for pname in names:
        problem = method_problem(pname, study.get("horizon_s", 2.0),
                                 study["problems"][pname].get("n_plant_samples"))
        ctrl = problem.controller
        group = by_controller.setdefault(ctrl.name, {"space": problem.space, "cands": {}})
        group["cands"][f"{ctrl.name}: hand-set"] = ctrl.default_gains()
        for r in study["problems"][pname]["runs"]:
            if r["status"] == "ok" and r.get("gains"):
                theta = _theta_from_described(problem.space, r["gains"])
                group["cands"][f"{pname}: {_run_label(r)}"] = problem.space.to_gains(theta)
    scores = store["scores"]
    for cname, group in by_controller.items():
        # a stored score counts only for the same gains (a study's runs can be replaced)
        pending = {k: v for k, v in group["cands"].items()
                   if scores.get(k, {}).get("gains_digest") != _gains_digest(v)}
        if not pending:
            continue
        ev = make_problem(get_controller(cname), horizon=eval_duration, space=group["space"],
                          sensors="ideal")
        plants = validation_plants(validation, ev.nominal)

        def keep(label, st):
            st = dict(st)
            st.pop("per_sample", None)
            st["gains_digest"] = _gains_digest(pending[label])
            scores[label] = st
            write_json(path, store)
            log(f"{label}: p95 {st['p95']:.3e}, mean {st['mean']:.3e}, "
                f"diverged {st['n_diverged']}/{st['n']}, refined {st['n_refined']}")

        robust_comparison(ev, pending, plants, on_result=keep)
    scored = [p for p, e in study["problems"].items() if e.get("n_plant_samples") and any(
        k.startswith(f"{p}: ") for k in scores)]
    table = format_rescore_table(study, store, scored)
    (out / f"tuning_methods_rescore_{validation}.md").write_text(table + "\n")
    return {"table": table, "scores": scores}


def _gains_digest(gains) -> str:
    """A short digest of a gain set's values (float64 bytes of every leaf)."""
    import hashlib

    import numpy as np

    h = hashlib.sha1()
    for leaf in jax.tree.leaves(gains):
        h.update(np.asarray(leaf, np.float64).tobytes())
    return h.hexdigest()[:16]


def format_rescore_table(study: dict, store: dict, names) -> str:
    """Markdown: per problem and method row, median [min, max] over the stored runs of the
    held-out p95 and mean z_c on the rescore's plants, beside the 16-plant figures."""
    import numpy as np

    scores, n = store["scores"], store["validation"]
    lines = [f"Held-out scores on {n} plants over {store['eval_duration_s']:g} s (per-plant mean "
             "z_c from 1 s; median [min, max] over each row's runs); the 16-plant p95 is the "
             "methods benchmark's own scoring.\n",
             f"| problem | method | runs | p95 ({n} plants) | mean z_c ({n} plants) | "
             "p95 (16 plants) | diverged |",
             "|---|---|---:|---|---|---:|---:|"]

    def span(v):
        return f"{np.median(v):.3e} [{np.min(v):.3e}, {np.max(v):.3e}]" if v else "-"

    hands = {k: v for k, v in scores.items() if k.endswith(": hand-set")}
    for k, v in hands.items():
        lines.append(f"| {k.split(':')[0]} | hand-set | 1 | {v['p95']:.3e} | {v['mean']:.3e} "
                     f"| - | {v['n_diverged']} |")
    for pname in names:
        e = study["problems"][pname]
        held = e.get("held_out", {})
        for key in _row_keys(e["runs"]):
            mine = [r for r in e["runs"] if _row_key(r) == key]
            st = [scores[f"{pname}: {_run_label(r)}"] for r in mine
                  if f"{pname}: {_run_label(r)}" in scores]
            if not st:
                continue
            old = [held[_run_label(r)]["p95"] for r in mine if _run_label(r) in held]
            lines.append(f"| {pname} | {key} | {len(st)} | {span([s['p95'] for s in st])} | "
                         f"{span([s['mean'] for s in st])} | "
                         f"{np.median(old):.3e} | {sum(s['n_diverged'] for s in st)} |"
                         if old else
                         f"| {pname} | {key} | {len(st)} | {span([s['p95'] for s in st])} | "
                         f"{span([s['mean'] for s in st])} | - | "
                         f"{sum(s['n_diverged'] for s in st)} |")
    return "\n".join(lines)


def _rows_from_runs(entry: dict, methods) -> list:
    """The table rows of a study entry recomputed from its stored runs (the time to within 1 %
    of the best from each run's stored, downsampled curve)."""
    import math

    import numpy as np

    runs = entry["runs"]
    finite = [r["best_loss"] for r in runs
              if r["best_loss"] is not None and math.isfinite(r["best_loss"])]
    best_any = min(finite) if finite else math.nan
    entry["best_any"] = best_any
    rows = []
    old = {r["method"]: r for r in entry["rows"]}
    held = entry.get("held_out")
    for key in _row_keys(runs, methods):
        mine = [r for r in runs if _row_key(r) == key]
        mname = mine[0]["method"]
        losses = np.array([math.inf if r["best_loss"] is None else r["best_loss"]
                           for r in mine], float)

        def t1(r):
            t, b = (np.asarray(x, float) for x in r["curve"])
            hit = np.flatnonzero(np.nan_to_num(b, nan=math.inf) <= best_any * 1.01)
            return float(t[hit[0]]) if hit.size else math.inf

        row = {"method": key, "n_runs": len(mine), "median": float(np.median(losses)),
               "min": float(np.min(losses)), "max": float(np.max(losses)),
               "evals_median": float(np.median([r["n_evals"] for r in mine])),
               "failed_median": float(np.median([r["n_failed"] for r in mine])),
               "time_to_1pct_median_s": float(np.median([t1(r) for r in mine])),
               "compile_s": old.get(key, old.get(mname, {})).get("compile_s", math.nan)}
        scored = [held[_run_label(r)] for r in mine if held and _run_label(r) in held]
        if scored:
            row["held_out_p95_median"] = float(np.median([v["p95"] for v in scored]))
            row["held_out_mean_median"] = float(np.median([v["mean"] for v in scored]))
        rows.append(row)
    return rows


def replace_method_runs(study: dict, other: dict, problem: str, method: str,
                        compile_s: float | None = None) -> dict:
    """``study`` with the runs of ``method`` on ``problem`` taken from ``other`` (a study of
    the same problem run again, e.g. after a fix to that method), rows recomputed.
    ``method``: a method name (its runs from every start) or "NAME@K" (its runs from start K
    only; 0: the hand-set start)."""
    name, _, start = method.partition("@")

    def sel(r):
        return r["method"] == name and (not start or r.get("start", 0) == int(start))

    e = study["problems"][problem]
    o = other["problems"][problem]
    new_runs = [r for r in o["runs"] if sel(r)]
    order = [r["method"] for r in e["rows"]]
    if "held_out" in e or "held_out" in o:      # the held-out scores travel with their runs
        gone = {_run_label(r) for r in e["runs"] if sel(r)}
        e["held_out"] = {**{k: v for k, v in e.get("held_out", {}).items() if k not in gone},
                         **{_run_label(r): o["held_out"][_run_label(r)] for r in new_runs
                            if _run_label(r) in o.get("held_out", {})}}
    if o.get("start_draws"):
        e.setdefault("start_draws", {}).update(
            {k: v for k, v in o["start_draws"].items() if not start or int(k) == int(start)})
    e["runs"] = [r for r in e["runs"] if not sel(r)] + new_runs
    new_keys = {_row_key(r) for r in new_runs}
    new_rows = {r["method"]: r for r in o["rows"] if r["method"] in new_keys}
    e["rows"] = _rows_from_runs(e, order)
    for r in e["rows"]:
        if r["method"] in new_rows:
            r["compile_s"] = new_rows[r["method"]]["compile_s"]
    e.setdefault("replaced", []).append(method)
    return study


def _program_of(method: str, program: str) -> bool:
    method = method.split(" [")[0]          # a derived row ("adam [tail-average 0.5]")
    if method.startswith("adam"):
        return program.startswith("adam")
    if method.startswith("cma-es"):
        return program.startswith("f_batch") or program == "f"
    return {
            "lbfgs": program in ("fg", "gn"),
            "gauss-newton": program in ("gn", "f", "r"),
            "gauss-newton-plain": program in ("gn", "f"),
            "gauss-newton-b10": program in ("gn", "f", "r"),
            "gauss-newton-b20": program in ("gn", "f", "r"),
            "gauss-newton-resample": program in ("gn", "f"),
            "gauss-newton-avg": program in ("gn", "f"),
            "gauss-newton-4": program in ("gn", "f", "f_batch4"),
            "nelder-mead": program == "f"}[method]


def format_methods_table(problems: dict, rich_vs_compound: dict | None = None,
                         eval_duration: float = 10.0) -> str:
    """Markdown: per problem, best loss (median [min, max] over runs) at equal wall time, the
    evaluations spent, the wall time to reach within 1 % of the best loss any run reached, and
    the compile time of the programs each method uses (not counted in the budget)."""
    import math

    def num(x):          # strict JSON writes a non-finite number as null
        return math.nan if x is None else x

    problems = {p: {**e, "best_any": num(e["best_any"]),
                    "rows": [{k: num(v) for k, v in r.items()} for r in e["rows"]]}
                for p, e in problems.items()}
    lines = []
    for pname, e in problems.items():
        lines.append(f"### {pname}: {e['n_free']} free parameters, {e['budget_s']:g} "
                     f"wall s per run (compile excluded), "
                     f"{e['grad_mode']}-mode gradients"
                     + (f", {e['horizon_s']:g} s horizon" if e.get("horizon_s") else "")
                     + "; best loss any run reached "
                     f"{e['best_any']:.5g}")
        lines.append("")
        held = any("held_out_p95_median" in r for r in e["rows"])
        lines.append("| method | runs | best loss, median [min, max] | evaluations | failed | "
                     "s to within 1 % of best | compile s |"
                     + (" held-out mean z_c | held-out p95 z_c |" if held else ""))
        lines.append("|---|---:|---|---:|---:|---:|---:|" + ("---:|---:|" if held else ""))
        for r in e["rows"]:
            t1 = r["time_to_1pct_median_s"]
            lines.append(f"| {r['method']} | {r['n_runs']} | {r['median']:.5g} "
                         f"[{r['min']:.5g}, {r['max']:.5g}] | {r['evals_median']:.0f} | "
                         f"{r['failed_median']:.0f} | "
                         f"{'never' if not math.isfinite(t1) else f'{t1:.1f}'} | "
                         f"{r['compile_s']:.0f} |"
                         + (f" {r.get('held_out_mean_median', math.nan):.3e} | "
                            f"{r.get('held_out_p95_median', math.nan):.3e} |" if held else ""))
        if "held_out" in e:
            hs = e["held_out"].get("hand-set")
            if hs:
                lines.append(f"| hand-set | | | | | | | {hs['mean']:.3e} | {hs['p95']:.3e} |")
        lines.append("")
    if rich_vs_compound:
        lines.append(f"### rich vs 7-gain compound: {eval_duration:g} s paper motion, nominal "
                     "plant, prototype sensors, from t = 1 s")
        lines.append("")
        lines.append("| controller | mean z_c (rad) | peak z_c (rad) | peak yaw error (rad) | "
                     "RMS yaw-rate error (rad/s) | peak leg force (N) |")
        lines.append("|---|---:|---:|---:|---:|---:|")
        for label, r in rich_vs_compound.items():
            if r.get("diverged"):
                lines.append(f"| {label} | diverged | | | | |")
                continue
            r = {k: num(v) for k, v in r.items()}
            lines.append(f"| {label} | {r['zc_mean']:.3e} | {r['zc_peak']:.3e} | "
                         f"{r['yaw_peak']:.3e} | {r['yaw_rate_rms']:.3e} | "
                         f"{r['force_peak']:.0f} |")
        lines.append("")
    return "\n".join(lines)


def plot_methods(study: dict):
    """A Figure of best loss so far against wall seconds (compile excluded), one panel per
    problem, one colour per method, one line per seed (dashed: a perturbed start); log y."""
    import numpy as np

    from ups3s_jax.plotting import subplots

    probs = study["problems"]
    fig, axes = subplots(1, max(len(probs), 1), figsize=(5 * max(len(probs), 1), 4),
                             squeeze=False)
    colours = {}
    for ax, (pname, e) in zip(axes[0], probs.items()):
        labelled = set()
        for run in e["runs"]:
            t, b = (np.asarray(x, float) for x in run["curve"])
            b = np.where(np.isfinite(b), b, np.nan)
            if not np.any(np.isfinite(b)):
                continue
            first = run["method"] not in labelled
            labelled.add(run["method"])
            c = colours.setdefault(run["method"], f"C{len(colours)}")
            ax.semilogy(np.maximum(t, 1e-2), b, color=c, lw=1,
                        ls="--" if run.get("start") else "-",
                        label=run["method"] if first else None)
        ax.set_xscale("log")
        ax.set_xlabel("wall s (compile excluded)")
        ax.set_ylabel("best loss so far")
        ax.set_title(f"{pname} ({e['n_free']} parameters)")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def robust_diagnosis(study_path="benchmarks/results/tuning_methods.json", n_plants: int = 48,
                     seed: int = 777, toward: str = "cma-es seed 2", points: int = 9,
                     out="benchmarks/results", log=print) -> dict:
    """Why the gradient methods lose on the robust problem: every tuned set of the study's
    robust runs (and the hand-set gains) on ``n_plants`` plants drawn from PRNGKey(``seed``)
    (neither a training nor the held-out draw), 2 s, the training loss per plant (mean,
    median, mean of the worst quarter, the yaw term, unresolved count); the loss along the
    straight line (theta) from the hand-set gains to the run ``toward`` (``points`` points);
    and the cosine between the negative gradient of the mean loss at the hand-set gains and
    that line, with the cosine of each 16-plant slice's gradient against the whole one's.
    Writes ``tuning_methods_robust_diagnosis.json`` / ``.md`` in ``out``."""
    import numpy as np
    import jax.numpy as jnp

    from .report import write_json
    from .robust import sample_plants

    study = json.loads(pathlib.Path(study_path).read_text())
    e = study["problems"]["robust"]
    prob = method_problem("robust", study.get("horizon_s", 2.0), e.get("n_plant_samples"))
    t0 = np.asarray(prob.space.theta0, float)
    cands = {"hand-set": t0}
    cands.update({_run_label(r): _theta_from_described(prob.space, r["gains"])
                  for r in e["runs"] if r["status"] == "ok"})
    plants = sample_plants(jax.random.PRNGKey(seed), n_plants, prob.nominal)
    keys = jax.random.split(jax.random.PRNGKey(seed + 1), n_plants)

    def per_plant(th):
        loss, terms = jax.vmap(lambda p, k: prob.plant_loss(th, p, k))(plants, keys)
        return loss, (terms.unresolved, terms.yaw)

    one = jax.jit(per_plant)
    line = {f"line {i}/{points - 1}": t0 + i / (points - 1) * (cands[toward] - t0)
            for i in range(points)}
    rows = {}
    for name, th in {**cands, **line}.items():
        li, (unres, yaw) = jax.tree.map(np.asarray, one(jnp.asarray(th)))
        ok = ~unres & np.isfinite(li)
        li = np.sort(li[ok])
        q = li[-max(1, int(np.ceil(0.25 * li.size))):]
        held = e.get("held_out", {}).get(name, {})
        rows[name] = {"mean": float(li.mean()), "median": float(np.median(li)),
                      "worst_quarter_mean": float(q.mean()),
                      "yaw_term_mean": float(yaw[ok].mean()),
                      "unresolved": int((~ok).sum()), "held_out_p95": held.get("p95")}
    jac, _ = jax.jit(jax.jacfwd(per_plant, has_aux=True))(jnp.asarray(t0))
    jac = np.asarray(jac)
    g = jac.mean(axis=0)
    d = cands[toward] - t0
    slices = [jac[k:k + 16].mean(axis=0) for k in range(0, n_plants - 15, 16)]
    res = {"n_plants": n_plants, "seed": seed, "toward": toward, "rows": rows,
           "free": prob.space.names, "gradient_at_hand_set": g.tolist(),
           "cos_descent_vs_line": float(-g @ d / (np.linalg.norm(g) * np.linalg.norm(d))),
           "cos_16_plant_slices_vs_all": [float(x @ g / (np.linalg.norm(x) * np.linalg.norm(g)))
                                          for x in slices]}
    write_json(pathlib.Path(out) / "tuning_methods_robust_diagnosis.json", res)
    lines = [f"Robust problem, {n_plants} plants (PRNGKey({seed})), 2 s, training loss per plant",
             "", "| gains | mean | median | worst-quarter mean | yaw term | unresolved | "
             "held-out p95 |", "|---|---:|---:|---:|---:|---:|---:|"]
    for name, r in rows.items():
        hp = "" if r["held_out_p95"] is None else f"{r['held_out_p95']:.3e}"
        lines.append(f"| {name} | {r['mean']:.2f} | {r['median']:.2f} | "
                     f"{r['worst_quarter_mean']:.2f} | {r['yaw_term_mean']:.2f} | "
                     f"{r['unresolved']} | {hp} |")
    lines += ["", f"line: theta from the hand-set gains to {toward}; gradient of the mean loss at "
              f"the hand-set gains {dict(zip(prob.space.names, np.round(g, 1).tolist()))}; "
              f"cosine of its negative with the line {res['cos_descent_vs_line']:.3f}; cosine "
              "of each 16-plant slice's gradient with it "
              + ", ".join(f"{c:.2f}" for c in res["cos_16_plant_slices_vs_all"])]
    table = "\n".join(lines)
    atomic_write_text(pathlib.Path(out) / "tuning_methods_robust_diagnosis.md", table + "\n")
    log(table)
    return res


def robust_line(study_path="benchmarks/results/tuning_methods.json",
                start="robust:adam seed 2", end="robust-cvar:cma-es seed 0",
                horizons=(2.0, 4.0, 10.0), n_plants: int = 48, seed: int = 777,
                points: int = 5, out="benchmarks/results", log=print) -> dict:
    """The training loss (batch mean, median, mean of the worst quarter, unresolved count) and
    the plants' 95th percentile of mean z_c on ``n_plants`` plants from PRNGKey(``seed``) (the
    third set of :func:`robust_diagnosis`), at ``points`` points of the straight line (theta)
    from the run ``start`` to the run ``end`` ("PROBLEM:LABEL" of the study), over each of
    ``horizons`` s of the paper motion: does what separates two tuned sets show within the
    training horizon? Writes ``tuning_methods_robust_line.json`` / ``.md`` in ``out``."""
    import numpy as np
    import jax.numpy as jnp

    from .report import write_json
    from .robust import sample_plants

    study = json.loads(pathlib.Path(study_path).read_text())
    ends = []
    for ref in (start, end):
        pname, label = ref.split(":", 1)
        e = study["problems"][pname]
        run = [r for r in e["runs"] if _run_label(r) == label]
        if not run:
            raise ValueError(f"run {ref!r} is not in {study_path}: problem {pname!r} has "
                             f"{[_run_label(r) for r in e['runs']]}")
        ends.append((run[0], e.get("held_out", {}).get(label, {}).get("p95")))
    res = {"start": start, "end": end, "n_plants": n_plants, "seed": seed,
           "held_out_p95": [h for _, h in ends], "rows": {}}
    lines = [f"Straight line (theta) from {start} (held-out p95 {ends[0][1]:.3e}) to {end} "
             f"({ends[1][1]:.3e}); {n_plants} plants (PRNGKey({seed})), training loss per "
             "plant", "", "| horizon s | point | mean | median | worst-quarter mean | "
             "unresolved | plants' p95 of mean z_c |", "|---:|---:|---:|---:|---:|---:|---:|"]
    for h in horizons:
        prob = method_problem("robust", float(h), 16)
        a, b = (np.asarray(_theta_from_described(prob.space, r["gains"]), float)
                for r, _ in ends)
        plants = sample_plants(jax.random.PRNGKey(seed), n_plants, prob.nominal)
        keys = jax.random.split(jax.random.PRNGKey(seed + 1), n_plants)
        one = jax.jit(lambda th: jax.vmap(lambda p, k: prob.plant_loss(th, p, k))(plants, keys))
        for i in range(points):
            f = i / (points - 1)
            li, terms = jax.tree.map(np.asarray, one(jnp.asarray(a + f * (b - a))))
            ok = ~terms.unresolved & np.isfinite(li)
            srt = np.sort(li[ok])
            row = {"mean": float(srt.mean()), "median": float(np.median(srt)),
                   "worst_quarter_mean": float(srt[-max(1, int(np.ceil(0.25 * srt.size))):]
                                               .mean()),
                   "unresolved": int((~ok).sum()),
                   "zc_mean_p95": float(np.percentile(terms.zc_mean[ok], 95))}
            res["rows"][f"{h:g} s, {f:g}"] = row
            lines.append(f"| {h:g} | {f:g} | {row['mean']:.2f} | {row['median']:.2f} | "
                         f"{row['worst_quarter_mean']:.1f} | {row['unresolved']} | "
                         f"{row['zc_mean_p95']:.3e} |")
    write_json(pathlib.Path(out) / "tuning_methods_robust_line.json", res)
    table = "\n".join(lines)
    atomic_write_text(pathlib.Path(out) / "tuning_methods_robust_line.md", table + "\n")
    log(table)
    return res


def main(argv=None):
    import jax

    jax.config.update("jax_enable_x64", True)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="what", required=True)
    g = sub.add_parser("gradient-free")
    g.add_argument("--controllers", default="compound,pid")
    g.add_argument("--horizon", type=float, default=2.0)
    g.add_argument("--steps", type=int, default=20)
    g.add_argument("--grad-mode", dest="grad_mode", default="forward",
                   choices=("forward", "reverse"))
    g.add_argument("--out", default="out/tuning_comparison")
    r = sub.add_parser("robust")
    r.add_argument("--controller", default="compound")
    r.add_argument("--horizon", type=float, default=2.0)
    r.add_argument("--steps", type=int, default=12)
    r.add_argument("--samples", type=int, default=4)
    r.add_argument("--validation", type=int, default=16)
    r.add_argument("--risk", default="mean")
    r.add_argument("--eval-horizon", dest="eval_horizon", type=float, default=None)
    r.add_argument("--check-substeps", dest="check_substeps", type=int, default=8,
                   help="evaluate the held-out set again with this many RK4 substeps (0: not)")
    r.add_argument("--out", default="out/tuning_comparison")
    m = sub.add_parser("methods", help="every tuning method on four problems at equal wall time")
    m.add_argument("--problems", default="compound,pid,rich,robust")
    m.add_argument("--methods", default="adam,lbfgs,gauss-newton,nelder-mead,cma-es")
    m.add_argument("--budget", type=float, default=120.0, help="wall s per run (compile "
                   "excluded)")
    m.add_argument("--budgets", default="", help="per-problem budgets, e.g. rich=90,robust=60")
    m.add_argument("--seeds", type=int, default=3)
    m.add_argument("--cma-sigma0", dest="cma_sigma0", default="",
                   help="CMA-ES initial step per problem, e.g. rich=0.03 (default 0.3)")
    m.add_argument("--starts", type=int, default=1, help="also run every method (one seed) "
                   "from K - 1 perturbed hand-set starts (log-normal factors, --start-sigma)")
    m.add_argument("--start-sigma", dest="start_sigma", type=float, default=START_SIGMA)
    m.add_argument("--start-indices", dest="start_indices", default="",
                   help="run exactly these starts, e.g. 2 or 0,2 (0: hand-set, its seeds)")
    m.add_argument("--robust-samples", dest="robust_samples", type=int, default=None,
                   help=f"plant samples per batch of the robust problem (default "
                        f"{ROBUST_SAMPLES})")
    m.add_argument("--horizon", type=float, default=2.0)
    m.add_argument("--validation", type=int, default=16)
    m.add_argument("--eval-duration", dest="eval_duration", type=float, default=10.0)
    m.add_argument("--out", default="benchmarks/results")
    y = sub.add_parser("yaw", help="yaw-rate loss term against the yaw-damping constraint")
    y.add_argument("--zeta-min", dest="zeta_min", type=float, default=-0.04)
    y.add_argument("--bound-factor", dest="bound_factor", type=float, default=10.0,
                   help="bound each positive gain to [hand-set / F, hand-set x F] (0: none)")
    y.add_argument("--tag", default="", help="suffix of the output file names")
    y.add_argument("--horizon", type=float, default=2.0)
    y.add_argument("--max-evals", dest="max_evals", type=int, default=150)
    y.add_argument("--eval-duration", dest="eval_duration", type=float, default=10.0)
    y.add_argument("--variants", default="", help="comma-separated label prefixes")
    y.add_argument("--out", default="benchmarks/results")
    rd = sub.add_parser("robust-diagnosis", help="the robust runs' gains on a larger plant "
                                                  "batch, a line scan and the gradient's direction")
    rd.add_argument("study", nargs="?", default="benchmarks/results/tuning_methods.json")
    rd.add_argument("--plants", type=int, default=48)
    rd.add_argument("--toward", default="cma-es seed 2")
    rd.add_argument("--out", default="benchmarks/results")
    rl = sub.add_parser("robust-line", help="the loss along the line between two tuned robust "
                                            "sets, over several horizons")
    rl.add_argument("study", nargs="?", default="benchmarks/results/tuning_methods.json")
    rl.add_argument("--start", default="robust:adam seed 2")
    rl.add_argument("--end", default="robust-cvar:cma-es seed 0")
    rl.add_argument("--horizons", default="2,4,10")
    rl.add_argument("--plants", type=int, default=48)
    rl.add_argument("--out", default="benchmarks/results")
    mr = sub.add_parser("methods-report", help="merge methods-study JSONs, add the rich vs "
                                               "compound evaluation, write the table and plot")
    mr.add_argument("paths", nargs="+")
    mr.add_argument("--eval-duration", dest="eval_duration", type=float, default=10.0)
    mr.add_argument("--replace", action="append", default=[], metavar="PROBLEM:METHOD=PATH",
                    help="take that method's runs (METHOD@K: from start K only) on that problem "
                         "from the study at PATH")
    mr.add_argument("--note", default="", help="a paragraph above the tables (what was "
                                               "rerun, when, at what load)")
    mr.add_argument("--out", default="benchmarks/results")
    rs = sub.add_parser("rescore", help="score every stored robust run's gains on a larger "
                                         "held-out set (checkpointed, resumes)")
    rs.add_argument("study", nargs="?", default="benchmarks/results/tuning_methods.json")
    rs.add_argument("--problems", default="", help="comma-separated; default: every "
                                                   "stochastic problem of the study")
    rs.add_argument("--validation", type=int, default=256, help="held-out plants")
    rs.add_argument("--eval-duration", dest="eval_duration", type=float, default=10.0)
    rs.add_argument("--out", default="benchmarks/results")
    a = ap.parse_args(argv)
    if a.what == "yaw":
        print(yaw_study(a.zeta_min, a.horizon, a.max_evals, a.eval_duration, a.out,
                        variants=[v for v in a.variants.split(",") if v] or None,
                        bound_factor=a.bound_factor or None, tag=a.tag)["table"])
        return
    if a.what == "robust-diagnosis":
        robust_diagnosis(a.study, a.plants, toward=a.toward, out=a.out)
        return
    if a.what == "robust-line":
        robust_line(a.study, a.start, a.end, [float(x) for x in a.horizons.split(",")],
                    a.plants, out=a.out)
        return
    if a.what == "methods-report":
        repl = []
        for x in a.replace:
            pm, path = x.split("=", 1)
            prob, meth = pm.split(":", 1)
            repl.append((prob, meth, path))
        print(merge_studies(a.paths, a.out, a.eval_duration, replace=repl,
                            note=a.note)["table"])
        return
    if a.what == "rescore":
        print(rescore_held_out(a.study, [p for p in a.problems.split(",") if p] or None,
                               a.validation, a.eval_duration, a.out)["table"])
        return
    if a.what == "methods":
        budgets = {k: float(v) for k, v in (x.split("=") for x in a.budgets.split(",") if x)}
        res = methods_study(a.problems.split(","), a.methods.split(","), a.budget, a.seeds,
                            a.horizon, a.validation, a.eval_duration, a.out,
                            budgets=budgets,
                            cma_sigma0={k: float(v) for k, v in (
                                x.split("=") for x in a.cma_sigma0.split(",") if x)},
                            starts=a.starts, start_sigma=a.start_sigma,
                            robust_samples=a.robust_samples,
                            start_indices=[int(x) for x in a.start_indices.split(",") if x]
                            or None)
        print(res["table"])
        return
    if a.what == "gradient-free":
        res = gradient_free_study(a.controllers.split(","), a.horizon, a.steps, a.out,
                                  grad_mode=a.grad_mode)
    else:
        res = nominal_vs_robust(a.controller, a.horizon, a.steps, a.samples, a.validation,
                                a.risk, eval_horizon=a.eval_horizon, out=a.out,
                                check_substeps=a.check_substeps)
    print(res["table"])
    if res.get("table_fine"):
        print(f"\nat {a.check_substeps} RK4 substeps per tick:\n{res['table_fine']}")


if __name__ == "__main__":
    main()
