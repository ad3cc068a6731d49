"""A sweep's trial configs checked before anything runs: the base, every parameter bound and choice, every
combination of bounds when there are few, and the per-value ``cases`` (:func:`sweeps.space.apply_cases`). Every
failure is a :class:`~sweeps.space.SpecError` naming the spec path the user wrote."""

from __future__ import annotations

import itertools
from typing import TYPE_CHECKING, Any, Mapping, cast

from flora.errors import ConfigError
from sweeps.space import Dimension, SpecError, resolve, searched

if TYPE_CHECKING:
    from sweeps.spec import Sweep

_COMBO_LIMIT = 512  # check every combination of bounds when there are at most this many



def _build(base: Mapping, dims, params: Mapping, seed, cases=None) -> None:
    from flora.config import trial_config

    trial_config(resolve(base, list(dims), params, seed, cases))


def check_cases(cases: Mapping, dims) -> dict:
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
