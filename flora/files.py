"""Writing files so that a crash or an interrupt never leaves half of one, and refusing output paths early.

Every file flora writes for a user or a later run (results, checkpoints, banks, snapshots, caches) goes through
:func:`atomic_write`: the bytes go to a temp file in the destination's own folder (same filesystem, so the final
``os.replace`` is atomic on POSIX), are flushed and fsynced, and only then take the destination's name. A reader
sees the old file or the new one, never a prefix. Directories are published the same way (:func:`build_dir`):
filled under a temp name, then renamed into place.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import IO, Any, Callable, TypeVar

from flora.errors import ConfigError

T = TypeVar("T")

# mkstemp creates 0600 files; results, checkpoints and shipped package data must stay readable by the group and
# other users (a shared run directory, a wheel built from the tree), as a plain open() would have made them
FILE_MODE = 0o644


def atomic_write(path: str | os.PathLike[str], write: Callable[[IO[bytes]], object], mode: int = FILE_MODE) -> Path:
    """Call ``write(binary file object)`` on a temp file next to ``path``, fsync it, give it ``mode`` and rename it
    over ``path`` (creating the parent folders). On any failure the temp file is removed and ``path`` is as before."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    return atomic_write(path, lambda f: f.write(data))


def write_text(path: str | os.PathLike[str], text: str) -> Path:
    return write_bytes(path, text.encode("utf-8"))


def write_json(path: str | os.PathLike[str], data: Any, indent: int | None = 2) -> Path:
    """``data`` as JSON (sorted keys, numpy scalars as floats, a final newline), atomically."""
    return write_text(path, json.dumps(data, indent=indent, sort_keys=True, default=float) + "\n")


def build_dir(out: Path, build: Callable[[Path], T]) -> T:
    """``build(tmp)`` fills a sibling temp dir, which then replaces the (empty or missing) ``out``: a crash or a bad
    input leaves nothing half-written at ``out``. Returns what ``build`` returned."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        value = build(tmp)
        if out.exists():
            out.rmdir()
        os.rename(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return value


def creation_blocker(path: Path) -> str | None:
    """Why ``path`` could not be created (its nearest existing ancestor is a file, or not writable), or None.
    Creates nothing; shared by output paths and sqlite store files (sweeps.preflight)."""
    parent = path.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        return f"{parent} is a file, not a directory"
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"{parent} is not writable"
    return None


def check_output(path: str | os.PathLike[str], key: str, kind: str = "file") -> Path:
    """Refuse an output path that could not be written, before any work: ``kind`` "file" must not be a
    directory, "dir" must be missing or an empty directory; the nearest existing ancestor must be a writable
    directory. Creates nothing, so a refused command leaves no trace."""
    out = Path(path)
    if "\x00" in str(path):
        raise ConfigError(key, "path contains a NUL character")
    if kind == "file" and out.is_dir():
        raise ConfigError(key, f"{out} is a directory, not a file path")
    if kind == "dir" and out.exists():
        if not out.is_dir():
            raise ConfigError(key, f"{out} exists and is not a directory")
        if any(out.iterdir()):
            raise ConfigError(key, f"{out} exists and is not empty")
    blocker = creation_blocker(out)
    if blocker:
        raise ConfigError(key, f"cannot create {out}: {blocker}")
    return out
