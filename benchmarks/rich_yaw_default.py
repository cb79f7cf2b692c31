"""Issue 16 (iii) with `ups3s tune`'s yaw default (docs/tuning.md, "Yaw-rate term or yaw-damping
constraint"): compound_ff tuned as the methods benchmark's rich problem (2 s of the paper motion,
ideal sensors, Gauss-Newton, ``S`` wall seconds, compile excluded) but with the yaw-damping limit
>= -0.04 in place of the loss's yaw-rate term and every positive gain bounded to [hand-set / 10,
hand-set x 10]; the result evaluated on 10 s (tuning.report.evaluate: nominal plant, prototype
sensors). Writes benchmarks/results/tuning_rich_yaw_default.json.

    python benchmarks/rich_yaw_default.py [S=120] [OUT=benchmarks/results/tuning_rich_yaw_default.json]
"""

import json
import pathlib
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from tuning.config import TuneConfig, yaw_settings  # noqa: E402
from tuning.constraints import Constraints, loop_values  # noqa: E402
from tuning.loss import LossConfig  # noqa: E402
from tuning.methods import GaussNewton, tune  # noqa: E402
from tuning.problem import make_problem  # noqa: E402
from tuning.report import evaluate  # noqa: E402


def main(budget_s: float = 120.0, out="benchmarks/results/tuning_rich_yaw_default.json"):
    base = make_problem("compound_ff", horizon=2.0, sensors="ideal", grad_mode="forward")
    loss, cons, bounds = yaw_settings(TuneConfig(yaw="constraint"), "compound_ff", LossConfig(),
                                      Constraints(), {}, base.space.positive_start())
    p = make_problem("compound_ff", horizon=2.0, sensors="ideal", grad_mode="forward",
                     loss=loss, constraints=cons, bounds=bounds)
    t0 = time.perf_counter()
    res = tune(p, GaussNewton(), max_time_s=budget_s)
    print(f"tuned: {res.status}, loss {res.best_loss:.4g}, {res.n_evals} evaluations, "
          f"{res.n_failed} failed, {res.stop_reason}, compile {res.compile_s}, "
          f"{time.perf_counter() - t0:.0f} s; {res.feasibility}", flush=True)
    _, row = evaluate(p.controller, res.best_gains, 10.0)
    lq = np.asarray(loop_values(p.nominal, p.controller, res.best_gains))
    row.update(yaw_damping=float(lq[0]), gain_margin=float(lq[1]), best_loss=res.best_loss,
               n_evals=res.n_evals, feasibility=res.feasibility, compile_s=res.compile_s)
    print(json.dumps(row), flush=True)
    pathlib.Path(out).write_text(json.dumps(row, indent=2) + "\n")
    return row


if __name__ == "__main__":
    main(float(sys.argv[1]) if len(sys.argv) > 1 else 120.0,
         *(sys.argv[2:3] or ["benchmarks/results/tuning_rich_yaw_default.json"]))
