"""Writing files safely: every output of ups3s goes through these helpers.

A write goes to a temporary file in the destination's folder, is flushed to disk, and then
replaces the destination in one ``os.replace`` (atomic on POSIX): a reader sees the old file or
the new one, never a half-written one, and a failed write (full disk, Ctrl-C) leaves the earlier
good file in place and no temporary file behind. Errors are ``OSError`` with ``filename`` set
to the destination, so a caller can name the path.
"""

from __future__ import annotations

import contextlib
import os
import pathlib
import tempfile

import numpy as np

__all__ = ["atomic_write_bytes", "atomic_write_text", "atomic_savez", "atomic_open",
           "check_writable", "read_json_object", "npz_damage"]


@contextlib.contextmanager
def atomic_open(path, mode: str = "wb"):
    """``with atomic_open(path) as fh: ...`` writes ``path`` atomically (module docstring);
    the folder is created if needed. On any exception the destination is untouched."""
    path = pathlib.Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as err:
        raise _named(err, path) from None
    try:
        with os.fdopen(fd, mode) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(err, OSError):
            raise _named(err, path) from None
        raise


def _named(err: OSError, path: pathlib.Path) -> OSError:
    out = type(err)(err.errno, err.strerror or str(err), str(path))
    return out


def atomic_write_bytes(path, data: bytes) -> pathlib.Path:
    with atomic_open(path, "wb") as fh:
        fh.write(data)
    return pathlib.Path(path)


def atomic_write_text(path, text: str) -> pathlib.Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_savez(path, arrays: dict, compressed: bool = False) -> pathlib.Path:
    """``np.savez`` (or ``savez_compressed``) of ``arrays`` to ``path``, atomically."""
    with atomic_open(path, "wb") as fh:
        (np.savez_compressed if compressed else np.savez)(fh, **arrays)
    return pathlib.Path(path)


def read_json_object(path, what: str = "file") -> dict:
    """The JSON object in ``path``; ``ValueError`` "<what> <path>: <what is wrong>" for a
    missing, unreadable, empty, binary, non-JSON or non-object file."""
    import json

    p = pathlib.Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise ValueError(f"{what} {p}: not found") from None
    except IsADirectoryError:
        raise ValueError(f"{what} {p}: is a directory, not a JSON file") from None
    except OSError as err:
        raise ValueError(f"{what} {p}: cannot be read ({err.strerror or err})") from None
    if not raw.strip():
        raise ValueError(f"{what} {p}: is empty")
    try:
        data = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise ValueError(f"{what} {p}: is not a text (JSON) file") from None
    except json.JSONDecodeError as err:
        raise ValueError(f"{what} {p}: is not valid JSON ({err.msg} at line {err.lineno}, "
                         f"column {err.colno})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{what} {p}: expected a JSON object, got {type(data).__name__}")
    return data


def npz_damage(err: BaseException) -> str:
    """What is wrong with a file that ``np.load(..., allow_pickle=False)`` could not read, in
    plain words: NumPy reports a file that is not an .npz at all as "pickled data" (it falls
    back to a pickle and refuses it), a cut-off one as a zip or EOF error."""
    import zipfile

    text = " ".join(str(err).split())
    if isinstance(err, ValueError) and "pickled" in text:
        return "not an .npz file"
    if isinstance(err, (zipfile.BadZipFile, EOFError)):
        return f"not a complete .npz file ({text or type(err).__name__})"
    if isinstance(err, KeyError):
        return f"lacks the entry {text}"
    return f"{type(err).__name__}: {text}"


def check_writable(folder) -> pathlib.Path:
    """Create ``folder`` if needed and check that a file can be written there, before a long
    computation; ``OSError`` naming the folder if not. Returns the folder as a Path."""
    folder = pathlib.Path(folder)
    if folder.exists() and not folder.is_dir():
        raise NotADirectoryError(20, "exists and is not a folder", str(folder))
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".ups3s-write-check.", dir=folder)
        os.close(fd)
        os.unlink(tmp)
    except OSError as err:
        raise _named(err, folder) from None
    return folder
