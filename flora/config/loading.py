"""Dicts, YAML and ``--set`` overrides to and from configs, with every error naming its dotted key."""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Sequence

from pydantic import ValidationError

from flora.config.trial import TrialConfig
from flora.errors import ConfigError
from flora.validation import dotted, error_message, keys_at

# Keys of earlier releases, so that an old spec or config names its new key instead of failing as unknown.
RENAMED = {**{f"scheme.surf_{k}": f"scheme.surf.{k}" for k in ("tau", "mu", "crop", "iter_factor", "max_iterations",
                                                              "unlabelled_ratio")},
           "scheme.surf_lambda": "scheme.surf.lambda_u", "scheme.cotrain_weight": "scheme.cotrain.weight"}


def to_dict(cfg: Any) -> dict[str, Any]:
    """Nested plain dict (tuples become lists) - the YAML form."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = to_dict(v)
        elif isinstance(v, tuple):
            out[f.name] = list(v)
        else:
            out[f.name] = v
    return out


def flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """{"adapter": {"rank": 8}} -> {"adapter.rank": 8}."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def config_error(exc: ValidationError, cls: Any, prefix: str = "") -> ConfigError:
    """The first schema error of ``exc`` as one ConfigError naming its dotted key (and, for an unknown key, the
    keys valid there or the key it was renamed to)."""
    err = exc.errors()[0]
    key = dotted(err["loc"], prefix)
    message = error_message(err)
    if message == "unknown key":
        if key in RENAMED:
            return ConfigError(key, f"renamed to {RENAMED[key]}")
        parts = [str(p) for p in err["loc"][:-1]]
        message = f"unknown key; valid keys here are {keys_at(cls, parts)}"
    return ConfigError(key, message)


def from_dict(cls: type, data: Mapping[str, Any] | None, prefix: str = "") -> Any:
    """Build config class ``cls`` from a nested dict; unknown keys and bad values name their dotted path."""
    if data is not None and not isinstance(data, Mapping):
        raise ConfigError(prefix.rstrip("."), f"expected a mapping, got {data!r}")
    try:
        return cls(**dict(data or {}))
    except ValidationError as exc:
        raise config_error(exc, cls, prefix) from None


def apply_overrides(data: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """Set dotted keys in a nested dict copy: {"adapter.rank": 8} -> data["adapter"]["rank"] = 8."""
    out = _deep_copy(data)
    for key, value in overrides.items():
        parts = key.split(".")
        node = out
        for p in parts[:-1]:
            nxt = node.setdefault(p, {})
            if not isinstance(nxt, dict):
                raise ConfigError(key, f"{p!r} is not a section")
            node = nxt
        node[parts[-1]] = value
    return out


def parse_sets(items: Sequence[str] | None) -> dict[str, Any]:
    """``--set key=value`` items as dotted overrides for :func:`apply_overrides`; each value is parsed as YAML by
    flora's bounded loader (``3`` an int, ``[4, 8]`` a list, ``abc`` a string), and any failure is one ConfigError
    naming the key."""
    from flora.safe_yaml import load_text

    out: dict[str, Any] = {}
    for item in items or ():
        if "=" not in item:
            raise ConfigError(item, "--set takes key=value")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = load_text(v, f"--set value {v[:80]!r}")
        except ConfigError as exc:
            raise ConfigError(k.strip(), str(exc)) from None
    return out


def _deep_copy(d: Mapping[str, Any]) -> dict[str, Any]:
    return {k: _deep_copy(v) if isinstance(v, Mapping) else v for k, v in d.items()}


def trial_config(data: Mapping[str, Any] | None = None, **overrides: Any) -> TrialConfig:
    """Validated TrialConfig from a nested dict plus dotted overrides (``**{"adapter.rank": 8}``)."""
    cfg: TrialConfig = from_dict(TrialConfig, apply_overrides(data or {}, overrides))
    return cfg
