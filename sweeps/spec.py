"""Sweep specs: YAML -> a fully validated :class:`Sweep`, before anything is written.

The YAML is W&B-shaped and maps onto Optuna (docs/reference-notes.md, 'Sweep YAML and CLI')::

    name: walker-rank            # = Optuna study name; MLflow experiment flora/<env>/<name>
    mode: offline                # offline (flora adapt) | online (flora train: SAC + PEBBLE + Algorithm 1)
    method: grid                 # sampler: tpe | gp | nsga2 | random | grid | bruteforce
    seed: 0                      # sampler seed
    metric: {name: pref_acc/target, goal: maximize}    # or metrics: [...] (>= 2 = Pareto)
    parameters: {adapter.rank: {values: [2, 8, 16, 32]}}  # see sweeps/space.py
    base: {query: {budget: 100}}  # a nested TrialConfig dict
    seeds: 3                     # replicates per trial (list, or a count = seeds 0..n-1); objective = mean
    run_cap: 20                  # COMPLETE (+PRUNED) trials to reach; grid/bruteforce default: the grid size
    max_concurrency: 2           # trial runs (replicates) in flight
    max_retries: 1               # re-runs of a failed or lost trial, with identical params
    early_terminate: {type: median | hyperband, metric, min_iter, max_iter, eta, n_startup_trials}
    resources: {...}             # -> TrialConfig.resources
    storage: ${FLORA_OPTUNA_STORAGE:-sqlite:///.flora/optuna.db}
    tracking_uri: sqlite:///mlflow.db

Validation happens in layers: W&B keys without an Optuna counterpart are refused naming their equivalent
(:mod:`sweeps.wandb_habits`); a pydantic v2 schema (``extra="forbid"``, flora's one schema system,
:mod:`flora.validation`) checks shape and types; then semantic checks here and in :mod:`sweeps.checks`, which
builds a TrialConfig for the base and for each parameter's bounds and choices (so ``adapter.rankk`` or
``query.budget: {min: 0}`` fail with their dotted key). Every error is a :class:`~sweeps.space.SpecError` whose
key is the spec path (``parameters.adapter.rank.values[1]``). ``--smoke`` shrinking lives in :mod:`sweeps.smoke`.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Mapping, cast, get_args

from pydantic import BaseModel, ConfigDict, Field, StrictInt, StrictStr, ValidationError

from flora.errors import ConfigError
from flora.validation import dotted, error_message
from orchestration.store_layout import study_name
from sweeps.checks import check_cases, check_trial_configs
from sweeps.limits import SEED_MAX, check_size, replicate_seeds
from sweeps.space import Dimension, SpecError, grid_size, parse_space, searched
from sweeps.wandb_habits import refuse_wandb_habits

Sampler = Literal["tpe", "gp", "nsga2", "random", "grid", "bruteforce"]
SAMPLERS = get_args(Sampler)
# What a trial reports (flora.trial.final_metrics; the online tier: flora.online.trial; docs/metrics.md).
OFFLINE_METRICS = ("pref_acc/original", "pref_acc/target", "epic/original", "epic/target", "epic/style", "epic/psi0",
                   "retention", "retention_raw", "style_gain", "style_gain_raw", "trainable_params", "labels_used",
                   "wall_s")
# Online trials also score the learned reward on the task bank's held-out set at every evaluation (reward/*).
ONLINE_METRICS = ("eval/original_return", "eval/style_return", "eval/success_rate", "eval/learned_return",
                  *(f"reward/{k}" for k in OFFLINE_METRICS[:10]), "trainable_params", "labels_used", "wall_s")
# What trials log per feedback round (the learner's scheme metrics; online also every evaluation and episode):
# what early_terminate.metric may name. Checked against real trials by tests/unit/test_trial.py.
OFFLINE_ROUND_METRICS = ("reward/loss", "reward/train_acc", "reward/steps", "reward/epochs", "reward/labels",
                         "reward/new_labels", "pref/labels_used", "surf/iterations", "surf/unlabelled",
                         "surf/pseudo_frac", "surf/pseudo_loss", "cotrain/orig_loss", "cotrain/orig_acc")
ONLINE_ROUND_METRICS = (*ONLINE_METRICS[:-3], *OFFLINE_ROUND_METRICS, "train/original_return", "train/style_return",
                        "train/episode", "sac/critic_loss", "sac/actor_loss", "sac/alpha", "sac/entropy", "sac/q")
# Keys left out of the spec hash: changing them does not change what a trial computes, so a resumed
# sweep may raise run_cap, move storage or change concurrency without --force.
UNHASHED = ("description", "run_cap", "max_concurrency", "max_retries", "storage", "tracking_uri")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


Goal = Literal["minimize", "maximize"]


class MetricModel(_Strict):
    name: StrictStr = Field(description="a metric trials report (docs/metrics.md); a final/ prefix is accepted")
    goal: Goal = Field(description="minimize | maximize")


class EarlyTerminateModel(_Strict):
    type: Literal["median", "hyperband"] = Field(description="Optuna's MedianPruner | HyperbandPruner")
    metric: StrictStr | None = Field(None, description=(
        "the per-round metric to prune on; default = the objective. Offline trials evaluate the objective only "
        "at the end, so pruning them needs a per-round metric such as reward/train_acc (with its goal)"))
    goal: Goal | None = Field(None, description="of metric; default = the objective's goal")
    min_iter: StrictInt | None = Field(None, ge=1, description="no pruning before this step (steps = labels used)")
    max_iter: StrictInt | None = Field(None, ge=1, description="hyperband's max_resource, in steps")
    eta: StrictInt = Field(3, ge=2, description="hyperband's reduction factor")
    n_startup_trials: StrictInt = Field(5, ge=0, description="median: trials that complete before any is pruned")


class SpecModel(_Strict):
    name: StrictStr = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9._+-]{0,99}$", description=(
        "the Optuna study name; MLflow experiment flora/<env>/<name>; default (in a file): the file's stem"))
    description: StrictStr = Field("", description="free text, shown in reports")
    mode: Literal["offline", "online"] = Field("offline", description=(
        "offline (flora adapt on a bank) | online (flora train: SAC + PEBBLE + Algorithm 1)"))
    method: Sampler = Field("tpe", description="the Optuna sampler: " + " | ".join(get_args(Sampler)))
    seed: StrictInt = Field(0, ge=0, le=SEED_MAX, description="the sampler's seed (numpy seeds are 32-bit)")
    metric: MetricModel | None = Field(None, description="the objective (or give metrics)")
    metrics: list[MetricModel] | None = Field(None, min_length=1, description="two or more objectives: a Pareto "
                                                                              "study")
    parameters: dict[str, Any] = Field(description=(
        "TrialConfig keys by dotted path -> value, values, or a distribution (sweeps/space.py)"))
    base: dict[str, Any] = Field(default_factory=dict, description="a nested TrialConfig dict every trial starts from")
    seeds: Any = Field(None, description=(
        "replicates per trial: a list of seeds, or a count n = seeds 0..n-1; the objective is their mean"))
    run_cap: StrictInt | None = Field(None, ge=1, description=(
        "COMPLETE (+PRUNED) trials to reach; grid/bruteforce default to the grid size"))
    max_concurrency: StrictInt = Field(1, ge=1, description="trial runs (replicates) in flight")
    max_retries: StrictInt = Field(1, ge=0, description="re-runs of a failed or lost trial, with identical params")
    early_terminate: EarlyTerminateModel | None = Field(None, description="pruning (single-objective only)")
    resources: dict[str, Any] | None = Field(None, description="-> the trials' resources section")
    storage: StrictStr | None = Field(None, description=(
        "the Optuna storage URL (--storage and $FLORA_OPTUNA_STORAGE win over it; default "
        "sqlite:///.flora/optuna.db); ${VAR} and ${VAR:-default} expand"))
    tracking_uri: StrictStr | None = Field(None, description=(
        "the MLflow tracking URI (--tracking-uri and $MLFLOW_TRACKING_URI win over it; default sqlite:///mlflow.db)"))
    cases: dict[str, dict[Any, dict[str, Any]]] | None = Field(None, description=(
        "per-value settings of a parameter: {param: {value: {dotted.key: setting}}} (sweeps.space.apply_cases)"))


@dataclass(frozen=True)
class Sweep:
    """A validated spec. ``seeds`` holds the replicate seeds; ``(None,)`` = the config's own seed."""

    name: str
    description: str
    mode: str
    method: str
    seed: int
    objectives: tuple[tuple[str, str], ...]  # (metric name, goal)
    dims: tuple[Dimension, ...]
    base: dict
    seeds: tuple
    run_cap: int
    max_concurrency: int
    max_retries: int
    early_terminate: EarlyTerminateModel | None
    storage: str | None
    tracking_uri: str | None
    raw: dict = field(compare=False)
    cases: dict = field(default_factory=dict)

    @property
    def directions(self) -> list[str]:
        return [g for _, g in self.objectives]

    @property
    def metric_names(self) -> list[str]:
        return [n for n, _ in self.objectives]

    @property
    def multi_objective(self) -> bool:
        return len(self.objectives) > 1

    @property
    def sha(self) -> str:
        """Hash of everything that changes what trials compute (not UNHASHED keys)."""
        body = {
            "name": self.name, "mode": self.mode, "method": self.method, "seed": self.seed,
            "objectives": self.objectives, "base": self.base, "seeds": self.seeds,
            "dims": [(d.name, d.kind, d.value, d.choices, d.low, d.high, d.step, d.log) for d in self.dims],
            "early_terminate": self.early_terminate.model_dump() if self.early_terminate else None,
            **({"cases": self.cases} if self.cases else {}),
        }
        return hashlib.sha256(json.dumps(body, sort_keys=True, default=str).encode()).hexdigest()[:16]

    def env_label(self) -> str:
        """The <env> of the MLflow experiment flora/<env>/<name> (docs/reference-notes.md, 'MLflow layout')."""
        from flora.envs import registry

        if any(d.name == "env.name" and d.searched for d in self.dims):
            return "multi"
        name = {d.name: d.value for d in self.dims if not d.searched}.get("env.name") or \
            self.base.get("env", {}).get("name", "walker-walk")
        return registry.spec(str(name)).name


