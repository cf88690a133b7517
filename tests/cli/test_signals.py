"""Clean stops: Ctrl-C and SIGTERM set a flag (and call back) instead of raising."""

from __future__ import annotations

import os
import signal
import threading
import time

import pytest

from twin.cli._signals import stop_on_signals


def test_first_ctrl_c_requests_a_clean_stop_second_one_interrupts():
    stop = threading.Event()
    before = signal.getsignal(signal.SIGINT)
    with stop_on_signals(stop):
        os.kill(os.getpid(), signal.SIGINT)
        assert stop.wait(5.0)  # the handler ran (in the main thread) and set the flag
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1.0)  # not reached: the signal interrupts it
    assert signal.getsignal(signal.SIGINT) is before


def test_sigterm_stops_and_calls_back_when_asked():
    stop = threading.Event()
    called = []
    before = signal.getsignal(signal.SIGTERM)
    with stop_on_signals(stop, on_stop=lambda: called.append(True), sigterm=True):
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.wait(5.0)
    assert called == [True]
    assert signal.getsignal(signal.SIGTERM) is before
