"""Adapters: what part of ψ trains. ``ADAPTERS`` maps the config name to the class (unknown names raise)."""

from __future__ import annotations

from flora.config import AdapterConfig
from flora.errors import ConfigError
from flora.rewards.adapters.base import Adapter
from flora.rewards.adapters.full import FullAdapter
from flora.rewards.adapters.lora import LoRAAdapter, LoRALinear

ADAPTERS: dict[str, type] = {"lora": LoRAAdapter, "full": FullAdapter}


def make_adapter(cfg: AdapterConfig, seed: int = 0, kind: str | None = None) -> Adapter:
    """A fresh (unattached) adapter from ``cfg``.

    ``kind`` overrides ``cfg.kind``; one of them must be resolved (``TrialConfig.adapter_kind``), since an
    empty kind means "taken from the method" and only the trial config knows the method.
    """
    kind = kind or cfg.kind
    if not kind:
        raise ConfigError("adapter.kind", "unresolved (empty); pass TrialConfig.adapter_kind")
    if kind not in ADAPTERS:
        raise ConfigError("adapter.kind", f"unknown adapter {kind!r}; choose from {list(ADAPTERS)}")
    if kind == "lora":
        return LoRAAdapter(rank=cfg.rank, alpha=cfg.alpha, targets=cfg.targets, seed=seed)
    return ADAPTERS[kind]()


__all__ = ["ADAPTERS", "Adapter", "FullAdapter", "LoRAAdapter", "LoRALinear", "make_adapter"]
