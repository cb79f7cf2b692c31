"""What produced an output: the code version, and the record every ups3s output carries.

``provenance(...)`` is the one dict written into simulate's npz, tuning JSON, gains files and
sweep results: parameters, gains, controller, seed, code version and config.
"""

from __future__ import annotations

import pathlib

import jax

__all__ = ["code_version"]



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
