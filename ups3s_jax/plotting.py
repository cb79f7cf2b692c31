"""Plots of a trajectory (matplotlib, Agg backend: works with no screen)."""

from __future__ import annotations

import pathlib

import numpy as np

__all__ = ["plot_trajectory", "save_trajectory"]

_AXES = ("roll", "pitch", "yaw")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_trajectory(traj, path) -> pathlib.Path:
    """Write every field of a Trajectory to an .npz file (numpy arrays)."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **{k: np.asarray(v) for k, v in traj._asdict().items()})
    return path


def plot_trajectory(traj, out_dir, prefix: str = "", title: str = "") -> list[pathlib.Path]:
    """PNG plots of attitude (with reference), leg displacements, chamber pressures and valve
    inputs; returns the written paths."""
    plt = _pyplot()
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t = np.asarray(traj.t)
    paths = []

    def finish(fig, name):
        if title:
            fig.suptitle(title)
        fig.tight_layout()
        path = out / f"{prefix}{name}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)

    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    q, q_ref = np.asarray(traj.q), np.asarray(traj.q_ref)
    for i, ax in enumerate(axes):
        ax.plot(t, q_ref[:, i], "k--", lw=1, label="reference")
        ax.plot(t, q[:, i], lw=1.2, label="platform")
        ax.set_ylabel(f"{_AXES[i]} (rad)")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right")
    axes[-1].set_xlabel("t (s)")
    finish(fig, "attitude")

    fig, ax = plt.subplots(figsize=(8, 4))
    x, x_ref = np.asarray(traj.displacement), np.asarray(traj.displacement_ref)
    for i in range(3):
        ax.plot(t, x_ref[:, i], "k--", lw=0.8)
        ax.plot(t, x[:, i], lw=1.2, label=f"leg {i + 1}")
    ax.set_ylabel("actuator displacement x1 (m)")
    ax.set_xlabel("t (s)")
    ax.legend()
    ax.grid(alpha=0.3)
    finish(fig, "leg_displacements")

    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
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

    fig, ax = plt.subplots(figsize=(8, 4))
    u = np.asarray(traj.valve_input)
    for i in range(3):
        ax.plot(t, u[:, i], lw=1, label=f"valve {i + 1}")
    ax.set_ylabel("valve input u (-)")
    ax.set_xlabel("t (s)")
    ax.legend()
    ax.grid(alpha=0.3)
    finish(fig, "valve_inputs")
    return paths
