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

Validation happens in two layers: a pydantic v2 schema (``extra="forbid"``) for shape and types, then
semantic checks, including building a TrialConfig for the base and for each parameter's bounds and
choices (so ``adapter.rankk`` or ``query.budget: {min: 0}`` fail with their dotted key). Every error
is a :class:`~sweeps.space.SpecError` whose key is the spec path (``parameters.adapter.rank.values[1]``).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal, Mapping, cast, get_args

from pydantic import BaseModel, ConfigDict, Field, StrictInt, StrictStr, ValidationError

from flora.errors import ConfigError
from flora.validation import dotted, error_message
from orchestration.store_layout import study_name
from sweeps.limits import SEED_MAX, check_size, replicate_seeds
from sweeps.space import Dimension, SpecError, grid_size, parse_space, resolve, searched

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
# W&B sweep keys that Optuna has no counterpart for under that name: each is refused with what to use instead
# (W&B sweep configuration reference: docs.wandb.ai/guides/sweeps/sweep-config-keys).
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
# Keys left out of the spec hash: changing them does not change what a trial computes, so a resumed
# sweep may raise run_cap, move storage or change concurrency without --force.
UNHASHED = ("description", "run_cap", "max_concurrency", "max_retries", "storage", "tracking_uri")
# --smoke: tiny sizes (the probe trial); searched size parameters become these constants.
# SURF's iteration factor and pool shrink too: at its authors' sizes one SURF trial takes minutes.
_SMOKE_SURF = {"scheme.surf.iter_factor": 20, "scheme.surf.unlabelled_ratio": 2}
# bank and ψ0 large enough that ψ0 orders held-out original-reward pairs above chance (retention, the usual
# objective, is undefined otherwise): 10k steps hold out two episodes; measured ψ0 pref_acc/original with 100 labels
# 0.79 walker, 0.64 cheetah, where 3k steps and 50 labels gave 0.42 and 0.60
SMOKE_SIZES = {"bank.steps": 10_000, "psi0.queries": 100, "query.budget": 20, "query.rounds": 2, "eval.pairs": 100,
               "eval.epic_transitions": 100, **_SMOKE_SURF}
# --smoke for online sweeps: a few thousand env steps, two feedback rounds, two eval episodes.
ONLINE_SMOKE_SIZES = {"online.steps": 3000, "online.seed_steps": 500, "online.unsup_steps": 500,
                      "online.feedback_every": 0, "online.eval_every": 1000, "online.eval_episodes": 2,
                      "query.budget": 10, "query.rounds": 2, "psi0.online_steps": 2000, "psi0.queries": 10,
                      "agent.preset": "cpu", "agent.hidden": 64, "agent.batch": 64, "bank.steps": 3000,
                      "eval.pairs": 100, "eval.epic_transitions": 100, **_SMOKE_SURF}
_COMBO_LIMIT = 512  # check every combination of bounds when there are at most this many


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


def _refuse_wandb_habits(data: Mapping) -> None:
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
        from sweeps.space import flatten_parameters

        for _name, (path, definition) in flatten_parameters(data["parameters"]).items():
            if isinstance(definition, Mapping) and "probabilities" in definition:
                raise SpecError(f"{path}.probabilities", "Optuna samples categorical values uniformly and has no "
                                                         "weighted choice: remove probabilities")


def parse_spec(data: Any) -> Sweep:
    """Validate a spec dict (parsed YAML). Raises SpecError naming the key path."""
    if not isinstance(data, Mapping):
        raise SpecError("", f"a sweep spec is a mapping at the top level, got {type(data).__name__}")
    _refuse_wandb_habits(data)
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

    cases = _check_cases(m.cases or {}, dims)
    sweep = Sweep(m.name, m.description, m.mode, m.method, m.seed, tuple(objectives), tuple(dims), base, seeds,
                  run_cap, m.max_concurrency, m.max_retries, et, expand_env(m.storage, "storage"),
                  expand_env(m.tracking_uri, "tracking_uri"), dict(data), cases)
    check_trial_configs(sweep, from_resources=m.resources is not None)
    return sweep


