"""requirements.lock against pyproject.toml: the lock `make install`, CI and the Dockerfile install from.

Stale when pyproject names a package the lock does not pin, or pins it outside pyproject's specifier: run
`make lock`. Also refused: a torch other than the 2.13.0 CPU file's `==2.13.0`, the CUDA build's nvidia-*
packages, local version labels (`+cpu`), and anything that is not a plain `name==version` pin (a path or URL
names one machine). Reads only files of the repo (tomllib, packaging); `python tests/unit/test_lockfile.py`
runs the same check without pytest (`make install` does).
"""

from __future__ import annotations

import re
import sys
import tomllib
from pathlib import Path

from packaging.markers import default_environment
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[2]
PYPROJECT = ROOT / "pyproject.toml"
LOCK = ROOT / "requirements.lock"
# The extra the lock is compiled for (Makefile: `make lock`); it takes in the others through flora-rl[...].
LOCKED_EXTRA = "dev"
TORCH = "2.13.0"

_PIN = re.compile(r"^(?P<name>[A-Za-z0-9][A-Za-z0-9._-]*)==(?P<version>\S+)$")


def read_lock(path: Path = LOCK) -> tuple[dict[str, Version], list[str]]:
    """The lock's pins (canonical name -> version) and the lines that are not plain pins."""
    pins: dict[str, Version] = {}
    odd: list[str] = []
    for number, raw in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        line = raw.split(" #", 1)[0].strip()
        if not line or line.startswith("#"):
            continue
        m = _PIN.match(line)
        if m is None:
            odd.append(f"line {number}: {raw.strip()!r}")
            continue
        name = canonicalize_name(m["name"])
        if name in pins:
            odd.append(f"line {number}: {name} pinned twice")
        pins[name] = Version(m["version"])
    return pins, odd


def locked_requirements(pyproject: Path = PYPROJECT, extra: str = LOCKED_EXTRA) -> list[tuple[str, Requirement]]:
    """pyproject's dependencies and those of `extra`, its self-references (flora-rl[all]) followed."""
    project = tomllib.loads(pyproject.read_text(encoding="utf-8"))["project"]
    own = canonicalize_name(project["name"])
    extras = project.get("optional-dependencies", {})
    found: list[tuple[str, Requirement]] = [("dependencies", Requirement(r)) for r in project.get("dependencies", [])]
    todo, seen = [extra], set()
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        if name not in extras:
            raise KeyError(f"pyproject.toml has no extra {name!r}")
        for text in extras[name]:
            req = Requirement(text)
            if canonicalize_name(req.name) == own:
                todo.extend(req.extras)
            else:
                found.append((f"extra {name!r}", req))
    return found


def lock_problems(pyproject: Path = PYPROJECT, lock: Path = LOCK) -> list[str]:
    if not lock.exists():
        return [f"{lock.name} is missing: run `make lock`"]
    pins, odd = read_lock(lock)
    problems = [f"{lock.name}: not a plain `name==version` pin: {o}" for o in odd]
    env = default_environment()
    for where, req in locked_requirements(pyproject):
        if req.marker is not None and not req.marker.evaluate({**env, "extra": ""}):
            continue
        name = canonicalize_name(req.name)
        if name not in pins:
            problems.append(f"{req} ({where} of pyproject.toml) is not pinned in {lock.name}: run `make lock`")
        elif not req.specifier.contains(pins[name], prereleases=True):
            problems.append(
                f"{lock.name} pins {name}=={pins[name]}, outside pyproject's {req} ({where}): run `make lock`"
            )
    if pins.get("torch") != Version(TORCH) or str(pins.get("torch")) != TORCH:
        problems.append(f"{lock.name} must pin torch=={TORCH} (the CPU file on disk), not {pins.get('torch')}")
    for name, version in sorted(pins.items()):
        if name.startswith("nvidia-"):
            problems.append(f"{lock.name} pins {name}=={version}: a CUDA build's package (lock with the CPU torch)")
        if version.local is not None:
            problems.append(f"{lock.name} pins {name}=={version}: a local version label matches no PyPI release")
    return problems


def test_lock_matches_pyproject():
    problems = lock_problems()
    assert not problems, "\n".join(problems)


def test_lock_covers_every_extra():
    """The extra the lock is compiled for takes in every other one, so the lock serves `.[all]` (the image) too."""
    project = tomllib.loads(PYPROJECT.read_text(encoding="utf-8"))["project"]
    covered = {extra for extra in project["optional-dependencies"]}
    reached = {LOCKED_EXTRA}
    todo = [LOCKED_EXTRA]
    own = canonicalize_name(project["name"])
    while todo:
        for text in project["optional-dependencies"][todo.pop()]:
            req = Requirement(text)
            if canonicalize_name(req.name) == own:
                todo.extend(set(req.extras) - reached)
                reached |= set(req.extras)
    assert reached == covered, f"extras the lock does not cover: {sorted(covered - reached)}"


def test_check_catches_stale_lock(tmp_path):
    """The check itself: a package pyproject adds, a pin outside its range, a CUDA torch."""
    lock = tmp_path / "requirements.lock"
    lock.write_text(LOCK.read_text(encoding="utf-8"), encoding="utf-8")
    pyproject = tmp_path / "pyproject.toml"
    text = PYPROJECT.read_text(encoding="utf-8")
    pyproject.write_text(text.replace('"pyyaml>=6",', '"pyyaml>=6", "a-package-nobody-locked>=1",', 1), "utf-8")
    assert any("a-package-nobody-locked" in p for p in lock_problems(pyproject, lock))

    pyproject.write_text(text.replace('"tqdm>=4.66"', '"tqdm>=999"', 1), encoding="utf-8")
    assert any("outside pyproject's tqdm>=999" in p for p in lock_problems(pyproject, lock))

    pyproject.write_text(text, encoding="utf-8")
    assert lock_problems(pyproject, lock) == []
    lock.write_text(
        re.sub(r"(?m)^torch==.*$", "torch==2.13.0+cu130\nnvidia-cublas==13.1.0.3", LOCK.read_text("utf-8")), "utf-8"
    )
    problems = lock_problems(pyproject, lock)
    assert any("torch==2.13.0" in p for p in problems)
    assert any("nvidia-cublas" in p for p in problems)


if __name__ == "__main__":
    found = lock_problems()
    for problem in found:
        print(problem, file=sys.stderr)
    sys.exit(1 if found else 0)
