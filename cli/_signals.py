"""Stopping cleanly: Ctrl-C (and SIGTERM where asked) sets a flag instead of raising."""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator


@contextlib.contextmanager
def stop_on_signals(
    flag: threading.Event,
    on_stop: Callable[[], None] | None = None,
    sigterm: bool = False,
) -> Iterator[None]:
    """While active, the first Ctrl-C (and SIGTERM when ``sigterm``) sets ``flag`` and calls
    ``on_stop`` so the work ends cleanly; a second Ctrl-C raises KeyboardInterrupt as usual.
    Outside the main thread it changes nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    signals = [signal.SIGINT] + ([signal.SIGTERM] if sigterm else [])
    previous = {s: signal.getsignal(s) for s in signals}

    def handler(signum: int, frame: object) -> None:
        flag.set()
        if on_stop is not None:
            on_stop()
        signal.signal(signal.SIGINT, previous[signal.SIGINT])

    for s in signals:
        signal.signal(s, handler)
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