# ----------------------------------------------------------------------------------------------------------------
# Loading

def load_spec(path: str | Path, sets: Mapping[str, Any] | None = None) -> Sweep:
    """Read and validate a YAML spec file. Raises SpecError (exit code 2 at the CLI).

    ``sets`` ({"psi0.path": "/ckpt"}) override TrialConfig fields of the spec's ``base`` by dotted path
    (``flora sweep run --set``), e.g. where a checkpoint folder lives on this machine.
    """
    from flora.safe_yaml import load_file

    p = Path(path)
    try:  # bounded in size, nesting and alias expansion; duplicate keys refused (flora.safe_yaml)
        data = load_file(p, "spec")
    except ConfigError as exc:
        raise SpecError(exc.key, str(exc).removeprefix(f"{exc.key}: ")) from None
    if isinstance(data, Mapping) and "name" not in data:
        data = {"name": study_name(str(p)), **data}  # as in W&B, a spec need not name itself (the file's stem)
    if sets:
        from flora.config import apply_overrides

        if not isinstance(data, Mapping):
            raise SpecError("", f"a sweep spec is a mapping at the top level, got {type(data).__name__}")
        base = data.get("base") or {}
        if not isinstance(base, Mapping):
            raise SpecError("base", f"expected a mapping, got {base!r}")
        try:
            data = {**data, "base": apply_overrides(base, sets)}
        except ConfigError as exc:
            raise SpecError(f"--set {exc.key}", str(exc).removeprefix(f"{exc.key}: ")) from None
    return parse_spec(data)


