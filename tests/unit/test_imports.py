"""Style rule 1: the core runs in one process and imports no ray, mlflow or optuna."""

import subprocess
import sys

import pytest

HEAVY = ("ray", "mlflow", "optuna")


@pytest.mark.parametrize("module", ["flora", "flora.config", "flora.trial", "flora.cli",
                                    "flora.rewards.learner", "flora.preferences.bank", "flora.envs.registry"])
def test_core_imports_no_distribution_stack(module):
    code = f"import sys, {module}; print(','.join(m for m in {HEAVY!r} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "", f"importing {module} pulled in {out}"


def test_no_source_file_under_flora_imports_them():
    import pathlib
    import re

    root = pathlib.Path(__file__).resolve().parents[2] / "flora"
    pat = re.compile(r"^\s*(import|from)\s+(ray|mlflow|optuna)\b", re.M)
    offenders = [str(p) for p in root.rglob("*.py") if pat.search(p.read_text())]
    assert offenders == []
