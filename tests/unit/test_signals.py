"""A signal that lands inside a callback, where Python swallows the handler's exception, still ends the command
(flora.signals): what let a SIGTERM during an import leave ``flora adapt --tracking-uri`` running to the end."""

from __future__ import annotations

import gc
import signal
import sys
import time
import weakref

import pytest

from flora.signals import Interrupted, interrupts_raise


class _Obj:
    pass


def _signal_inside_a_weakref_callback(signum: int) -> list[str]:
    """Deliver ``signum`` so that its handler runs inside a weakref callback; returns what the callback saw."""
    seen: list[str] = []

    def callback(_ref) -> None:
        try:
            signal.raise_signal(signum)  # the handler runs before this returns, inside the callback
        except BaseException as exc:
            seen.append(type(exc).__name__)
            raise  # as an import's module-lock callback would: the exception goes to sys.unraisablehook

    obj = _Obj()
    ref = weakref.ref(obj, callback)
    del obj  # the callback runs now
    assert ref() is None
    return seen


def _ordinary_code() -> None:
    time.sleep(10)  # long past the re-sent signal, which wakes it


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_an_interrupt_swallowed_by_a_callback_is_raised_again_in_ordinary_code(signum):
    with interrupts_raise():
        with pytest.raises(Interrupted) as info:
            seen = _signal_inside_a_weakref_callback(signum)
            _ordinary_code()
        assert info.value.signum == signum
    assert seen == ["Interrupted"]  # it was raised inside the callback first, and swallowed there


def test_without_the_scope_python_swallows_it(monkeypatch):
    """The failure the scope exists for: the handler raises inside the callback and the code goes on."""
    swallowed: list[BaseException] = []
    monkeypatch.setattr(sys, "unraisablehook", lambda u: swallowed.append(u.exc_value))

    def handler(signum, frame):
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, handler)
    try:
        _signal_inside_a_weakref_callback(signal.SIGTERM)
        time.sleep(0.2)  # nothing is raised: the interrupt is gone
    finally:
        signal.signal(signal.SIGTERM, old)
    assert [type(e) for e in swallowed] == [KeyboardInterrupt]


def test_other_unraisable_exceptions_still_reach_the_previous_hook(monkeypatch):
    reported: list[BaseException] = []
    monkeypatch.setattr(sys, "unraisablehook", lambda u: reported.append(u.exc_value))

    class Breaks:
        def __del__(self):
            raise ValueError("from __del__")

    with interrupts_raise():
        Breaks()
        gc.collect()
        time.sleep(0.2)
    assert [str(e) for e in reported] == ["from __del__"]


def test_the_scope_restores_the_handlers_and_the_hook():
    def mine(signum, frame):
        pass

    old = signal.signal(signal.SIGTERM, mine)
    hook = sys.unraisablehook
    try:
        with interrupts_raise():
            assert signal.getsignal(signal.SIGTERM) is not mine and sys.unraisablehook is not hook
        assert signal.getsignal(signal.SIGTERM) is mine and sys.unraisablehook is hook
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGTERM, old)


def test_a_plain_ctrl_c_in_the_scope_is_an_interrupt_with_its_signal():
    with interrupts_raise(), pytest.raises(KeyboardInterrupt) as info:
        signal.raise_signal(signal.SIGINT)
        for _ in range(100):
            pass
    assert isinstance(info.value, Interrupted) and info.value.signum == signal.SIGINT
