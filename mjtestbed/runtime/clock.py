"""The run's clocks and its interrupt: wall time per named part, and Ctrl-C taken between iterations."""

from __future__ import annotations

import contextlib
import signal
import threading
import time as wallclock


class Stopwatch:
    """Wall time per named part of the run, for summary.json's `timing` and `mjtestbed bench run`."""

    def __init__(self):
        self.totals: dict[str, float] = {}

    @contextlib.contextmanager
    def __call__(self, part: str):
        start = wallclock.perf_counter()
        try:
            yield
        finally:
            self.totals[part] = self.totals.get(part, 0.0) + wallclock.perf_counter() - start


class DeferredInterrupt:
    """Ctrl-C (SIGINT) taken at the next iteration boundary instead of wherever it lands.

    A KeyboardInterrupt raised inside compiled code that calls back into Python (numba, casadi,
    HiGHS) can surface as another error (a SystemError from numba's unpickler was seen), and a run
    stopped mid-iteration leaves its parts out of step. So the first SIGINT only sets a flag, which
    the loop checks between iterations (`check`); a second one interrupts at once. Only the main
    thread can own signal handlers: elsewhere (e.g. a Ray worker thread) this does nothing.
    """

    def __init__(self):
        self.requested = False
        self._previous = None

    def __enter__(self) -> "DeferredInterrupt":
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc_info) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt  # asked twice: stop now
        self.requested = True

    def check(self) -> None:
        """Raise KeyboardInterrupt here if an interrupt was asked for."""
        if self.requested:
            raise KeyboardInterrupt
