"""Ctrl-C, SIGTERM and SIGHUP during a run are taken between iterations (DeferredInterrupt), a second one at once."""

import os
import signal

import pytest

from mjtestbed.errors import Interrupted
from mjtestbed.runtime.clock import DeferredInterrupt


def test_first_sigint_is_deferred_to_check_and_a_second_interrupts_at_once():
    before = signal.getsignal(signal.SIGINT)
    with DeferredInterrupt() as interrupt:
        os.kill(os.getpid(), signal.SIGINT)  # delivered to this (main) thread before kill returns
        assert interrupt.requested  # ... and it did not raise here
        with pytest.raises(KeyboardInterrupt):
            interrupt.check()
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
    assert signal.getsignal(signal.SIGINT) is before  # the caller's handler is back


def test_no_request_no_interrupt():
    with DeferredInterrupt() as interrupt:
        interrupt.check()
    assert not interrupt.requested


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP])
def test_sigterm_and_sighup_are_deferred_like_ctrl_c_and_name_themselves(signum):
    before = signal.getsignal(signum)
    with DeferredInterrupt() as interrupt:
        os.kill(os.getpid(), signum)
        assert interrupt.signal_number == signum
        with pytest.raises(Interrupted) as stop:
            interrupt.check()
        assert isinstance(stop.value, KeyboardInterrupt) and stop.value.name == signal.Signals(signum).name
        with interrupt.shield():
            os.kill(os.getpid(), signal.SIGINT)  # the last summary is never cut: recorded only
        assert interrupt.signal_number == signum  # the first signal is the one that counts
    assert signal.getsignal(signum) is before
