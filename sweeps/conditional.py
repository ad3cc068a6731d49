"""Conditional parameters: a trial draws only the parameters its resolved config reads.

A full fine-tune never reads ``adapter.rank``; drawing it anyway gives optuna-dashboard's importance and plots
values that changed no computation. :class:`Plan` orders a space's parameters (those that decide what is read
first) and skips, per trial, the ones :meth:`flora.config.TrialConfig.unread_fields` names; :func:`suggest`
draws one :class:`~sweeps.space.Dimension` through Optuna's public ``suggest_*``; :func:`grid_classes` groups
grid points by the params a trial at each would hold (sweeps.recovery counts grid coverage with it).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

from flora.errors import ConfigError
from sweeps.space import Dimension, resolve, searched

@dataclass(frozen=True, eq=False)
class Plan:
    """In which order a trial's parameters are drawn, and which it skips.

    A parameter the trial's resolved method never reads (:meth:`flora.config.TrialConfig.unread_fields`, e.g.
    ``adapter.rank`` of a full fine-tune) is not drawn at all, so it does not exist on that trial: Optuna's
    importance and the dashboard's plots then see only values that changed a computation. Whether a parameter
    is read depends on others (``method``, ``adapter.kind``, ``scheme.kind``, ``mode``, ``oracle.kind``), so
    ``order`` puts every parameter that is always drawn first and the ``conditional`` ones last, and each
    conditional one is checked against the config that the values drawn so far imply. Build it once per sweep
    with :func:`plan`.
    """

    base: Mapping[str, Any]
    dims: tuple[Dimension, ...]
    cases: Mapping[str, Any] | None
    order: tuple[Dimension, ...]
    conditional: frozenset[str]
    _unread: dict = field(default_factory=dict, repr=False)

    def unread(self, params: Mapping[str, Any]) -> frozenset[str] | None:
        """``unread_fields()`` of the config ``params`` imply (base + constants + params), or None when that
        config is invalid."""
        from flora.config import trial_config

        key: tuple | None = params_key(params)
        try:
            if key in self._unread:
                return self._unread[key]
        except TypeError:  # no Dimension yields an unhashable value, but a cache must never fail a draw
            key = None
        try:
            out: frozenset[str] | None = trial_config(resolve(self.base, list(self.dims), params, None,
                                                              self.cases)).unread_fields()
        except ConfigError:
            out = None
        if key is not None:
            if len(self._unread) > 4096:  # continuous parameters make every key new; keep the cache bounded
                self._unread.clear()
            self._unread[key] = out
        return out

    def draw(self, pick) -> dict[str, Any]:
        """The params of one trial: ``pick(dimension)`` gives each value (a suggestion on an Optuna trial, or a
        grid point's value), called in ``order`` and only for parameters the trial reads. Where the values so
        far make an invalid config, the rest are drawn all the same: the trial then fails at launch with
        every value it would have had before parameters were conditional."""
        params: dict[str, Any] = {}
        for d in self.order:
            if d.name in self.conditional and d.name in (self.unread(params) or ()):
                continue
            params[d.name] = pick(d)
        return params


def plan(base: Mapping[str, Any], dims: list[Dimension],
         cases: Mapping[str, Mapping[Any, Mapping[str, Any]]] | None = None) -> Plan:
    """The :class:`Plan` of a space, from the configs of the base and of each single value of a searched
    parameter (each choice, or both ends of a range; the spec checks already build each of these):

    * a parameter *decides* when its values leave different fields unread (``method``, ``adapter.kind``,
      ``oracle.kind``, whichever holds the deciding value), or when one of its values makes no valid config
      (nothing can be said of it then). It is always drawn, even where it is itself unread (a scripted
      ``oracle.kind``): its value is what the rest depends on;
    * any other parameter that some of these configs leave unread is *conditional*: drawn after all the
      others, and only where the trial's config reads it.
    """
    dims = list(dims)
    p = Plan(base, tuple(dims), cases, (), frozenset())
    seen: set[str] = set(p.unread({}) or ())
    deciding: set[str] = set()
    for d in searched(dims):
        sets = [p.unread({d.name: value}) for _, value in d.probes()]
        if None in sets or len(set(sets)) > 1:
            deciding.add(d.name)
        for s in sets:
            seen |= s or set()
    conditional = frozenset(seen & {d.name for d in searched(dims)} - deciding)
    order = tuple([d for d in searched(dims) if d.name not in conditional]
                  + [d for d in searched(dims) if d.name in conditional])
    return Plan(base, tuple(dims), cases, order, conditional, p._unread)


def suggest(trial, d: Dimension) -> Any:
    """Draw ``d`` on an Optuna trial through its public ``suggest_*``: the same distribution as
    :meth:`Dimension.distribution`, so studies asked either way stay compatible."""
    if d.kind == "categorical":
        return trial.suggest_categorical(d.name, list(d.choices))
    if d.kind not in ("int", "float"):
        raise ValueError(f"{d.name} is a constant, not a distribution")
    assert d.low is not None and d.high is not None  # int/float dimensions come from _range
    if d.kind == "int":
        return trial.suggest_int(d.name, int(d.low), int(d.high), step=int(d.step or 1), log=d.log)
    return trial.suggest_float(d.name, float(d.low), float(d.high), step=d.step, log=d.log)


def grid_classes(p: Plan, g: Mapping[str, list]) -> dict[tuple, int]:
    """Grid points by the params a trial at each would hold (:meth:`Plan.draw`, as a sorted tuple), each with its
    count of points: a full fine-tune's points that differ only in ``adapter.rank`` are one class of several."""
    import itertools

    names = sorted(g)
    out: dict[tuple, int] = {}
    for values in itertools.product(*(g[n] for n in names)):
        point = dict(zip(names, values))
        key = params_key(p.draw(lambda d: point[d.name]))
        out[key] = out.get(key, 0) + 1
    return out


def params_key(params: Mapping[str, Any]) -> tuple:
    """A trial's params as a hashable, order-free key (names are unique, so sorting by name is total)."""
    return tuple(sorted(params.items(), key=lambda kv: kv[0]))
