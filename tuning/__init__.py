"""Gain tuning of the ups3s controllers through the differentiable closed loop.

    from tuning import make_problem, tune, GaussNewton, Constraints
    problem = make_problem("compound", horizon=2.0, sensors="ideal",
                           constraints=Constraints(force_max=1500.0))
    result = tune(problem, max_time_s=60)        # method=None: the measured best default
    result.best_gains, result.best_loss, result.history["elapsed_s"], result.feasibility

Modules: ``loss`` (differentiable tracking loss with yaw, effort, saturation, peak and force
terms), ``params`` (GainSpace: log-space / signed / bounded free gains), ``problem``
(TuningProblem: rollout + loss, nominal or robust over plant samples, forward- or reverse-mode
gradients), ``optimize`` (Tuner: one jit-compiled optax step, multi-start, skip of non-finite
steps, checkpoint / bit-identical resume), ``robust`` (plant samples and the held-out set),
``baselines`` (Nelder-Mead with the same rollout budget, cost counting), ``report`` (progress bar,
evaluation table, plots, gains JSON, held-out comparison), ``config`` (TOML settings of
``ups3s tune``), ``pipeline`` (``run_tune``: what ``ups3s tune`` does), ``compare`` (the long
studies: methods at equal wall time, gradient vs gradient-free, nominal vs robust),
``methods`` (``tune`` and the method values Adam, LBFGS, GaussNewton, NelderMead, CMAES,
AugmentedLagrangian), ``constraints`` (hard limits: peak force, chamber pressure, saturation).
"""

from .baselines import (compare_gradient_vs_gradient_free, format_comparison_table,
                        measure_costs, nelder_mead)
from .config import TuneConfig, config_from_dict, load_config
from .loss import LossConfig, LossTerms, trajectory_loss
from .constraints import Constraints
from .methods import (CMAES, DEFAULT_METHOD, LBFGS, Adam, AugmentedLagrangian, GaussNewton,
                      NelderMead, Tolerance, TuneResult, default_method, tune)
from .optimize import OptimizerConfig, StepInfo, TrainState, Tuner, TunerResult, make_optimizer
from .params import DEFAULT_FREE, SIGNED_GAINS, GainSpace
from .problem import TuningProblem, make_problem
from .report import evaluate, robust_comparison, write_gains
from .robust import PlantSampler, sample_plants, validation_plants

__all__ = ["LossConfig", "LossTerms", "trajectory_loss", "GainSpace", "DEFAULT_FREE",
           "SIGNED_GAINS", "TuningProblem", "make_problem", "OptimizerConfig", "make_optimizer",
           "TrainState", "StepInfo", "TunerResult", "Tuner", "TuneResult", "tune",
           "Tolerance", "Adam", "LBFGS", "GaussNewton", "NelderMead", "CMAES",
           "AugmentedLagrangian", "DEFAULT_METHOD", "default_method", "Constraints", "PlantSampler", "sample_plants",
           "validation_plants", "measure_costs", "nelder_mead",
           "compare_gradient_vs_gradient_free", "format_comparison_table", "evaluate",
           "robust_comparison", "write_gains", "TuneConfig", "config_from_dict", "load_config"]
