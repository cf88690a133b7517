"""A base for the adapters' writers and senders: ``with X(...) as x`` opens, and always closes."""

from __future__ import annotations

from types import TracebackType
from typing import Self


class Resource:
    """Subclasses define ``open() -> Self`` and an idempotent ``close()``."""

    def open(self) -> Self:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self.open()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
