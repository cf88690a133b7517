"""How a worker tells its parent why it failed, so the parent raises what happened in-process.

A worker sends ``failure(exc, process)``: a project error (``DataError``, ``ConfigError``) as
its type's name and its one line; an ``OSError`` (a full disk, a file it cannot open) as a
``DataError`` line; anything else is a bug: an ``InternalError`` (its traceback saved to a file
by ``twin.errors.internal_error``), so the parent says "internal error: ..." in one line and
the worker prints no traceback of its own. ``to_exception`` is the parent's side.

Test hook: ``TWIN_TEST_BUG_IN=<process>`` (``reader`` or ``writer``) in the environment makes
that worker raise a genuine ``KeyError`` where a bug would be raised (``test_hook``); tests
use it, nothing else sets it.
"""

from __future__ import annotations

import os
from typing import Any

from twin.errors import ConfigError, DataError, InternalError, TwinError, internal_error

_ERRORS: dict[str, type[TwinError]] = {"DataError": DataError, "ConfigError": ConfigError}

#: The environment variable of ``test_hook`` (tests only).
TEST_HOOK = "TWIN_TEST_BUG_IN"


def one_line(exc: BaseException) -> str:
    """The first line of ``exc``'s text (its type's name when it has none)."""
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def failure(exc: BaseException, process: str) -> tuple[Any, ...]:
    """What a worker (``process``: "the reader process") sends for ``exc``: ``("error",
    type name, line)`` for the user's errors, ``("bug", InternalError)`` for a bug."""
    if isinstance(exc, TwinError):
        name = type(exc).__name__
        return ("error", name if name in _ERRORS else "DataError", one_line(exc))
    if isinstance(exc, OSError):
        where = f": {exc.filename}" if exc.filename else ""
        return ("error", "DataError", f"{exc.strerror or one_line(exc)}{where}")
    return ("bug", internal_error(exc, process))


def to_exception(reply: Any, default: str = "the worker process stopped early") -> Exception:
    """The exception to raise in the parent for a worker's ``failure`` (a line alone, or
    None, is a DataError: the worker stopped without saying why, ``default``)."""
    if isinstance(reply, tuple) and reply and reply[0] == "bug":
        error = reply[1]
        return error if isinstance(error, InternalError) else DataError(default)
    if isinstance(reply, tuple) and len(reply) == 3 and reply[0] == "error":
        return _ERRORS.get(reply[1], DataError)(reply[2])
    return DataError(reply if isinstance(reply, str) and reply else default)


def test_hook(process: str) -> None:
    """Test hook: raises a genuine KeyError when ``TWIN_TEST_BUG_IN`` names ``process``
    ("reader", "writer"); nothing otherwise."""
    if os.environ.get(TEST_HOOK) == process:
        unset: dict[str, int] = {}
        unset[f"a key the {process} never set"] += 1  # a KeyError, as a bug would raise it
