"""How far a long build is: a bank's env steps, ψ0's labels, an agent's env steps, without tying the core to a
terminal.

A trial's caller decides where progress goes, as one injected value (:data:`Progress`):

* ``True``: a tqdm bar on stderr (``flora adapt``, ``flora bank collect``: a person at a terminal);
* ``False``: nowhere;
* a :data:`WorkFn` ``work(stage, done, total)``: a callback. Sweeps pass one that forwards to the sweep's
  controller through the trial's metric channel (orchestration.executors), because a trial on a Ray worker has no
  terminal of its own: its tqdm would reach the driver as interleaved log lines.

Work reports are never metrics: nothing here reaches a :class:`flora.metrics.MetricSink` unless the callback
sends it there, and whoever does strips them again before logging.
"""

from __future__ import annotations

import sys
from contextlib import contextmanager
from typing import Any, Callable, Iterator, Union

WorkFn = Callable[[str, int, int], None]
"""``work(stage, done, total)``: ``done`` of ``total`` units of ``stage`` (e.g. ``"collect walker-walk"``)."""

Progress = Union[bool, WorkFn]


class Meter:
    """The part of a tqdm bar the core uses (``update``, ``set_postfix``, ``close``), for any :data:`Progress`.

    The callback form hears ``(stage, initial, total)`` when the meter opens and ``(stage, total, total)`` when it
    closes, so a listener sees a build from its start and knows when it ended; in between, at most one report per
    ``every`` units (a Ray trial's report is a remote call: one per env step would cost more than the step).
    """

    def __init__(self, progress: Progress, stage: str, total: int, unit: str = "it", initial: int = 0,
                 every: int = 1):
        self.stage, self.total, self.done, self.every = stage, int(total), int(initial), max(1, int(every))
        self._bar: Any = None
        self._report: WorkFn | None = None
        self._sent = self.done
        if progress is True:
            from tqdm import tqdm

            self._bar = tqdm(total=total, initial=initial, desc=stage, unit=unit, file=sys.stderr, mininterval=1.0)
        elif callable(progress):
            self._report = progress
            progress(stage, self.done, self.total)

    def update(self, n: int = 1) -> None:
        self.done = min(self.total, self.done + int(n))
        if self._bar is not None:
            self._bar.update(n)
        elif self._report is not None and self.done - self._sent >= self.every:
            self._sent = self.done
            self._report(self.stage, self.done, self.total)

    def set_postfix(self, **values: Any) -> None:
        if self._bar is not None:
            self._bar.set_postfix(**values)

    def close(self, complete: bool = True) -> None:
        """Done with the meter; ``complete=False`` (the build failed) tells a listener nothing more."""
        if self._bar is not None:
            self._bar.close()
        elif complete and self._report is not None and self._sent < self.total:
            self._sent = self.total
            self._report(self.stage, self.total, self.total)


@contextmanager
def work(progress: Progress, stage: str, total: int, unit: str = "it", every: int = 1) -> Iterator[Meter]:
    """A :class:`Meter` closed on exit: ``with work(progress, "collect walker-walk", steps) as m: m.update(n)``."""
    meter = Meter(progress, stage, total, unit, every=every)
    try:
        yield meter
    except BaseException:
        meter.close(complete=False)
        raise
    meter.close()
