"""W&B sweep keys that Optuna has no counterpart for under their name: each is refused with what to use instead
(W&B's sweep configuration reference: docs.wandb.ai/guides/sweeps/sweep-config-keys), before the schema would
call it merely unknown. docs/reference-notes.md, 'Sweep YAML and CLI', lists the mapping."""

from __future__ import annotations

from typing import Mapping

from sweeps.space import SpecError, flatten_parameters

_TRIALS_ARE_FLORAS = ("flora runs the trials itself (flora adapt for mode offline, flora train for online, on the "
                      "spec's base); remove it")
_RUNS_GO_TO_MLFLOW = ("trials are MLflow runs in the experiment flora/<env>/<name>; say where with tracking_uri (or "
                      "MLFLOW_TRACKING_URI) and remove it")
WANDB_KEYS = {
    "program": _TRIALS_ARE_FLORAS, "command": _TRIALS_ARE_FLORAS,
    "project": _RUNS_GO_TO_MLFLOW, "entity": _RUNS_GO_TO_MLFLOW,
    "metric.target": "a sweep ends at run_cap; there is no stop-at-target value: remove target",
    "early_terminate.s": "Optuna's HyperbandPruner derives its brackets from min_iter, max_iter and eta: remove s",
    "early_terminate.strict": "Optuna's pruners have no strict mode; remove it (a larger eta prunes harder)",
}
WANDB_METHODS = {"bayes": "W&B's bayes is a Gaussian-process search: use method: gp (Optuna's GPSampler) or tpe"}

def refuse_wandb_habits(data: Mapping) -> None:
    """W&B-shaped keys flora does not take, each named with its equivalent (before the schema calls it unknown)."""
    sections = {"": data, **{k: data[k] for k in ("metric", "early_terminate") if isinstance(data.get(k), Mapping)}}
    for where, section in sections.items():
        for key in section:
            path = f"{where}.{key}" if where else str(key)
            if path in WANDB_KEYS:
                raise SpecError(path, WANDB_KEYS[path])
    if isinstance(data.get("method"), str) and data["method"] in WANDB_METHODS:
        raise SpecError("method", WANDB_METHODS[data["method"]])
    if isinstance(data.get("parameters"), Mapping):
        for _name, (path, definition) in flatten_parameters(data["parameters"]).items():
            if isinstance(definition, Mapping) and "probabilities" in definition:
                raise SpecError(f"{path}.probabilities", "Optuna samples categorical values uniformly and has no "
                                                         "weighted choice: remove probabilities")
