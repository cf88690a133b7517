"""The project's own exceptions: the CLI turns each into one line and a non-zero exit.

``TwinError``s are the user's to act on (bad input, a bad option); an ``InternalError`` is a
bug, said as one, with the traceback saved to a file it names (``internal_error``).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any


class TwinError(Exception):
    """Base class for errors a user can act on; the message says what is wrong and what to do."""


class ConfigError(TwinError, ValueError):
    """An argument or configuration value is invalid."""


class DataError(TwinError):
    """An input file or stream is unreadable or does not hold what it should."""


class MissingExtraError(TwinError, ImportError):
    """An optional package needed for the requested feature is not installed."""

    def __init__(self, package: str, feature: str, install: str | None = None) -> None:
        hint = install or f"pip install {package}"
        super().__init__(f"{feature} needs the optional package '{package}': run `{hint}`")


class TwinWarning(UserWarning):
    """A notice for the user (one line) that does not stop the command: the CLI prints it as
    ``twin CMD: note: ...``."""


class InternalError(Exception):
    """A bug, not the user's input: an unexpected exception (``kind``: its type's name,
    ``message``) raised ``where`` (a process and a file:line), its traceback saved to
    ``traceback_file``. Its text is the one line the CLI prints (see ``internal_error``)."""

    def __init__(self, kind: str, message: str, where: str, traceback_file: str) -> None:
        self.kind, self.message, self.where = kind, message, where
        self.traceback_file = traceback_file
        super().__init__(
            f"internal error: {kind}: {message} in {where} — this is a bug; please report it "
            f"with {traceback_file}"
        )

    def __reduce__(self) -> tuple[Any, ...]:  # (pickled across a worker's pipe whole)
        return (type(self), (self.kind, self.message, self.where, self.traceback_file))


def _project_frame(exc: BaseException) -> str:
    """``path:line (function)`` of the innermost frame of ``exc``'s traceback in the project's
    packages (the innermost of all when none is), the path from the package's folder."""
    import traceback

    roots = []
    for name in ("twin.adapters", "twin.cli", "twin.datasets", "twin"):  # (those imported)
        module = sys.modules.get(name)
        if module is not None and getattr(module, "__file__", None):
            roots.append(Path(module.__file__).parent)
    frames = traceback.extract_tb(exc.__traceback__)
    for frame in reversed(frames):
        path = Path(frame.filename)
        for root in roots:
            if path.is_relative_to(root):
                return f"{root.name}/{path.relative_to(root)}:{frame.lineno} ({frame.name})"
    if frames:
        return f"{Path(frames[-1].filename).name}:{frames[-1].lineno} ({frames[-1].name})"
    return "an unknown place"


def internal_error(exc: BaseException, process: str) -> InternalError:
    """``exc`` (unexpected, raised in ``process``: e.g. "the reader process") as an
    ``InternalError``: its whole traceback written to a new file in the temporary folder
    (``twin-bug-*.txt``; where none can be written, the message says so)."""
    import tempfile
    import traceback

    where = f"{process} at {_project_frame(exc)}"
    text = "".join(traceback.format_exception(exc))
    lines = str(exc).strip().splitlines()
    message = lines[0] if lines else "(no message)"
    try:
        fd, name = tempfile.mkstemp(prefix="twin-bug-", suffix=".txt")
        with os.fdopen(fd, "w") as f:
            f.write(f"twin internal error in {where}\nargv: {sys.argv}\n\n{text}")
    except OSError as err:
        name = f"(no traceback file: {err.strerror})"
    return InternalError(type(exc).__name__, message, where, name)
