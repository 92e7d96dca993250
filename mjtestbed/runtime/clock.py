"""The run's clocks and its interrupt: wall time per named part, and stop signals taken between iterations."""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
import time as wallclock

from mjtestbed.errors import Interrupted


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
            self.add(part, wallclock.perf_counter() - start)

    def add(self, part: str, seconds: float) -> None:
        """Count `seconds` to `part` (for a loop that reads the clock itself: a context manager per
        part and control period costs more than the bookkeeping it times)."""
        self.totals[part] = self.totals.get(part, 0.0) + seconds


class NotedSigint:
    """Python's own Ctrl-C (it raises KeyboardInterrupt), noting that it came.

    The note is for a Ctrl-C that Python loses: raised inside an import's weakref callback it is only
    printed ("Exception ignored in ... _get_module_lock"), and inside a C extension's initialisation
    (numpy's PyCapsule_Import, highspy's module init) it can become an ImportError that does not chain
    it. The command installs this before its imports; a run that takes over SIGINT (DeferredInterrupt)
    takes a noted Ctrl-C as asked for, so that no Ctrl-C at start-up is lost.
    """

    def __init__(self):
        self.received = False
        self.previous_unraisable = sys.unraisablehook  # put back by whoever installed `unraisable`

    def __call__(self, signum, frame) -> None:
        self.received = True
        signal.default_int_handler(signum, frame)

    def unraisable(self, unraisable) -> None:
        """sys.unraisablehook while noting: a noted Ctrl-C that Python could not raise (inside a ctypes
        callback of llvmlite's, a weakref callback) is not printed as "Exception ignored ... Traceback";
        the note stands for it. Anything else goes to the hook that was there before."""
        if self.received and issubclass(unraisable.exc_type, KeyboardInterrupt):
            return
        self.previous_unraisable(unraisable)


class DeferredInterrupt:
    """SIGINT, SIGTERM and SIGHUP taken at the next iteration boundary instead of wherever they land.

    A KeyboardInterrupt raised inside compiled code that calls back into Python (numba, casadi,
    HiGHS) can surface as another error (a SystemError from numba's unpickler was seen), and a run
    stopped mid-iteration leaves its parts out of step. So the first of these signals only records
    which one came, and the loop raises `Interrupted` between iterations (`check`); a second one
    interrupts at once. SIGTERM (a scheduler, a container stop, a CI timeout) and SIGHUP (a closed
    terminal) end a run exactly like Ctrl-C, with their own exit status. Only the main thread can
    own signal handlers: elsewhere (e.g. a Ray worker thread) this does nothing.
    """

    SIGNALS = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, name))

    def __init__(self):
        self.signal_number: int | None = None
        self._previous: dict[int, object] = {}
        self._shielded = False

    @property
    def requested(self) -> bool:
        return self.signal_number is not None

    def __enter__(self) -> "DeferredInterrupt":
        if threading.current_thread() is threading.main_thread():
            for number in self.SIGNALS:
                self._previous[number] = signal.signal(number, self._handle)
            noted = self._previous.get(signal.SIGINT)
            if isinstance(noted, NotedSigint) and noted.received and not self.requested:
                self.signal_number = signal.SIGINT  # a Ctrl-C at start-up that Python lost: taken now, once
                noted.received = False
        return self

    def __exit__(self, *exc_info) -> None:
        for number, previous in self._previous.items():
            signal.signal(number, previous)
        self._previous = {}

    def _handle(self, signum, frame) -> None:
        if self.requested and not self._shielded:
            raise self.exception(signum)  # asked twice: stop now
        if not self.requested:
            self.signal_number = signum

    @contextlib.contextmanager
    def shield(self):
        """Every signal only recorded, none raised, inside: for the run's last few milliseconds (the
        final summary), which a second Ctrl-C must not cut in half."""
        self._shielded = True
        try:
            yield
        finally:
            self._shielded = False

    @staticmethod
    def exception(signum: int) -> Interrupted:
        return Interrupted(signum, signal.Signals(signum).name)

    def check(self) -> None:
        """Raise Interrupted (a KeyboardInterrupt) here if a stop was asked for."""
        if self.requested:
            raise self.exception(self.signal_number)
