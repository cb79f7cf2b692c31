"""What produced an output: the code version, and the record every ups3s output carries.

``provenance(...)`` is the one dict written into simulate's npz, tuning JSON, gains files and
sweep results: parameters, gains, controller, seed, code version and config.
"""

from __future__ import annotations

import dataclasses
import datetime
import pathlib

import jax
import numpy as np

__all__ = ["code_version", "provenance", "controller_record"]



def _git_commit(start: pathlib.Path) -> str | None:
    """The checked-out commit, read from the .git folder (no git command is run)."""
    try:
        for d in [start, *start.parents]:
            g = d / ".git"
            if g.is_file():  # a worktree: "gitdir: <path>"
                text = g.read_text().strip()
                if not text.startswith("gitdir:"):
                    return None
                g = (d / text.split(":", 1)[1].strip()).resolve()
            if not g.is_dir():
                continue
            head = (g / "HEAD").read_text().strip()
            if not head.startswith("ref:"):
                return head or None
            ref = head.split(":", 1)[1].strip()
            common = g
            if (g / "commondir").is_file():
                common = (g / (g / "commondir").read_text().strip()).resolve()
            for base in (g, common):
                f = base / ref
                if f.is_file():
                    return f.read_text().strip() or None
            for base in (g, common):
                packed = base / "packed-refs"
                if packed.is_file():
                    for line in packed.read_text().splitlines():
                        parts = line.split()
                        if len(parts) == 2 and parts[1] == ref:
                            return parts[0]
            return None
    except OSError:
        return None
    return None


def code_version() -> dict:
    """{"ups3s": __version__, "git_commit": sha or None, "jax": version}."""
    from . import __version__

    return {"ups3s": __version__, "git_commit": _git_commit(pathlib.Path(__file__).resolve()),
            "jax": jax.__version__}


def _plain(x):
    """JSON-ready: arrays as lists, NamedTuples as dicts, FrozenTree as its leaves."""
    from .control.base import FrozenTree

    if isinstance(x, FrozenTree):
        x = x.value
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {f.name: _plain(getattr(x, f.name)) for f in dataclasses.fields(x)}
    if hasattr(x, "_asdict"):
        return {k: _plain(v) for k, v in x._asdict().items()}
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, (np.ndarray, np.generic, jax.Array)):
        return np.asarray(x).tolist()
    return x


def controller_record(controller) -> dict:
    """{"name", "family", "class", "configuration": its dataclass fields}."""
    return {"name": controller.name, "family": getattr(controller, "family", None),
            "class": f"{type(controller).__module__}.{type(controller).__qualname__}",
            "configuration": _plain(controller) if dataclasses.is_dataclass(controller) else {}}


def provenance(*, params=None, sensors=None, controller=None, gains=None, seed=None,
               config=None, **extra) -> dict:
    """The record every output carries: parameters, gains, controller, seed, code version and
    config (a RolloutConfig, a TuneConfig, ... as a dict), and the time it was written (UTC).
    ``extra``: more JSON-ready entries (e.g. the command line)."""
    from .control.base import gains_to_dict

    out = {"code_version": code_version(),
           "written_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(
               timespec="seconds")}
    if controller is not None:
        out["controller"] = controller_record(controller)
    if gains is not None:
        out["gains"] = gains_to_dict(gains)
    if seed is not None:
        out["seed"] = seed
    if params is not None:
        out["params"] = _plain(params)
    if sensors is not None:
        out["sensors"] = _plain(sensors)
    if config is not None:
        out["config"] = _plain(config)
    out.update({k: _plain(v) for k, v in extra.items()})
    return out