def _schema_errors(exc: ValidationError) -> SpecError:
    """Every schema error, worded as trial-config errors are (flora.validation), the first one leading."""
    lines = []
    for err in exc.errors():
        key = dotted(err["loc"])
        if key == "seed" and err["type"] in ("greater_than_equal", "less_than_equal"):
            msg = f"the sampler's seed must be in [0, 2**32 - 1] (Optuna seeds numpy with it), got {err['input']}"
        elif err["type"] == "string_pattern_mismatch" and key == "name":
            msg = (f"{err['input']!r}: use letters, digits and . _ + - (it names the Optuna study and the MLflow "
                   "experiment), starting with a letter or digit, at most 100 characters")
        else:
            msg = error_message(err)
        lines.append((key, msg))
    key, msg = lines[0]
    more = "".join(f"\n  {k}: {m}" for k, m in lines[1:])
    return SpecError(key, msg + more)


_ENV = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::-([^}]*))?\}")


def expand_env(value: str | None, key: str) -> str | None:
    """``${VAR}`` / ``${VAR:-default}``, as in a shell. An unset VAR without default is an error."""
    if value is None:
        return None

    def sub(m: re.Match) -> str:
        v = os.environ.get(m.group(1))
        if v:
            return v
        if m.group(2) is None:
            raise SpecError(key, f"environment variable {m.group(1)} is not set and has no default")
        return m.group(2)

    return _ENV.sub(sub, value) or None


