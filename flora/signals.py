"""Ctrl-C and SIGTERM end a command, even when they arrive where Python cannot raise.

Python runs a signal's handler in the main thread at the next bytecode boundary, wherever that is. When it falls
inside a weakref callback, a ``__del__`` or a GC callback (importlib's module-lock callback during an import is the
common case), the handler's KeyboardInterrupt cannot propagate: CPython reports it as "Exception ignored in ..."
through ``sys.unraisablehook`` and carries on, and the command runs to completion as if nobody had asked it to stop
(see the ``signal`` module's documentation, "Note on Signal Handlers and Exceptions"). Inside :func:`interrupts_raise`
such a swallowed interrupt is sent again, as the same signal to the main thread a moment later from a helper thread,
so that its handler runs once more, back in ordinary code, and the command ends the way an interrupt ends it.
"""

from __future__ import annotations

import signal
import sys
import threading
from contextlib import contextmanager
from typing import Any, Iterator

SIGNALS = (signal.SIGINT, signal.SIGTERM)
RESEND_DELAY_S = 0.01


class Interrupted(KeyboardInterrupt):
    """The KeyboardInterrupt of a signal, with the signal's number (so a swallowed one can be sent again)."""

    def __init__(self, signum: int):
        super().__init__(f"signal {signum}")
        self.signum = signum


def _raise(signum: int, frame: Any) -> None:
    raise Interrupted(signum)


@contextmanager
def interrupts_raise() -> Iterator[None]:
    """SIGINT and SIGTERM raise :class:`Interrupted` in the main thread inside the block, and one that a callback
    swallowed is raised again in ordinary code. Outside the main thread (no signals arrive there) it does nothing.
    Restores the previous handlers and ``sys.unraisablehook`` on the way out."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    main = threading.main_thread().ident
    assert main is not None

    def send_again(signum: int) -> None:
        signal.pthread_kill(main, signum)  # a real signal: it also wakes a sleep or a blocking call

    previous_hook = sys.unraisablehook

    def hook(unraisable: Any) -> None:
        exc = unraisable.exc_value
        if isinstance(exc, Interrupted):
            # Not from here: a signal sent in this hook runs its handler in this hook, where Python swallows the
            # exception once more ("Exception ignored in sys.unraisablehook"). The delay lets the hook return.
            timer = threading.Timer(RESEND_DELAY_S, send_again, (exc.signum,))
            timer.daemon = True
            timer.start()
            return
        previous_hook(unraisable)

    previous = {s: signal.signal(s, _raise) for s in SIGNALS}
    sys.unraisablehook = hook
    try:
        yield
    finally:
        sys.unraisablehook = previous_hook
        for s, handler in previous.items():
            signal.signal(s, handler)
