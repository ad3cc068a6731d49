"""Training schemes: how labels train the ensemble. ``SCHEMES`` maps the config name to the class."""

from __future__ import annotations

from flora.config import SchemeConfig
from flora.errors import ConfigError
from flora.rewards.schemes.base import FitContext, QueryNeeds, TrainingScheme
from flora.rewards.schemes.cotrain import CotrainScheme
from flora.rewards.schemes.supervised import SupervisedScheme
from flora.rewards.schemes.surf import SurfScheme
from flora.types import Preferences

SCHEMES: dict[str, type] = {"supervised": SupervisedScheme, "surf": SurfScheme, "cotrain": CotrainScheme}


def scheme_class(kind: str) -> type[TrainingScheme]:
    """The scheme class called ``kind`` (``TrialConfig.scheme_kind``)."""
    if not kind:
        raise ConfigError("scheme.kind", "unresolved (empty); pass TrialConfig.scheme_kind")
    if kind not in SCHEMES:
        raise ConfigError("scheme.kind", f"unknown scheme {kind!r}; choose from {list(SCHEMES)}")
    return SCHEMES[kind]


def query_needs(kind: str, cfg: SchemeConfig | None, segment: int) -> QueryNeeds:
    """What scheme ``kind`` needs from each feedback round's queries of ``segment`` steps (its ``query_needs``)."""
    return scheme_class(kind).query_needs(cfg or SchemeConfig(), segment)


def make_scheme(kind: str, cfg: SchemeConfig | None = None, d_orig: Preferences | None = None) -> TrainingScheme:
    """A scheme by name (``TrialConfig.scheme_kind``). ``d_orig`` is required by, and only used by, cotrain."""
    scheme_class(kind)
    cfg = cfg or SchemeConfig()
    if kind == "cotrain":
        return CotrainScheme(cfg, d_orig)
    return SCHEMES[kind](cfg)


__all__ = ["SCHEMES", "CotrainScheme", "FitContext", "QueryNeeds", "SupervisedScheme", "SurfScheme", "TrainingScheme",
           "make_scheme", "query_needs", "scheme_class"]
