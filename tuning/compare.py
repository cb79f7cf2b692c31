"""Long-running comparisons (minutes on a 2-core CPU), not part of the tests.

    python -m tuning.compare gradient-free [--controllers compound,pid] [--horizon 2] [--steps 20]
    python -m tuning.compare robust [--controller compound] [--horizon 2] [--steps 12]
                                    [--samples 4] [--validation 16]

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

from ups3s_jax.control import save_gains
from ups3s_jax.io import atomic_write_text
from ups3s_jax.rollout import RolloutConfig

__all__ = ["gradient_free_study", "nominal_vs_robust", "main"]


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
    plot = plot_comparison(results, out / "gradient_vs_gradient_free.png")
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
    a = ap.parse_args(argv)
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
