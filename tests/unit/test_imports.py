"""The core runs in one process and imports no ray, mlflow or optuna; ``flora --help`` imports none of them either.

The layering itself (flora_cli > dashboards | sweeps > orchestration > flora, function-local imports included) is
import-linter's contract in pyproject.toml, run by ``make test``; these tests pin what a user of the core sees."""

import subprocess
import sys

import pytest

HEAVY = ("ray", "mlflow", "optuna")


@pytest.mark.parametrize("module", ["flora", "flora.config", "flora.trial", "flora_cli.main",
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


def test_flora_help_imports_no_distribution_stack_nor_torch():
    code = ("import sys; from flora_cli.main import build_parser; build_parser().format_help(); "
            f"print(','.join(m for m in {HEAVY + ('torch',)!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "", f"building `flora --help` pulled in {out}"


def test_core_dependencies_leave_the_distribution_stack_to_extras():
    import pathlib
    import tomllib

    meta = tomllib.loads((pathlib.Path(__file__).resolve().parents[2] / "pyproject.toml").read_text())["project"]
    core = {d.split("[")[0].split("=")[0].split(">")[0].split("<")[0].strip() for d in meta["dependencies"]}
    assert not core & {"ray", "mlflow", "optuna", "psycopg2-binary"}, core
    extras = meta["optional-dependencies"]
    assert any(d.startswith("ray[") for d in extras["ray"]) and any(d.startswith("optuna") for d in extras["sweeps"])


def test_a_command_whose_extra_is_missing_says_which_to_install():
    from flora_cli.main import missing_extra

    assert "flora-rl[sweeps]" in missing_extra(ModuleNotFoundError("No module named 'optuna'", name="optuna"))
    assert "flora-rl[ray]" in missing_extra(ModuleNotFoundError("No module named 'ray'", name="ray._private"))
    assert missing_extra(ModuleNotFoundError("No module named 'foo'", name="foo")) is None
