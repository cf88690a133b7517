"""Every input as one ``Source``: ``open_source("flight.tlog" | "log.mcap" | "udp:14550")``.

``open_source`` picks the implementation from what it is given (registries, docs/architecture.md
§8):
a path by its suffix (``FILE_SOURCES``), a link by its scheme (``LINK_SOURCES``), as pymavlink
spells them (``udp:PORT`` is the user's shorthand for ``udpin:0.0.0.0:PORT``). The sources
themselves: ``tlog_source``, ``mcap_source``, ``link_source`` (UDP, TCP); what they share
(``SourceOptions``, the decode-and-sequence pipeline, the base classes): ``source_base``.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path
from typing import Any, Final

from twin.adapters.mavlink.link_source import LiveSource, TcpSource, UdpSource, parse_address
from twin.adapters.mavlink.tlog_source import TlogSource
from twin.adapters.mcap.source import McapSource
from twin.adapters.source_base import (
    TRUTH_KEY,
    VALID_FORMS,
    FileSource,
    SourceBase,
    SourceOptions,
)
from twin.adapters.ulog.source import UlogSource
from twin.errors import ConfigError, DataError

LinkFactory = Callable[[str, str, SourceOptions], LiveSource]
FileFactory = Callable[[Path, SourceOptions], FileSource]


def _udp(default_listen: bool, needs_host: bool) -> LinkFactory:
    def make(spec: str, rest: str, options: SourceOptions) -> LiveSource:
        host, port = parse_address(spec, rest, None if needs_host else "0.0.0.0")
        return UdpSource(spec, host, port, default_listen, options)

    return make


def _tcp(listen: bool) -> LinkFactory:
    def make(spec: str, rest: str, options: SourceOptions) -> LiveSource:
        host, port = parse_address(spec, rest, "0.0.0.0" if listen else None)
        return TcpSource(spec, host, port, listen, options)

    return make


#: link scheme → factory (``udp:`` and ``udpin:`` listen; ``udp:PORT`` = all interfaces).
LINK_SOURCES: dict[str, LinkFactory] = {
    "udp": _udp(True, False),
    "udpin": _udp(True, False),
    "udpout": _udp(False, True),
    "tcp": _tcp(False),
    "tcpin": _tcp(True),
}


def dataflash_source(path: Path, options: SourceOptions) -> FileSource:
    """A ``DataflashSource``, imported when a DataFlash log is opened (pymavlink's reader
    imports ``mavutil``, slow to import, which a tlog or MCAP replay does not need)."""
    from twin.adapters.dataflash.source import DataflashSource

    return DataflashSource(path, options)


#: file suffix → source class (or a factory that imports it when called).
FILE_SOURCES: dict[str, FileFactory] = {
    ".tlog": TlogSource,
    ".mcap": McapSource,
    ".bin": dataflash_source,  # ArduPilot DataFlash, binary
    ".log": dataflash_source,  # ArduPilot DataFlash, text
    ".ulg": UlogSource,
}

_LINK: Final = re.compile(r"^([a-z]+):(.*)$")


def open_source(spec: str | Path, **options: Any) -> SourceBase:
    """The source for ``spec`` (a .tlog / .mcap path, or a link such as ``udp:14550``), opened;
    options: see ``SourceOptions``. Bad specs, missing files and busy ports raise one clear
    ``ConfigError`` / ``DataError``."""
    opts = SourceOptions.from_kwargs(options)
    if isinstance(spec, str):
        match = _LINK.match(spec.strip())
        if match is not None and len(match.group(1)) > 1:  # not a Windows drive letter
            scheme, rest = match.groups()
            factory = LINK_SOURCES.get(scheme)
            if factory is None:
                raise ConfigError(f"unknown link type {scheme!r} in {spec!r}; give {VALID_FORMS}")
            return factory(spec.strip(), rest, opts).open()
    path = Path(spec)
    file_factory = FILE_SOURCES.get(path.suffix.lower())
    if file_factory is None:
        if path.is_dir():
            raise DataError(f"{path} is a directory; give {VALID_FORMS}")
        raise ConfigError(f"cannot tell what {str(path)!r} is; give {VALID_FORMS}")
    return file_factory(path, opts).open()


__all__ = [
    "FILE_SOURCES",
    "LINK_SOURCES",
    "TRUTH_KEY",
    "VALID_FORMS",
    "FileFactory",
    "FileSource",
    "LinkFactory",
    "SourceBase",
    "SourceOptions",
    "open_source",
]
