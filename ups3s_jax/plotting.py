"""Figures of a trajectory, and saving figures and trajectories.

The plot functions return matplotlib ``Figure`` objects built without pyplot: they leave the
backend and pyplot's figure list alone (a notebook shows them, a script saves them with
:func:`save_figure`). Only the command line selects a backend (Agg).
"""

from __future__ import annotations

import pathlib

import numpy as np

__all__ = ["plot_trajectory", "save_figure", "save_figures", "new_figure", "subplots"]

_AXES = ("roll", "pitch", "yaw")


def new_figure(**kwargs):
    """A matplotlib Figure not registered with pyplot (no backend needed)."""
    from matplotlib.figure import Figure

    return Figure(**kwargs)


def subplots(*args, figsize=None, **kwargs):
    """``(fig, axes)`` like ``pyplot.subplots``, on a Figure not registered with pyplot."""
    fig = new_figure(figsize=figsize)
    return fig, fig.subplots(*args, **kwargs)


def save_figure(fig, path, dpi: int = 110, bbox_inches="tight", **kwargs) -> pathlib.Path:
    """Write ``fig`` to ``path`` (format from the suffix), atomically; returns the path."""
    from .io import atomic_open

    path = pathlib.Path(path)
    with atomic_open(path, "wb") as fh:
        fig.savefig(fh, format=path.suffix.lstrip(".") or "png", dpi=dpi,
                    bbox_inches=bbox_inches, **kwargs)
    return path


def save_figures(figures: dict, out_dir, prefix: str = "", dpi: int = 110,
                 **kwargs) -> list[pathlib.Path]:
    """{name: Figure} -> ``out_dir/<prefix><name>.png`` each (``kwargs`` as for
    :func:`save_figure`); returns the paths."""
    out = pathlib.Path(out_dir)
    return [save_figure(fig, out / f"{prefix}{name}.png", dpi, **kwargs)
            for name, fig in figures.items()]


def plot_trajectory(traj, title: str = "") -> dict:
    """Figures of a trajectory: {"attitude" (with reference), "leg_displacements",
    "pressures", "valve_inputs": Figure}."""
    t = np.asarray(traj.t)
    figures = {}

    def finish(fig, name):
        if title:
            fig.suptitle(title)
        fig.tight_layout()
        figures[name] = fig

    fig = new_figure(figsize=(8, 7))
    axes = fig.subplots(3, 1, sharex=True)
    q, q_ref = np.asarray(traj.q), np.asarray(traj.q_ref)
    for i, ax in enumerate(axes):
        ax.plot(t, q_ref[:, i], "k--", lw=1, label="reference")
        ax.plot(t, q[:, i], lw=1.2, label="platform")
        ax.set_ylabel(f"{_AXES[i]} (rad)")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right")
    axes[-1].set_xlabel("t (s)")
    finish(fig, "attitude")

    fig = new_figure(figsize=(8, 4))
    ax = fig.subplots()
    x, x_ref = np.asarray(traj.displacement), np.asarray(traj.displacement_ref)
    for i in range(3):
        ax.plot(t, x_ref[:, i], "k--", lw=0.8)
        ax.plot(t, x[:, i], lw=1.2, label=f"leg {i + 1}")
    ax.set_ylabel("actuator displacement x1 (m)")
    ax.set_xlabel("t (s)")
    ax.legend()
    ax.grid(alpha=0.3)
    finish(fig, "leg_displacements")

    fig = new_figure(figsize=(8, 6))
    axes = fig.subplots(2, 1, sharex=True)
    for ax, name, data in ((axes[0], "P_A (cap side)", traj.pressure_a),
                           (axes[1], "P_B (rod side)", traj.pressure_b)):
        data = np.asarray(data) / 1e6
        for i in range(3):
            ax.plot(t, data[:, i], lw=1, label=f"leg {i + 1}")
        ax.set_ylabel(f"{name} (MPa)")
        ax.grid(alpha=0.3)
    axes[0].legend()
    axes[-1].set_xlabel("t (s)")
    finish(fig, "pressures")

    fig = new_figure(figsize=(8, 4))
    ax = fig.subplots()
    u = np.asarray(traj.valve_input)
    for i in range(3):
        ax.plot(t, u[:, i], lw=1, label=f"valve {i + 1}")
    ax.set_ylabel("valve input u (-)")
    ax.set_xlabel("t (s)")
    ax.legend()
    ax.grid(alpha=0.3)
    finish(fig, "valve_inputs")
    return figures
