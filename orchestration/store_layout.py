"""Where a sweep's records live and what they are called: one module for the writers (orchestration.tracking,
sweeps) and the readers (dashboards, sweeps.report), so a key renamed here is renamed for all of them.

* **Stores**: the Optuna storage and the MLflow tracking URI, each from its flag, then its environment variable,
  then the spec, then these embedded defaults (local sqlite files: the quickstart needs no server).
* **MLflow tags** on the parent run of a sweep and on its trial runs (searchable in the MLflow UI, e.g.
  ``tags.`flora.state` = 'COMPLETE'``), and **Optuna user attributes** on the study and its trials (what the
  controller needs to resume, deduplicate and recover).
"""

from __future__ import annotations

# ------------------------------------------------------------------------------------------------ stores
STORAGE_ENV = "FLORA_OPTUNA_STORAGE"
TRACKING_ENV = "MLFLOW_TRACKING_URI"
DEFAULT_STORAGE = "sqlite:///.flora/optuna.db"
DEFAULT_TRACKING_URI = "sqlite:///mlflow.db"

# MLflow run statuses flora ends runs with
FINISHED, FAILED, KILLED = "FINISHED", "FAILED", "KILLED"

# ------------------------------------------------------------------------------------- MLflow run tags
KIND = "flora.kind"  # "sweep" (the parent run) or "trial"
STATE = "flora.state"  # a trial's Optuna-like state: RUNNING, COMPLETE, PRUNED, FAIL
ERROR = "flora.error"  # why a trial failed (also an Optuna user attribute)
REUSED_FROM = "flora.reused_from"  # the trial whose computation this grid point reused
PARETO = "flora.pareto"  # "true" on the trials of the final Pareto set
METHOD = "flora.method"  # the sweep's search method (grid, tpe, random, ...)
SPEC_SHA = "flora.spec_sha"  # hash of the validated spec
DIRECTIONS = "flora.directions"  # the objectives' directions, comma-separated
METRICS = "flora.metrics"  # the objectives' metric names, comma-separated
RUN_CAP = "flora.run_cap"  # the sweep's trial cap
COMPLETED = "flora.completed"  # on the parent run at the end: COMPLETE trials

# -------------------------------------------------------------------------------- Optuna user attributes
# Headline results of a COMPLETE trial (means over its seeds), one user attribute each, so optuna-dashboard's
# trial table shows forgetting next to the objective; whichever a trial reports (offline or online ones).
HEADLINE_METRICS = ("retention", "style_gain", "pref_acc/original", "pref_acc/target", "epic/original", "epic/psi0",
                    "eval/original_return", "eval/style_return", "eval/success_rate")
CONFIG_KEY = "flora.config_key"  # what the trial computes (sweeps.space.effective_key)
WITHDRAWN = "flora.withdrawn"  # a duplicate grid point the controller withdrew
FAIL_KIND = "flora.fail"  # interrupted | failed | final (sweeps.recovery)
INTERRUPTS = "flora.interrupts"  # how often the trial's grid point was interrupted
OWNER = "flora.owner"  # the controller that runs the trial
HEARTBEAT = "flora.heartbeat"  # that controller's last sign of life
SPEC_SHA_HISTORY = "flora.spec_sha_history"  # every spec hash the study has run under


# ------------------------------------------------------------------------------------------ study names
def study_name(sweep: str) -> str:
    """The study a command argument names: a spec file (``*.yaml``/``*.yml``, or any existing file) names the study
    of its ``name:`` key, or of its file stem when it has none (as W&B specs may); anything else is the name."""
    from pathlib import Path

    from flora.errors import ConfigError
    from flora.safe_yaml import read_mapping

    path = Path(sweep)
    if not (path.suffix in (".yaml", ".yml") or path.is_file()):
        return sweep
    data = read_mapping(path, "spec")
    name = data.get("name", path.stem)
    if not isinstance(name, str) or not name:
        raise ConfigError("name", f"{path} names its study {name!r}; a study name is a non-empty string")
    return name
