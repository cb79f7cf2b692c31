"""Trajectories on disk: npz with provenance, and CSV for other tools.

``save_trajectory(traj, path, provenance)`` writes every Trajectory field and a
``provenance`` entry (JSON text: parameters, gains, controller, seed, code version, config;
``ups3s_jax.provenance.provenance``); ``load_trajectory(path)`` gives the Trajectory back,
``read_provenance(path)`` the record. ``trajectory_to_csv`` writes one row per control sample.
"""

from __future__ import annotations

import json
import pathlib
import zipfile

import numpy as np

from .io import atomic_open, atomic_savez, npz_damage

__all__ = ["save_trajectory", "load_trajectory", "read_provenance", "trajectory_to_csv"]

_AXES = ("roll", "pitch", "yaw")


def save_trajectory(traj, path, provenance: dict | None = None) -> pathlib.Path:
    """Every field of ``traj`` (numpy arrays) and ``provenance`` (JSON) to ``path``,
    atomically: a failed write leaves an earlier file intact."""
    from .control.base import strict_json

    arrays = {k: np.asarray(v) for k, v in traj._asdict().items()}
    arrays["provenance"] = np.asarray(strict_json(provenance or {}))
    return atomic_savez(path, arrays)


def _open(path) -> dict:
    p = pathlib.Path(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise ValueError(f"trajectory file {p}: not found") from None
    except IsADirectoryError:
        raise ValueError(f"trajectory file {p}: is a directory") from None
    except (OSError, EOFError, ValueError, zipfile.BadZipFile) as err:
        raise ValueError(f"trajectory file {p}: not a trajectory npz ({npz_damage(err)})") \
            from None


def load_trajectory(path):
    """The :class:`ups3s_jax.rollout.Trajectory` saved by :func:`save_trajectory` (numpy
    arrays); ``ValueError`` naming the file if it is missing, damaged or lacks a field."""
    from .rollout import Trajectory

    data = _open(path)
    missing = [f for f in Trajectory._fields if f not in data]
    if missing:
        raise ValueError(f"trajectory file {path}: missing field(s) {missing}")
    return Trajectory(**{f: data[f] for f in Trajectory._fields})


def read_provenance(path) -> dict:
    """The provenance record of a trajectory npz ({} if it has none, e.g. an older file)."""
    data = _open(path)
    if "provenance" not in data:
        return {}
    return json.loads(str(data["provenance"]))


def trajectory_to_csv(traj, path) -> pathlib.Path:
    """One row per control sample: t, then every (N, 3) field as three columns (q_roll, ...,
    pressure_a_1, ...), SI units; header line first. Written atomically."""
    t = np.asarray(traj.t)
    cols, names = [t], ["t_s"]
    for name, value in traj._asdict().items():
        a = np.asarray(value)
        if name == "t" or a.ndim != 2:
            continue
        labels = _AXES if name in ("q", "omega", "q_ref", "qdot_ref") else ("1", "2", "3")
        for i in range(a.shape[1]):
            cols.append(a[:, i])
            names.append(f"{name}_{labels[i]}")
    table = np.column_stack(cols)
    with atomic_open(path, "w") as fh:
        fh.write(",".join(names) + "\n")
        np.savetxt(fh, table, delimiter=",", fmt="%.17g")
    return pathlib.Path(path)
