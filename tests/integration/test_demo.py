"""`flora demo` (the README's main job) end to end on its embedded defaults: the quickstart sweep (here its
--smoke form, inline), its report written, and the per-method trade-off printed from the study."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys


def test_demo_ends_with_the_report_and_the_tradeoff(tmp_path, cache, mlflow_template):
    shutil.copy(mlflow_template, tmp_path / "mlflow.db")  # the default store, migrated once per session
    env = {k: v for k, v in os.environ.items() if k not in ("FLORA_OPTUNA_STORAGE", "MLFLOW_TRACKING_URI")}
    p = subprocess.run([sys.executable, "-m", "flora_cli", "demo", "--smoke", "--executor", "inline"], cwd=tmp_path,
                       env={**env, "FLORA_CACHE": str(cache)}, capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    out = p.stdout
    assert "flora report quickstart-smoke --out reports/quickstart-smoke" in out  # the sweep's closing lines
    assert (tmp_path / "reports" / "quickstart-smoke" / "index.html").is_file()
    assert out.rstrip().endswith("report: reports/quickstart-smoke/index.html")
    table = out.split("Trade-off per method (quickstart-smoke)", 1)[1].splitlines()
    assert "retention" in table[1] and "style gain" in table[1]
    rows = [ln.split() for ln in table[2:] if ln.strip() and not ln.startswith("report:")]
    assert rows and all(r[0] in ("flora", "finetune", "surf", "flora+surf", "cotrain") for r in rows), rows
    assert sum(int(r[1]) for r in rows) >= 1
    assert (tmp_path / ".flora" / "optuna.db").is_file() and (tmp_path / "mlflow.db").is_file()
