"""ups3s: the command line of the ups3s toolkit (``ups3s.cli``), the top layer.

Layers, each importing only the ones below it:

    ups3s        the command line (this package)
    experiments  studies: the paper's experiment, the robustness study
    tuning       gain tuning (gradient-based, robust, baselines)
    ups3s_jax    the library: plant, controllers, rollout, metrics, sweeps, file I/O
"""
