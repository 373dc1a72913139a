"""Stop requests by SIGTERM / SIGINT that the waiting main thread can take without deadlocking.

A Python signal handler runs in the main thread between two bytecodes, possibly while that thread
holds a lock. The common ``signal.signal(SIGTERM, lambda *_: event.set())`` with the main thread
looping on ``event.wait(timeout)`` deadlocks when the signal lands while ``Event.wait`` holds the
event's own condition lock: ``set()`` then waits for a lock its own thread holds, and the process
never stops. Here the handler takes no lock: it records the signal number and writes one byte to a
pipe; ``wait`` sleeps in ``select`` on that pipe, so it wakes at once.
"""
from __future__ import annotations

import os
import select
import signal


class StopSignal:
    """Installs handlers for ``signals`` (main thread only) and reports whether one has arrived."""

    def __init__(self, signals=(signal.SIGTERM, signal.SIGINT)):
        self._r, self._w = os.pipe()
        os.set_blocking(self._r, False)
        os.set_blocking(self._w, False)
        self.signum: int | None = None
        self._previous = {s: signal.signal(s, self._handle) for s in signals}

    def _handle(self, signum, _frame) -> None:
        self.signum = signum
        try:
            os.write(self._w, b"\0")
        except (BlockingIOError, OSError):
            pass                      # pipe full (the wake-up is already pending) or closed

    def is_set(self) -> bool:
        return self.signum is not None

    def wait(self, timeout: float | None = None) -> bool:
        """Block until a signal has arrived or ``timeout`` seconds passed; True when one has."""
        if self.signum is None:
            try:
                select.select([self._r], [], [], timeout)
            except (OSError, ValueError):
                pass                  # closed meanwhile: report the flag as it stands
        return self.signum is not None

    def clear(self) -> None:
        """Forget the signals received so far (to wait for the next one)."""
        self.signum = None
        try:
            while os.read(self._r, 4096):
                pass
        except (BlockingIOError, OSError):
            pass

    def close(self) -> None:
        """Restore the previous handlers and release the pipe."""
        for s, h in self._previous.items():
            signal.signal(s, h)
        self._previous = {}
        for fd in (self._r, self._w):
            try:
                os.close(fd)
            except OSError:
                pass