# ----------------------------------------------------------------------------------------------------------------
# TrialConfig checks: the base, then every bound/choice, then (when few) every combination of bounds

def _build(base: Mapping, dims, params: Mapping, seed, cases=None) -> None:
    from flora.config import trial_config

    trial_config(resolve(base, list(dims), params, seed, cases))


def _check_cases(cases: Mapping, dims) -> dict:
    """``cases`` name parameters, values those parameters take, and TrialConfig keys; see apply_cases."""
    by_name = {d.name: d for d in dims}
    for key, table in cases.items():
        path = f"cases.{key}"
        d = by_name.get(key)
        if d is None:
            raise SpecError(path, f"{key!r} is not a parameter of this spec; cases give per-value settings of one of "
                                  f"{sorted(by_name)}")
        values = list(d.choices) if d.kind == "categorical" else [d.value] if d.kind == "constant" else None
        if values is None:
            raise SpecError(path, f"{key!r} is continuous; cases need a parameter with values")
        if not isinstance(table, Mapping):
            raise SpecError(path, f"expected a mapping of {key} values to settings, got {table!r}")
        for value, settings in table.items():
            vpath = f"{path}.{value}"
            if value not in values:
                raise SpecError(vpath, f"{value!r} is not one of the values of {key}: {values}")
            if not isinstance(settings, Mapping):
                raise SpecError(vpath, f"expected a mapping of dotted TrialConfig keys to values, got {settings!r}")
            for dotted, setting in settings.items():
                _check_key(str(dotted), f"{vpath}.{dotted}")
                target = by_name.get(dotted)
                if isinstance(setting, Mapping):
                    if target is None or target.kind != "categorical":
                        raise SpecError(f"{vpath}.{dotted}", f"a mapping translates the symbolic values of a searched "
                                                             f"parameter, but {dotted!r} is not one with values")
                    if set(setting) != set(target.choices):
                        raise SpecError(f"{vpath}.{dotted}", f"maps {sorted(map(str, setting))}; {dotted} takes "
                                                             f"{list(target.choices)}")
                elif target is not None and target.searched:
                    raise SpecError(f"{vpath}.{dotted}", f"{dotted!r} is searched; a case may translate its values "
                                                         "(a mapping) but not replace them")
    return {k: dict(v) for k, v in cases.items()}


def check_trial_configs(sweep: Sweep, from_resources: bool = False) -> None:
    """Raise SpecError if the base or any parameter bound yields an invalid TrialConfig."""
    seed = sweep.seeds[0]
    consts = [d for d in sweep.dims if not d.searched]
    srch = searched(list(sweep.dims))
    try:
        _build(sweep.base, consts, {}, seed, sweep.cases) if sweep.cases else _build(sweep.base, [], {}, seed)
    except ConfigError as exc:
        section = "resources" if from_resources and exc.key.startswith("resources.") else "base"
        raise SpecError(f"{section}.{exc.key}", str(exc).removeprefix(f"{exc.key}: ")) from None
    for d in consts + srch:  # each definition alone, the others at their base values
        _check_key(d.name, _dim_path(sweep, d))
        for suffix, value in d.probes():
            params = {} if not d.searched else {d.name: value}
            try:
                if sweep.cases:
                    # a searched value checked with the other searched parameters at their first values, so
                    # that symbolic values (translated by cases) are always resolved; a range's first value
                    # is its low end (its grid is never built: an int range may hold 10^12 values)
                    # (constant and categorical dimensions always have grid values)
                    others = {o.name: o.low if o.kind in ("int", "float") else cast(list, o.grid_values())[0]
                              for o in srch if o is not d}
                    _build(sweep.base, consts, {**others, **params}, seed, sweep.cases)
                else:
                    _build(sweep.base, consts if d.searched else [d], params, seed)
            except ConfigError as exc:
                path = _dim_path(sweep, d)
                raise SpecError(f"{path}.{suffix}", _why(exc, d.name, value)) from None
    probes = [list(d.probes()) for d in srch]
    if len(srch) >= 2 and _count(probes) <= _COMBO_LIMIT:
        for combo in itertools.product(*probes):
            params = {d.name: v for d, (_, v) in zip(srch, combo)}
            try:
                _build(sweep.base, consts, params, seed, sweep.cases)
            except ConfigError as exc:
                culprit = next((d for d in srch if d.name == exc.key), srch[0])
                raise SpecError(_dim_path(sweep, culprit), f"the combination {params} is invalid: {exc}") from None


