"""Ctrl-C during a run is taken between iterations (DeferredInterrupt), a second one at once."""

import os
import signal

import pytest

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
