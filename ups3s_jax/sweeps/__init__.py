"""Monte-Carlo and grid robustness sweeps over Params / SensorConfig leaves (see docs/sweeps.md).

    import ups3s_jax.sweeps as sw
    spec = sw.SweepSpec(grid={"bulk_modulus": sw.linspace(2e8, 1.4e9, 7),
                              "platform_mass": sw.linspace(0.5, 2.0, 7, relative=True)})
    res = sw.run_sweep(spec, "pid", duration=20.0, out_dir="out/sweep")   # resumable
    res.summary(); res.grid_stat("zc_mean")

    sens = sw.sensitivity("pid", duration=10.0)      # d log z / d log p, one reverse pass
    print(sens.table())
"""

from .spec import (Distribution, GridAxis, SweepSpec, choice, fixed, linspace, log_normal,
                   log_uniform, logspace, normal, parse_target, sample_points, truncated_normal,
                   uniform, validate_points, values, describe)
from .metrics import METRICS, sample_metrics
from .runner import (SweepResult, chunk_program, code_version, initialize_distributed,
                     load_sweep, run_sweep, summarize)
from .sensitivity import SensitivityResult, finite_difference, sensitivity, smooth_loss
from .standard import (standard_distributions, standard_grid, standard_grid_spec,
                       standard_monte_carlo)

__all__ = ["Distribution", "GridAxis", "SweepSpec", "choice", "fixed", "linspace", "log_normal",
           "log_uniform", "logspace", "normal", "parse_target", "sample_points",
           "truncated_normal", "uniform", "validate_points", "values", "describe", "METRICS",
           "sample_metrics", "SweepResult", "chunk_program", "code_version",
           "initialize_distributed", "load_sweep", "run_sweep", "summarize",
           "SensitivityResult", "finite_difference", "sensitivity", "smooth_loss",
           "standard_distributions", "standard_grid", "standard_grid_spec",
           "standard_monte_carlo"]
