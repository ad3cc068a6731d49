"""The wheel carries what an installed flora-rl reads from its own package: the bundled sweep specs and the data.

`pip install flora-rl` (and the Docker image's `pip install --no-deps .`) gets no source tree: a spec or a ψ0 file
that pyproject's package-data leaves out is missing there and nowhere else. Built from a copy of the tree, so the
build writes no build/ or egg-info into the checkout, without the network (no isolation: setuptools of the venv).
"""

from __future__ import annotations

import fnmatch
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
# The top-level packages pyproject's [tool.setuptools.packages.find] includes.
_INCLUDE = tomllib.loads((ROOT / "pyproject.toml").read_text("utf-8"))["tool"]["setuptools"]["packages"]["find"]
PACKAGES = sorted(
    p.name for p in ROOT.iterdir()
    if (p / "__init__.py").is_file() and any(fnmatch.fnmatch(p.name, pat) for pat in _INCLUDE["include"])
)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> zipfile.ZipFile:
    work = tmp_path_factory.mktemp("wheel")
    src, out = work / "src", work / "dist"
    skip = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info", "build")
    for name in PACKAGES:
        shutil.copytree(ROOT / name, src / name, ignore=skip)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    done = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q",
         "-w", str(out), str(src)],
        capture_output=True, text=True, timeout=300,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    (built,) = out.glob("flora_rl-*.whl")
    with zipfile.ZipFile(built) as zf:
        yield zf


def _tree(pattern: str) -> set[str]:
    return {p.relative_to(ROOT).as_posix() for p in ROOT.glob(pattern) if p.is_file()}


@pytest.mark.slow
@pytest.mark.parametrize("pattern", ["sweeps/*.yaml", "sweeps/configs/*.yaml"])
def test_wheel_bundles_sweep_specs(wheel, pattern):
    specs = _tree(pattern)
    assert specs, f"no {pattern} in the tree"
    missing = specs - set(wheel.namelist())
    assert not missing, f"the wheel lacks {sorted(missing)} (pyproject's [tool.setuptools.package-data])"


@pytest.mark.slow
def test_wheel_bundles_data_and_entry_point(wheel):
    names = set(wheel.namelist())
    data = {p for p in _tree("flora/data/**/*") if "__pycache__" not in p and not p.endswith(".pyc")}
    assert data, "no flora/data in the tree"
    assert not data - names, f"the wheel lacks {sorted(data - names)}"
    (entry_points,) = [n for n in names if n.endswith(".dist-info/entry_points.txt")]
    assert "flora = flora_cli.main:main" in wheel.read(entry_points).decode()
