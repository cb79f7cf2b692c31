"""Gradient-based gain tuning of the ups3s controllers.

    from tuning import make_problem, Tuner
    problem = make_problem("compound", horizon=4.0, sensors="prototype")   # nominal plant
    result = Tuner(problem, total_steps=30, n_starts=4).run(checkpoint="ckpt.npz",
                                                            checkpoint_every=5)
    result.best_gains        # the controller's gains NamedTuple (gains_to_dict -> JSON)

Modules: ``loss`` (differentiable tracking loss with yaw, effort, saturation, peak and force
terms), ``params`` (GainSpace: log-space / signed / bounded free gains), ``problem``
(TuningProblem: rollout + loss, nominal or robust over plant samples, forward- or reverse-mode
gradients), ``optimize`` (Tuner: one jit-compiled optax step, multi-start, skip of non-finite
steps, checkpoint / bit-identical resume), ``robust`` (plant samples and the held-out set),
``baselines`` (Nelder-Mead with the same rollout budget, cost counting), ``report`` (progress bar,
evaluation table, plots, gains JSON, held-out comparison), ``config`` (TOML settings of
``ups3s tune``), ``pipeline`` (``run_tune``: what ``ups3s tune`` does), ``compare`` (the long
gradient vs gradient-free and nominal vs robust studies).
"""

from .baselines import (compare_gradient_vs_gradient_free, format_comparison_table,
                        measure_costs, nelder_mead)
from .config import TuneConfig, config_from_dict, load_config
from .loss import LossConfig, LossTerms, trajectory_loss
from .optimize import OptimizerConfig, StepInfo, TrainState, Tuner, TuneResult, make_optimizer
from .params import DEFAULT_FREE, SIGNED_GAINS, GainSpace
from .problem import TuningProblem, make_problem
from .report import evaluate, robust_comparison, write_gains
from .robust import PlantSampler, sample_plants, validation_plants

__all__ = ["LossConfig", "LossTerms", "trajectory_loss", "GainSpace", "DEFAULT_FREE",
           "SIGNED_GAINS", "TuningProblem", "make_problem", "OptimizerConfig", "make_optimizer",
           "TrainState", "StepInfo", "TuneResult", "Tuner", "PlantSampler", "sample_plants",
           "validation_plants", "measure_costs", "nelder_mead",
           "compare_gradient_vs_gradient_free", "format_comparison_table", "evaluate",
           "robust_comparison", "write_gains", "TuneConfig", "config_from_dict", "load_config"]
