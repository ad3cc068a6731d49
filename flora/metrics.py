"""Metric sinks: an injected two-method interface that learners and trials log through.

Core code never imports a tracking backend. MLflow (and Optuna pruning, which forwards to ``trial.report``) are
further sinks written outside ``flora/``; :class:`FanoutSink` sends one stream to several of them.
"""

from __future__ import annotations

import json
import math
import os
from typing import Mapping, Protocol, runtime_checkable


@runtime_checkable
class MetricSink(Protocol):
    """Receives scalar metrics. ``step`` is the x-axis (feedback round, labels used, env step: the caller's choice)."""

    def log(self, metrics: Mapping[str, float], step: int) -> None: ...

    def close(self) -> None: ...


def _scalars(metrics: Mapping[str, float]) -> dict[str, float]:
    """Plain ``str -> float`` copy (numpy scalars and ints become floats; a non-scalar fails here, not in a backend)."""
    out = {}
    for k, v in metrics.items():
        if not isinstance(k, str):
            raise TypeError(f"metric names must be str, got {k!r}")
        out[k] = float(v)
    return out


class NullSink:
    """Discards everything (the default when nobody listens)."""

    def log(self, metrics: Mapping[str, float], step: int) -> None:
        pass

    def close(self) -> None:
        pass


class MemorySink:
    """Keeps every record in memory; for tests and for trials that return their final metrics.

    Attributes:
      records: list of (step, {name: value}) in logging order.
    """

    def __init__(self) -> None:
        self.records: list[tuple[int, dict[str, float]]] = []

    def log(self, metrics: Mapping[str, float], step: int) -> None:
        self.records.append((int(step), _scalars(metrics)))

    def last(self, key: str | None = None):
        """The most recent record's dict, or with ``key`` the most recent value logged under that name.

        Raises:
          LookupError: nothing (or nothing under ``key``) was logged.
        """
        if key is None:
            if not self.records:
                raise LookupError("MemorySink is empty")
            return dict(self.records[-1][1])
        for _, metrics in reversed(self.records):
            if key in metrics:
                return metrics[key]
        raise LookupError(f"no metric {key!r} was logged")

    def close(self) -> None:
        pass


class JsonlSink:
    """Appends one JSON object per :meth:`log` to ``path``: ``{"step": 3, "pref_acc/target": 0.81, ...}``.

    Each line is flushed at once, so a crashed trial keeps what it logged. Non-finite values are written as
    ``null`` to keep every line strict JSON. ``step`` is reserved and may not be a metric name.
    """

    def __init__(self, path: str | os.PathLike[str]):
        self.path = os.fspath(path)
        parent = os.path.dirname(self.path)
        if parent:
            os.makedirs(parent, exist_ok=True)
        self._file = open(self.path, "a", encoding="utf-8")

    def log(self, metrics: Mapping[str, float], step: int) -> None:
        values = _scalars(metrics)
        if "step" in values:
            raise ValueError("'step' is reserved in JsonlSink records; rename the metric")
        if self._file.closed:
            raise ValueError(f"JsonlSink({self.path!r}) is closed")
        record = {"step": int(step), **{k: (v if math.isfinite(v) else None) for k, v in values.items()}}
        self._file.write(json.dumps(record, allow_nan=False) + "\n")
        self._file.flush()

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> "JsonlSink":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class FanoutSink:
    """Forwards every call to each of ``sinks``, in order. ``close`` closes all, then re-raises the first error."""

    def __init__(self, *sinks: MetricSink):
        self.sinks = tuple(sinks)

    def log(self, metrics: Mapping[str, float], step: int) -> None:
        for s in self.sinks:
            s.log(metrics, step)

    def close(self) -> None:
        first: BaseException | None = None
        for s in self.sinks:
            try:
                s.close()
            except Exception as exc:  # close the rest before reporting
                first = first or exc
        if first is not None:
            raise first
