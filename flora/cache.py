"""Content-addressed cache for banks, ψ0 checkpoints and their evaluations.

Layout: ``$FLORA_CACHE`` (default ``.flora/cache`` under the working directory) holds one directory per
entry, ``<kind>/<key>/``: a file entry is ``<kind>/<key>/<key><suffix>`` (banks, D_orig, ψ0 metrics and EPIC reference), a
directory entry is the directory itself (ψ0 checkpoints). Keys hash the config that produced the entry, so
a changed config never reuses a stale entry.

Every entry carries ``SHA256SUMS`` (``sha256sum`` format) over all its files, written before the entry
appears and checked on every hit: a truncated, replaced or planted file is a one-line DataError naming it,
never a silently different result (a tampered ψ0 evaluation once changed a trial's retention) or a crash
in every later run. Entries appear atomically (built in a temporary directory, then renamed), so a crash
mid-build leaves nothing that a later run would mistake for a finished entry. Two trials that need the same
missing entry at once (the replicate seeds of a sweep's first trial all need its bank) take turns on a lock file
(``.locks/<kind>/<key>.lock``; ``flock``: the second waits and then finds the entry) instead of both building it;
where the lock does
not hold across machines (some network filesystems), the atomic rename still leaves one complete copy.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Callable

from flora.errors import DataError

SUMS = "SHA256SUMS"


def file_sha256(path: str | os.PathLike[str]) -> str:
    """Hex sha256 of a file's bytes, read in 1 MiB blocks (checkpoints, snapshots, bundled files)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def cache_root() -> Path:
    # an empty FLORA_CACHE means unset, as for most tools: Path("") would be the working directory itself
    return Path(os.environ.get("FLORA_CACHE") or ".flora/cache").resolve()


def key_of(*parts: Any) -> str:
    """Stable 16-hex-digit key of JSON-serialisable parts."""
    blob = json.dumps(parts, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def _files(directory: Path) -> list[str]:
    """Every file under ``directory`` but SUMS, as sorted POSIX paths relative to it."""
    return sorted(p.relative_to(directory).as_posix() for p in directory.rglob("*")
                  if p.is_file() and p.name != SUMS)


def write_sums(directory: Path) -> None:
    """Record the sha256 of every file of an entry being built (the last write before it appears)."""
    lines = [f"{file_sha256(directory / name)}  {name}\n" for name in _files(directory)]
    (directory / SUMS).write_text("".join(lines), encoding="utf-8")


def verify_sums(directory: Path) -> None:
    """Raise DataError naming the first file of entry ``directory`` that is missing, changed or unlisted."""
    fix = f"delete {directory} to rebuild it"
    try:
        lines = (directory / SUMS).read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError):
        raise DataError(f"cache entry {directory} has no readable {SUMS} (made by an older flora, or damaged); "
                        f"{fix}") from None
    want: dict[str, str] = {}
    for line in lines:
        digest, sep, name = line.partition("  ")
        if not sep or len(digest) != 64:
            raise DataError(f"{directory / SUMS}: malformed line {line[:80]!r}; {fix}")
        want[name] = digest
    have = _files(directory)
    extra = sorted(set(have) - set(want))
    if extra:
        raise DataError(f"{directory / extra[0]}: not part of the cache entry as written; {fix}")
    for name, digest in want.items():
        path = directory / name
        if not path.is_file():
            raise DataError(f"{path}: missing from its cache entry; {fix}")
        if file_sha256(path) != digest:
            raise DataError(f"{path}: sha256 does not match {SUMS} (truncated or modified); {fix}")


def cached_dir(kind: str, key: str, build: Callable[[Path], object]) -> Path:
    """Directory ``kind/key``, its checksums verified; ``build(tmp_dir)`` fills it on a miss."""
    final = cache_root() / kind / key
    if final.is_dir():
        verify_sums(final)
        return final
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        locks = cache_root() / ".locks" / kind  # apart from the entries: a lock file is no part of one
        locks.mkdir(parents=True, exist_ok=True)
        lock = open(locks / f"{key}.lock", "a")
    except OSError as exc:
        raise DataError(f"cache {cache_root()} (FLORA_CACHE) is not a writable directory: "
                        f"{exc.strerror or exc}") from None
    with lock, _exclusive(lock):
        if final.is_dir():  # built by whoever held the lock before us
            verify_sums(final)
            return final
        return _build(final, key, build)


@contextlib.contextmanager
def _exclusive(f) -> Any:
    try:
        import fcntl
    except ImportError:  # not POSIX: the atomic rename alone keeps entries whole
        yield
        return
    fcntl.flock(f.fileno(), fcntl.LOCK_EX)  # released when the file closes, also when the process dies
    try:
        yield
    finally:
        fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def _build(final: Path, key: str, build: Callable[[Path], object]) -> Path:
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{key}.", dir=final.parent))
    except OSError as exc:
        raise DataError(f"cache {cache_root()} (FLORA_CACHE) is not a writable directory: "
                        f"{exc.strerror or exc}") from None
    try:
        build(tmp)
        write_sums(tmp)
        try:
            os.rename(tmp, final)
        except OSError:
            if not final.is_dir():  # lost a race only if the winner's copy is complete
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return final


def cached_file(kind: str, key: str, suffix: str, build: Callable[[Path], object]) -> Path:
    """Path of the file of cache entry ``kind/key`` (``<key><suffix>``, checksums verified);
    ``build(path)`` writes it on a miss."""
    name = f"{key}{suffix}"
    return cached_dir(kind, key, lambda tmp: build(tmp / name)) / name


def cached_json(kind: str, key: str, build: Callable[[], Any], check: Callable[[str, Any], Any]) -> Any:
    """The JSON value of entry ``kind/key``, computed by ``build()`` on a miss; ``check(source, value)``
    validates it (and may convert it) both before it is written and after every read, so a bad value is
    never cached and a bad file is named."""
    def write(path: Path) -> None:
        value = check(f"computed {kind} value", build())
        path.write_text(json.dumps(value, sort_keys=True), encoding="utf-8")

    path = cached_file(kind, key, ".json", write)
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise _unreadable(path, exc) from None
    return check(str(path), value)


def cached_array(kind: str, key: str, build: Callable[[], Any], check: Callable[[str, Any], Any]) -> Any:
    """:func:`cached_json` for one numpy array, stored as ``.npy`` and read without pickle."""
    import numpy as np

    def write(path: Path) -> None:
        np.save(path, check(f"computed {kind} value", build()), allow_pickle=False)

    path = cached_file(kind, key, ".npy", write)
    try:
        value = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise _unreadable(path, exc) from None
    return check(str(path), value)


def _unreadable(path: Path, exc: BaseException) -> DataError:
    return DataError(f"{path}: unreadable cache entry ({exc}); delete {path.parent} to rebuild it")
