"""Where a run's numbers came from: the code (git commit, flora version), who ran it, and the package versions
that change results. Attached as tags to every MLflow run flora opens, under MLflow's own system tag names where
it has them (``mlflow.source.git.commit``, ``mlflow.user``, ``mlflow.source.name``), so the UI's "Source" and
"User" columns and ``mlflow.search_runs`` filters work as for any MLflow project.
"""

from __future__ import annotations

import functools
import getpass
import subprocess
from importlib import metadata
from pathlib import Path

# The distributions whose versions can change a trial's numbers or its records.
PACKAGES = ("torch", "numpy", "mujoco", "dm-control", "metaworld", "gymnasium", "ray", "optuna", "mlflow")
SOURCE_ROOT = Path(__file__).resolve().parents[1]  # the checkout flora runs from (when it is one)


def _version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def _git(*args: str) -> str | None:
    """``git -C SOURCE_ROOT ...``'s output, or None when this is no git checkout (an installed wheel) or git is
    missing or slow."""
    if not (SOURCE_ROOT / ".git").exists():
        return None
    try:
        out = subprocess.run(["git", "-C", str(SOURCE_ROOT), *args], capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


@functools.cache
def provenance_tags() -> dict[str, str]:
    """Tags for every run: ``mlflow.source.git.commit`` (+ ``flora.git.dirty``: tracked files changed since
    that commit) when flora runs from a git checkout, ``mlflow.user``, ``mlflow.source.name``, ``flora.version``
    and ``flora.packages`` (``torch=2.13.0 numpy=...``, the installed ones of :data:`PACKAGES`)."""
    try:
        user = getpass.getuser()
    except (KeyError, OSError):  # no passwd entry (some containers)
        user = "unknown"
    tags = {"mlflow.user": user, "mlflow.source.name": "flora", "mlflow.source.type": "LOCAL",
            "flora.version": _version("flora-rl") or "unknown",
            "flora.packages": " ".join(f"{p}={v}" for p in PACKAGES if (v := _version(p)) is not None)}
    commit = _git("rev-parse", "HEAD")
    if commit:
        tags["mlflow.source.git.commit"] = commit
        status = _git("status", "--porcelain", "--untracked-files=no")
        tags["flora.git.dirty"] = "unknown" if status is None else str(bool(status)).lower()
    return tags
