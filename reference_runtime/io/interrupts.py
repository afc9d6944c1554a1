"""SIGTERM handled like Ctrl-C, so the cleanup that runs on an interrupt (temporary files, staging
directories, locks) also runs when a process is terminated."""

from __future__ import annotations

import contextlib
import signal
import threading


class Terminated(BaseException):
    """Raised by SIGTERM. Like KeyboardInterrupt it passes `except Exception`, so only cleanup
    (finally, except BaseException) runs; unlike it, typer does not turn it into exit code 130."""


@contextlib.contextmanager
def sigterm_raises():
    """Within the block, SIGTERM raises Terminated once (a second SIGTERM during cleanup is ignored)."""
    if threading.current_thread() is not threading.main_thread():  # signals reach only the main thread
        yield
        return

    def handler(signum, frame):
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        raise Terminated()

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


INTERRUPTS = (KeyboardInterrupt, Terminated)


def exit_code(exc: BaseException) -> int:
    """The shell's code for a process ended by the signal: 143 for SIGTERM, 130 for Ctrl-C."""
    return 128 + (signal.SIGTERM if isinstance(exc, Terminated) else signal.SIGINT)