def parse_spec(data: Any) -> Sweep:
    """Validate a spec dict (parsed YAML). Raises SpecError naming the key path."""
    if not isinstance(data, Mapping):
        raise SpecError("", f"a sweep spec is a mapping at the top level, got {type(data).__name__}")
    refuse_wandb_habits(data)
    try:
        m = SpecModel.model_validate(data)
    except ValidationError as exc:
        raise _schema_errors(exc) from None

    # objectives
    if (m.metric is None) == (m.metrics is None):
        raise SpecError("metric", "give exactly one of metric (single objective) or metrics (a list, Pareto)")
    # metrics is set here: exactly one of metric and metrics is, checked just above
    items = [("metric", m.metric)] if m.metric else [(f"metrics[{i}]", x)
                                                       for i, x in enumerate(cast("list[MetricModel]", m.metrics))]
    known = OFFLINE_METRICS if m.mode == "offline" else ONLINE_METRICS
    objectives: list[tuple[str, str]] = []
    for path, x in items:
        name = x.name.removeprefix("final/")
        if name not in known:
            raise SpecError(f"{path}.name", f"{x.name!r} is not a metric {m.mode} trials report; choose from {list(known)}")
        if name in [n for n, _ in objectives]:
            raise SpecError(f"{path}.name", f"{name!r} is listed twice")
        objectives.append((name, x.goal))
    et = m.early_terminate
    if et is not None and et.metric is not None:
        per_round = OFFLINE_ROUND_METRICS if m.mode == "offline" else ONLINE_ROUND_METRICS
        if et.metric.removeprefix("final/") not in per_round + known:
            raise SpecError("early_terminate.metric", f"{et.metric!r} is not a metric {m.mode} trials log; per round "
                                                      f"they log {list(per_round)}")
    if m.early_terminate is not None and len(objectives) > 1:
        raise SpecError("early_terminate", "pruning is single-objective only (Optuna's Trial.report raises for "
                                           "multi-objective studies); remove it or use one metric")
    et = m.early_terminate
    if et is not None and m.mode == "offline" and (et.metric or objectives[0][0]) in OFFLINE_METRICS:
        # flora.trial evaluates these once, after the last round; per round it logs the learner's metrics.
        raise SpecError("early_terminate.metric", f"offline trials report {et.metric or objectives[0][0]!r} only at the "
                                                  "end, so nothing could be pruned; name a per-round metric, e.g. "
                                                  "metric: reward/train_acc, goal: maximize")
    if et is not None and et.min_iter and et.max_iter and et.max_iter <= et.min_iter:
        raise SpecError("early_terminate.max_iter", f"must be > min_iter ({et.min_iter}), got {et.max_iter}")

    dims = parse_space(m.parameters)
    if not searched(dims):
        raise SpecError("parameters", "needs at least one searched parameter (values, or a distribution)")
    names = {d.name for d in dims}

    seeds = replicate_seeds(m.seeds, "seed" in names)

    base = dict(m.base)
    if "mode" in base and base["mode"] != m.mode:
        raise SpecError("base.mode", f"{base['mode']!r} contradicts the spec's mode {m.mode!r}; set it once, at the top")
    if m.mode == "online":
        base["mode"] = "online"  # the trials' own mode field (offline is the TrialConfig default)
    if m.resources is not None:
        base["resources"] = {**base.get("resources", {}), **m.resources}

    # run_cap against the grid
    size = grid_size(dims)
    check_size(dims, m.method, size)
    run_cap = m.run_cap
    if m.method in ("grid", "bruteforce"):
        if size is None:
            cont = next(d for d in searched(dims) if d.grid_count() is None)
            raise SpecError(f"parameters.{cont.name}", f"method {m.method} needs finite values; use values, "
                                                       "int_uniform or q_uniform (this one is continuous)")
        run_cap = run_cap or size
        if run_cap > size:
            raise SpecError("run_cap", f"{run_cap} exceeds the {m.method} size {size}; lower it or add values")
    elif run_cap is None:
        raise SpecError("run_cap", f"required for method {m.method} (only grid/bruteforce default to the grid size)")

    cases = check_cases(m.cases or {}, dims)
    sweep = Sweep(m.name, m.description, m.mode, m.method, m.seed, tuple(objectives), tuple(dims), base, seeds,
                  run_cap, m.max_concurrency, m.max_retries, et, expand_env(m.storage, "storage"),
                  expand_env(m.tracking_uri, "tracking_uri"), dict(data), cases)
    check_trial_configs(sweep, from_resources=m.resources is not None)
    return sweep
