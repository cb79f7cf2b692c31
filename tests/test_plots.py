"""Every plot function of the library, of tuning and of experiments returns a matplotlib Figure
and leaves the backend alone (issue 13.7): only the command line selects Agg. Run in a fresh
interpreter with MPLBACKEND=svg, so that a plot function calling ``matplotlib.use("Agg")`` or
importing pyplot is caught whatever an earlier test in this process did."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent("""
    import sys
    import numpy as np
    import matplotlib
    from matplotlib.figure import Figure

    from ups3s_jax.rollout import Trajectory
    from ups3s_jax.plotting import plot_trajectory, save_figure, save_figures
    from tuning.report import plot_loss_curves
    from tuning.pipeline import plot_before_after
    from tuning.baselines import plot_comparison
    from tuning.compare import plot_methods
    from experiments.paper.run import paper_figures

    n = 201
    t = np.linspace(0.0, 2.0, n)
    ref = np.stack([0.1 * np.sin(t), 0.1 * np.cos(t), 0.0 * t], axis=1)
    rng = np.random.default_rng(0)
    def traj(noise):
        z = np.zeros((n, 3))
        return Trajectory(t, ref + noise * rng.standard_normal((n, 3)), z, ref, z, z + 1.0, z,
                          z, z, z + 1e6, z + 1e6, z, z, z, np.asarray(False), np.asarray(np.inf))
    trajs = {"pid": traj(1e-3), "compound": traj(1e-4)}
    hist = {"adam": {"loss": list(np.linspace(2, 1, 5)), "best_loss": list(np.linspace(2, 1, 5)),
                     "elapsed_s": [0.1, 0.2, 0.3, 0.4, 0.5]},
            "failed": {"loss": [float("nan")] * 3}}
    comparison = [{"label": "pid", "adam_curve": ([1, 2, 3], [3.0, 2.0, 1.0]),
                   "nm_curve": ([1, 2, 3], [3.0, 2.5, 2.0]), "hand_set_loss": 3.0}]
    study = {"problems": {"pid": {"n_free": 3, "runs": [
        {"method": "adam", "seed": 0, "curve": [[0.1, 0.2], [2.0, 1.0]]},
        {"method": "cma-es", "seed": 0, "curve": [[0.1, 0.3], [2.5, 1.5]]}]}}}

    figures = {"trajectory_" + k: v for k, v in plot_trajectory(trajs["pid"], "t").items()}
    figures.update(loss=plot_loss_curves(hist), before_after=plot_before_after(trajs),
                   comparison=plot_comparison(comparison), methods=plot_methods(study))
    figures.update(paper_figures(trajs, 1.0))
    assert len(figures) == 4 + 4 + 5, sorted(figures)
    for name, fig in figures.items():
        assert isinstance(fig, Figure), (name, type(fig))
    out = sys.argv[1]
    paths = save_figures(figures, out, prefix="x_")
    assert all(p.stat().st_size > 1000 for p in paths)
    assert "matplotlib.pyplot" not in sys.modules, "a plot function imported pyplot"
    assert matplotlib.get_backend().lower() == "svg", matplotlib.get_backend()
    print("ok", len(paths))
""")


def test_plot_functions_return_figures_and_leave_the_backend_alone(tmp_path):
    env = dict(os.environ, MPLBACKEND="svg", PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path)], env=env, cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.split() == ["ok", "13"]
    assert len(list(tmp_path.glob("x_*.png"))) == 13