def _check_key(dotted: str, path: str) -> None:
    """``dotted`` must name a TrialConfig leaf field (not a section, not a typo)."""
    import dataclasses
    import typing

    from flora.config import TrialConfig

    cls: Any = TrialConfig
    parts = dotted.split(".")
    for i, part in enumerate(parts):
        if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
            raise SpecError(path, f"{'.'.join(parts[:i])} is not a config section, so {dotted!r} does not exist")
        hints = typing.get_type_hints(cls)
        if part not in hints:
            where = ".".join(parts[:i]) or "the top level"
            raise SpecError(path, f"{dotted!r} is not a TrialConfig key: {where} has {sorted(hints)}")
        cls = hints[part]
    if dataclasses.is_dataclass(cls):
        raise SpecError(path, f"{dotted!r} is a config section; sweep one of its keys, e.g. {dotted}.<key>")


def _count(probes: list[list]) -> int:
    n = 1
    for p in probes:
        n *= len(p)
    return n


def _dim_path(sweep: Sweep, d: Dimension) -> str:
    """The spec path the user wrote for ``d`` (dotted, or nested)."""
    from sweeps.space import flatten_parameters

    return flatten_parameters(sweep.raw["parameters"])[d.name][0]


def _why(exc: ConfigError, name: str, value: Any) -> str:
    if exc.key == name:
        return str(exc)
    return f"with {name}={value!r}, {exc}"


# ----------------------------------------------------------------------------------------------------------------
# --smoke

def smoke(sweep: Sweep) -> Sweep:
    """The same sweep shrunk to 2 tiny trials (CI runs every bundled spec so): study ``<name>-smoke``, one seed,
    run_cap 2, tiny bank/ψ0/budget/eval sizes; searched size parameters become those constants."""
    sizes = ONLINE_SMOKE_SIZES if sweep.mode == "online" else SMOKE_SIZES
    dims = []
    for d in sweep.dims:
        if d.name in sizes:
            dims.append(Dimension(d.name, "constant", value=sizes[d.name], where={"value": "value"}))
        else:
            dims.append(d)
    if not searched(dims):  # keep something to sample: the first searched dimension, as it was
        first = next(d for d in sweep.dims if d.searched)
        dims = [first if d.name == first.name else d for d in dims]
    base = resolve(sweep.base, [], {k: v for k, v in sizes.items() if k not in {d.name for d in dims if d.searched}})
    raw = {**sweep.raw, "name": f"{sweep.name}-smoke"}
    # smoke sizes win over a case's sizes; symbolic values of a parameter that smoke made constant go too
    cases = {k: {v: {dk: dv for dk, dv in st.items() if dk not in sizes} for v, st in t.items()}
             for k, t in sweep.cases.items() if k not in sizes}
    out = replace(sweep, name=f"{sweep.name}-smoke", dims=tuple(dims), base=base, seeds=sweep.seeds[:1],
                  run_cap=2, max_concurrency=min(sweep.max_concurrency, 2), raw=raw, cases=cases)
    if sweep.method in ("grid", "bruteforce"):
        out = replace(out, run_cap=min(2, grid_size(list(dims)) or 2))
    check_trial_configs(out)
    return out
