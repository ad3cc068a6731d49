"""Training schemes: how labels train the ensemble. ``SCHEMES`` maps the config name to the class."""

from __future__ import annotations

from flora.config import SchemeConfig
from flora.errors import ConfigError
from flora.rewards.schemes.base import FitContext, TrainingScheme
from flora.rewards.schemes.cotrain import CotrainScheme
from flora.rewards.schemes.supervised import SupervisedScheme
from flora.rewards.schemes.surf import SurfScheme
from flora.types import Preferences

SCHEMES: dict[str, type] = {"supervised": SupervisedScheme, "surf": SurfScheme, "cotrain": CotrainScheme}


def make_scheme(kind: str, cfg: SchemeConfig | None = None, d_orig: Preferences | None = None) -> TrainingScheme:
    """A scheme by name (``TrialConfig.scheme_kind``). ``d_orig`` is required by, and only used by, cotrain."""
    if not kind:
        raise ConfigError("scheme.kind", "unresolved (empty); pass TrialConfig.scheme_kind")
    if kind not in SCHEMES:
        raise ConfigError("scheme.kind", f"unknown scheme {kind!r}; choose from {list(SCHEMES)}")
    cfg = cfg or SchemeConfig()
    if kind == "cotrain":
        return CotrainScheme(cfg, d_orig)
    return SCHEMES[kind](cfg)


__all__ = ["SCHEMES", "CotrainScheme", "FitContext", "SupervisedScheme", "SurfScheme", "TrainingScheme", "make_scheme"]
