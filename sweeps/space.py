"""The search space of a sweep: W&B-shaped parameter definitions -> Optuna distributions.

A spec's ``parameters`` maps dotted TrialConfig paths (``adapter.rank``, ``query.budget``, ``method``)
to one definition each, in either vocabulary (docs/reference-notes.md, 'Sweep YAML and CLI'):

* W&B: ``{value: x}``, ``{values: [...]}``, or ``{distribution: D, min, max, q}`` with D one of
  ``constant``, ``categorical``, ``int_uniform``, ``uniform``, ``q_uniform``, ``log_uniform_values``
  (``distribution`` may be left out: ``min``/``max`` infer int_uniform or uniform, ``q`` q_uniform).
  W&B's ``log_uniform`` (min/max are *exponents*) is rejected on purpose.
* Optuna: ``{type: float|int|categorical, low, high, log, step, choices}`` (the ``optuna ask
  --search-space`` vocabulary).

Groups may also be nested (``adapter: {rank: {...}}`` or W&B's ``adapter: {parameters: {rank: {...}}}``);
they flatten to the same dotted names, which are also the Optuna param names and MLflow param keys.

Each definition becomes a :class:`Dimension`. Constants are not searched: they are applied to the
base config like any other override. A trial draws only the parameters its config reads
(:class:`sweeps.conditional.Plan`): a full fine-tune holds no ``adapter.rank``. This module never imports optuna
at import time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Iterator, Mapping, cast

from flora.errors import ConfigError

Scalar = (str, int, float, bool, type(None))

W_KEYS = {"value", "values", "distribution", "min", "max", "q"}
O_KEYS = {"type", "low", "high", "log", "step", "choices"}
DISTRIBUTIONS = ("constant", "categorical", "int_uniform", "uniform", "q_uniform", "log_uniform_values")
# Values of one categorical parameter. Validation builds a TrialConfig for each value (~1.5 ms), and Optuna
# stores the whole list with every trial's parameter (RDBStorage's trial_params.distribution_json), so a list
# of 10^5 values costs minutes to check and megabytes per trial; no sweep runs 1000 trials on one parameter.
MAX_CHOICES = 1000
_WHY_CHOICES = "each is checked as a trial config and stored with every trial; sample a range instead"
# W&B names we deliberately do not map; each gets a pointed message instead of "unknown".
_UNSUPPORTED = ("q_log_uniform", "q_log_uniform_values", "inv_log_uniform", "inv_log_uniform_values", "normal",
                "q_normal", "log_normal", "q_log_normal", "beta", "q_beta")


class SpecError(ConfigError):
    """A sweep spec is invalid. ``key`` is the spec path, e.g. ``parameters.adapter.rank.values[1]``."""


@dataclass(frozen=True)
class Dimension:
    """One parameter. ``kind``: constant | categorical | int | float.

    ``where`` maps the role of each bound to its spec path suffix (``min``/``low``, ``values``/``choices``)
    so later checks can name the exact key the user wrote.
    """

    name: str
    kind: str
    value: Any = None  # constant
    choices: tuple = ()  # categorical
    low: float | int | None = None
    high: float | int | None = None
    step: float | int | None = None
    log: bool = False
    where: dict = field(default_factory=dict, compare=False)

    @property
    def searched(self) -> bool:
        return self.kind != "constant"

    def distribution(self):
        """The Optuna distribution (define-and-run ``study.ask({name: dist})``)."""
        from optuna.distributions import CategoricalDistribution, FloatDistribution, IntDistribution

        if self.kind == "categorical":
            return CategoricalDistribution(list(self.choices))
        if self.kind == "int":
            return IntDistribution(int(self.low), int(self.high), log=self.log, step=int(self.step or 1))
        if self.kind == "float":
            return FloatDistribution(float(self.low), float(self.high), log=self.log, step=self.step)
        raise ValueError(f"{self.name} is a constant, not a distribution")

    def grid_values(self) -> list | None:
        """All values, for grid/bruteforce; None when the dimension is continuous."""
        if self.kind == "constant":
            return [self.value]
        if self.kind == "categorical":
            return list(self.choices)
        if self.kind == "int" and not self.log:
            assert self.low is not None and self.high is not None  # int/float dimensions come from _range
            return list(range(int(self.low), int(self.high) + 1, int(self.step or 1)))
        if self.kind == "float" and self.step:
            assert self.low is not None and self.high is not None  # int/float dimensions come from _range
            n = int(round((self.high - self.low) / self.step))
            return [round(self.low + i * self.step, 12) for i in range(n + 1)]
        return None

    def grid_count(self) -> int | None:
        """``len(grid_values())`` without building the list: an int range may hold 10^12 values."""
        if self.kind == "constant":
            return 1
        if self.kind == "categorical":
            return len(self.choices)
        if self.kind == "int" and not self.log:
            assert self.low is not None and self.high is not None  # int/float dimensions come from _range
            return (int(self.high) - int(self.low)) // int(self.step or 1) + 1
        if self.kind == "float" and self.step:
            assert self.low is not None and self.high is not None  # int/float dimensions come from _range
            return int(round((self.high - self.low) / self.step)) + 1
        return None

    def probes(self) -> Iterator[tuple[str, Any]]:
        """(spec path suffix, value) pairs that bound the dimension: each choice, or both ends."""
        if self.kind == "constant":
            yield self.where.get("value", "value"), self.value
        elif self.kind == "categorical":
            key = self.where.get("choices", "values")
            for i, c in enumerate(self.choices):
                yield f"{key}[{i}]", c
        else:
            yield self.where.get("low", "min"), self.low
            yield self.where.get("high", "max"), self.high


# ----------------------------------------------------------------------------------------------------------------
# Parsing

def flatten_parameters(raw: Any, path: str = "parameters") -> dict[str, tuple[str, dict]]:
    """Dotted name -> (spec path, definition mapping), walking nested groups. Raises SpecError."""
    if not isinstance(raw, Mapping) or not raw:
        raise SpecError(path, "expected a non-empty mapping of dotted config keys to definitions like {values: [...]}")
    out: dict[str, tuple[str, dict]] = {}

    def walk(node: Mapping, prefix: str, spath: str) -> None:
        for k, v in node.items():
            if not isinstance(k, str) or not k:
                raise SpecError(f"{spath}", f"parameter names must be non-empty strings, got {k!r}")
            name, kpath = f"{prefix}{k}", f"{spath}.{k}"
            if not isinstance(v, Mapping):
                raise SpecError(kpath, f"expected a definition like {{value: ...}} or {{values: [...]}}, got {v!r}")
            keys = set(v)
            if keys & (W_KEYS | O_KEYS) or not keys:
                if name in out:
                    raise SpecError(kpath, f"{name!r} is defined twice (dotted and nested)")
                out[name] = (kpath, dict(v))
            elif keys == {"parameters"} and isinstance(v["parameters"], Mapping):
                walk(v["parameters"], f"{name}.", f"{kpath}.parameters")  # W&B nested form
            elif all(isinstance(x, Mapping) for x in v.values()):
                walk(v, f"{name}.", kpath)  # bare nesting: adapter: {rank: {...}}
            else:
                bad = sorted(str(x) for x in keys if not isinstance(v[x], Mapping))
                raise SpecError(f"{kpath}.{bad[0]}", f"unknown key: a definition uses {sorted(W_KEYS)} (W&B) or "
                                                    f"{sorted(O_KEYS)} (Optuna); a nested parameter needs a "
                                                    f"definition like {{value: ...}}")

    walk(raw, "", path)
    return out


def _number(d: Mapping, key: str, path: str, integer: bool = False) -> float | int:
    v = d.get(key)
    if isinstance(v, str):  # PyYAML reads 1e-5 (no dot) as a string
        try:
            v = float(v)
        except ValueError:
            pass
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (isinstance(v, float) and not math.isfinite(v)):
        raise SpecError(f"{path}.{key}", f"expected a {'whole ' if integer else ''}number, got {d.get(key)!r}")
    if integer:
        if isinstance(v, float) and not v.is_integer():
            raise SpecError(f"{path}.{key}", f"expected a whole number, got {v!r}")
        return int(v)
    return v


def _only(d: Mapping, allowed: set[str], path: str, what: str) -> None:
    for k in d:
        if k not in allowed:
            hint = " (W&B and Optuna keys cannot be mixed)" if k in W_KEYS | O_KEYS else ""
            raise SpecError(f"{path}.{k}", f"not used by {what}{hint}; allowed here: {sorted(allowed)}")


def _choices(d: Mapping, key: str, path: str) -> tuple:
    v = d.get(key)
    if not isinstance(v, list) or not v:
        raise SpecError(f"{path}.{key}", f"expected a non-empty list, got {v!r}")
    if len(v) > MAX_CHOICES:
        raise SpecError(f"{path}.{key}", f"has {len(v):,} values, more than {MAX_CHOICES:,}: {_WHY_CHOICES}")
    for i, c in enumerate(v):
        if not isinstance(c, Scalar):
            raise SpecError(f"{path}.{key}[{i}]", f"choices must be scalars (str, number, bool, null), got {c!r}")
    seen: set = set()
    for i, c in enumerate(v):  # one set lookup each: comparing with every earlier value took minutes at 10^5
        if (type(c), c) in seen:  # 1, 1.0 and True are different choices
            raise SpecError(f"{path}.{key}[{i}]", f"duplicate choice {c!r}")
        seen.add((type(c), c))
    return tuple(v)


def _range(name: str, path: str, lo_key: str, hi_key: str, lo, hi, *, integer: bool, step=None, log=False,
           step_key: str = "step") -> Dimension:
    if lo > hi or (lo == hi and not integer):
        raise SpecError(f"{path}.{hi_key}", f"must be {'>=' if integer else '>'} {lo_key} ({lo}), got {hi}")
    if log and lo <= 0:
        raise SpecError(f"{path}.{lo_key}", f"a log scale needs {lo_key} > 0, got {lo}")
    if step is not None:
        if step <= 0:
            raise SpecError(f"{path}.{step_key}", f"must be > 0, got {step}")
        if log:
            raise SpecError(f"{path}.{step_key}", "cannot be combined with a log scale")
        n = (hi - lo) / step
        if abs(n - round(n)) > 1e-9:
            raise SpecError(f"{path}.{step_key}", f"({hi_key} - {lo_key}) = {hi - lo} is not a multiple of {step}")
    where = {"low": lo_key, "high": hi_key}
    return Dimension(name, "int" if integer else "float", low=lo, high=hi, step=step, log=log, where=where)


def parse_dimension(name: str, path: str, d: Mapping) -> Dimension:
    """One definition -> Dimension; every error names ``path`` plus the offending key."""
    if "type" in d:
        return _parse_optuna(name, path, d)
    if not set(d) & W_KEYS:
        raise SpecError(path, "empty definition; give value, values, or a distribution with min/max")
    dist = d.get("distribution")
    if dist is None:  # W&B infers the distribution from the keys present
        if "value" in d:
            dist = "constant"
        elif "values" in d:
            dist = "categorical"
        elif "q" in d:
            dist = "q_uniform"
        elif "min" in d and "max" in d:
            ints = all(isinstance(d[k], int) and not isinstance(d[k], bool) for k in ("min", "max"))
            dist = "int_uniform" if ints else "uniform"
        else:
            raise SpecError(path, "give value, values, or min and max (with an optional distribution)")
    if dist == "log_uniform":
        raise SpecError(f"{path}.distribution", "W&B's log_uniform takes *exponents* (samples e^min..e^max); "
                                               "use log_uniform_values with the actual bounds, e.g. min: 1.0e-5")
    if dist in _UNSUPPORTED or dist not in DISTRIBUTIONS:
        raise SpecError(f"{path}.distribution", f"unsupported distribution {dist!r}; choose from {list(DISTRIBUTIONS)}")
    base = {"distribution"}
    if dist == "constant":
        _only(d, base | {"value"}, path, "a constant")
        if "value" not in d or not isinstance(d["value"], Scalar):
            raise SpecError(f"{path}.value", f"a constant needs a scalar value, got {d.get('value')!r}")
        return Dimension(name, "constant", value=d["value"], where={"value": "value"})
    if dist == "categorical":
        _only(d, base | {"values"}, path, "a categorical")
        return Dimension(name, "categorical", choices=_choices(d, "values", path), where={"choices": "values"})
    if dist == "int_uniform":
        _only(d, base | {"min", "max"}, path, "int_uniform")
        lo, hi = _number(d, "min", path, True), _number(d, "max", path, True)
        return _range(name, path, "min", "max", lo, hi, integer=True)
    if dist == "uniform":
        _only(d, base | {"min", "max"}, path, "uniform")
        lo, hi = float(_number(d, "min", path)), float(_number(d, "max", path))
        return _range(name, path, "min", "max", lo, hi, integer=False)
    if dist == "q_uniform":
        _only(d, base | {"min", "max", "q"}, path, "q_uniform")
        lo, hi, q = _number(d, "min", path), _number(d, "max", path), _number(d, "q", path)
        if all(isinstance(d[k], int) and not isinstance(d[k], bool) for k in ("min", "max", "q")):
            return _range(name, path, "min", "max", int(lo), int(hi), integer=True, step=int(q), step_key="q")
        return _range(name, path, "min", "max", float(lo), float(hi), integer=False, step=float(q), step_key="q")
    # log_uniform_values
    _only(d, base | {"min", "max"}, path, "log_uniform_values")
    lo, hi = float(_number(d, "min", path)), float(_number(d, "max", path))
    return _range(name, path, "min", "max", lo, hi, integer=False, log=True)


def _parse_optuna(name: str, path: str, d: Mapping) -> Dimension:
    t = d["type"]
    if t == "categorical":
        _only(d, {"type", "choices"}, path, "type: categorical")
        return Dimension(name, "categorical", choices=_choices(d, "choices", path), where={"choices": "choices"})
    if t not in ("int", "float"):
        raise SpecError(f"{path}.type", f"must be float, int or categorical, got {t!r}")
    _only(d, {"type", "low", "high", "log", "step"}, path, f"type: {t}")
    log = d.get("log", False)
    if not isinstance(log, bool):
        raise SpecError(f"{path}.log", f"expected true or false, got {log!r}")
    integer = t == "int"
    lo, hi = _number(d, "low", path, integer), _number(d, "high", path, integer)
    step = _number(d, "step", path, integer) if d.get("step") is not None else None
    if not integer:
        lo, hi = float(lo), float(hi)
    return _range(name, path, "low", "high", lo, hi, integer=integer, step=step, log=log)


def parse_space(raw: Any) -> list[Dimension]:
    """The ``parameters`` section -> Dimensions (spec order)."""
    return [parse_dimension(name, path, d) for name, (path, d) in flatten_parameters(raw).items()]


# ----------------------------------------------------------------------------------------------------------------
# Using a space

def searched(dims: list[Dimension]) -> list[Dimension]:
    return [d for d in dims if d.searched]


def constants(dims: list[Dimension]) -> dict[str, Any]:
    return {d.name: d.value for d in dims if not d.searched}


def distributions(dims: list[Dimension]) -> dict:
    """Name -> Optuna distribution for the searched dimensions."""
    return {d.name: d.distribution() for d in searched(dims)}


def grid(dims: list[Dimension]) -> dict[str, list] | None:
    """Name -> values for GridSampler, or None if some searched dimension is continuous."""
    out = {}
    for d in searched(dims):
        v = d.grid_values()
        if v is None:
            return None
        out[d.name] = v
    return out


def grid_size(dims: list[Dimension]) -> int | None:
    """Points of the grid, or None if some searched dimension is continuous; counted, never built."""
    counts = [d.grid_count() for d in searched(dims)]
    return None if None in counts else math.prod(cast("list[int]", counts))  # no None left


def resolve(base: Mapping[str, Any], dims: list[Dimension], params: Mapping[str, Any], seed: int | None = None,
            cases: Mapping[str, Mapping[Any, Mapping[str, Any]]] | None = None) -> dict:
    """The nested TrialConfig dict for one trial: base + constants + sampled params (+ the replicate's seed),
    then the ``cases`` of the values it has (:func:`apply_cases`)."""
    from flora.config import apply_overrides

    overrides = {**constants(dims), **params}
    if seed is not None:
        overrides["seed"] = seed
    if cases:
        overrides = apply_cases(base, overrides, cases)
    return apply_overrides(base, overrides)


def _lookup(base: Mapping[str, Any], dotted: str) -> Any:
    """A dotted key's value in a nested base dict, else the TrialConfig default."""
    import dataclasses

    from flora.config import TrialConfig

    node: Any = base
    for part in dotted.split("."):
        if not isinstance(node, Mapping) or part not in node:
            node = None
            break
        node = node[part]
    if node is not None:
        return node
    obj: Any = TrialConfig()
    for part in dotted.split("."):
        obj = getattr(obj, part) if dataclasses.is_dataclass(obj) and hasattr(obj, part) else None
    return obj


def apply_cases(base: Mapping[str, Any], overrides: Mapping[str, Any],
                cases: Mapping[str, Mapping[Any, Mapping[str, Any]]]) -> dict[str, Any]:
    """Per-value settings of one parameter (a spec's ``cases``), for protocols whose numbers differ per task.

    ``cases: {env.name: {cheetah-run: {psi0.queries: 500, query.budget: {low: 20, high: 50}}}}``: a trial on
    cheetah-run gets psi0.queries 500, and its symbolic ``query.budget`` choice ``low``/``high`` (a categorical
    parameter) becomes 20/50. Plain values override the base; mappings translate a parameter's symbolic value.
    """
    out = dict(overrides)
    for key, table in cases.items():
        value = out[key] if key in out else _lookup(base, key)
        for dotted, setting in (table.get(value) or {}).items():
            if isinstance(setting, Mapping):
                if dotted not in out:  # the base alone (no trial drawn yet): nothing to translate
                    continue
                symbol = out[dotted]
                if symbol not in setting:
                    raise SpecError(f"cases.{key}.{value}.{dotted}", f"has no value for {dotted}={symbol!r}; "
                                                                    f"it maps {sorted(map(str, setting))}")
                out[dotted] = setting[symbol]
            else:
                out[dotted] = setting
    return out


def effective_key(configs: list) -> str:
    """Hash of what a trial computes, for the replicate TrialConfigs of one trial.

    Fields the resolved method never reads (:meth:`flora.config.TrialConfig.unread_fields`) are dropped, so grid
    points that differ only there are recognised as one computation (sweeps.controller reuses the result, tagged
    ``flora.reused_from``); ``method``/``adapter.kind``/``scheme.kind`` collapse to the resolved (adapter, scheme)
    pair.
    """
    import hashlib
    import json

    from flora.config import flatten, to_dict

    rows = []
    for cfg in configs:
        flat = flatten(to_dict(cfg))
        for k in ("method", "adapter.kind", "scheme.kind", *cfg.unread_fields()):
            flat.pop(k, None)
        flat["adapter.resolved"], flat["scheme.resolved"] = cfg.adapter_kind, cfg.scheme_kind
        rows.append(flat)
    return hashlib.sha256(json.dumps(rows, sort_keys=True, default=str).encode()).hexdigest()[:16]
