"""Worker processes for the reader and the writer: started alike, and blind to each other's pipes.

A forked child inherits every descriptor of its parent, including the parent's ends of the pipes
to other workers (and to itself): holding those, it would keep a pipe open after the parent
closed it, and a worker waiting for the end of its input would wait for ever. So the parent's
ends are registered here, and every child closes them first thing. Children ignore SIGINT and
SIGTERM: the parent decides when a run ends and tells them by closing its pipes.
"""

from __future__ import annotations

import contextlib
import gc
import multiprocessing
import signal
from collections.abc import Callable, Iterable
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from twin.stream.outputs import Estimate

try:
    import fcntl
except ImportError:  # not on this platform: pipes keep their default size
    fcntl = None  # type: ignore[assignment]

#: fork where there is one (no re-import: a worker starts at once), else spawn.
CONTEXT = multiprocessing.get_context(
    "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
)

_PARENT_ENDS: set[Connection] = set()


#: Bytes a pipe holds (Linux: raised from 64 KiB where allowed), so that a worker that is
#: briefly ahead does not wait for the other side at every batch.
PIPE_BYTES = 1 << 20


def pipe(*, between_workers: bool = False) -> tuple[Connection, Connection]:
    """A one-way pipe: (the reading end, the writing end). ``between_workers``: both ends go
    to (different) workers; until then every other worker closes its copies."""
    reader, writer = CONTEXT.Pipe(duplex=False)
    set_size = getattr(fcntl, "F_SETPIPE_SZ", None) if fcntl is not None else None
    if set_size is not None:
        with contextlib.suppress(OSError):  # above the system's limit: keep the default
            fcntl.fcntl(writer.fileno(), set_size, PIPE_BYTES)
    if between_workers:
        _PARENT_ENDS.update((reader, writer))
    return reader, writer


def start(
    target: Callable[..., None],
    args: tuple[Any, ...],
    *,
    name: str,
    parent_ends: Iterable[Connection],
    child_ends: Iterable[Connection],
) -> Any:
    """Starts ``target(*args)`` in a daemon child; the parent keeps ``parent_ends`` (closed in
    every child) and gives up its copies of ``child_ends``. Returns the process."""
    _PARENT_ENDS.update(parent_ends)
    own = tuple(child_ends)
    process = CONTEXT.Process(target=_child, args=(target, args, own), name=name, daemon=True)
    process.start()
    release(*own)
    return process


def release(*conns: Connection | None) -> None:
    """Closes the parent's ends of a worker's pipes (and forgets them)."""
    for conn in conns:
        if conn is not None:
            _PARENT_ENDS.discard(conn)
            conn.close()


def stop(process: Any, timeout_s: float = 30.0) -> None:
    """Waits for a worker to end (it ends when its pipes close); kills it after timeout_s."""
    process.join(timeout=timeout_s)
    if process.is_alive():
        process.kill()
        process.join()


def why_gone(process: Any, who: str, timeout_s: float = 1.0) -> str:
    """Why the ``who`` worker ended without a word (its pipe closed): the signal that killed it
    (SIGKILL: most often the kernel's out-of-memory killer) or its exit code, in a line."""
    if process is None:
        return f"the {who} process stopped unexpectedly"
    process.join(timeout=timeout_s)
    code = process.exitcode
    if code is None:
        return f"the {who} process stopped answering"
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        hint = " (out of memory, or killed by hand?)" if -code == signal.SIGKILL else ""
        return f"the {who} process was killed by {name}{hint}"
    return f"the {who} process stopped unexpectedly (exit code {code})"


#: Allocations between collections of the youngest generation while a worker streams
#: (Python's default is 700): the records are short-lived and form no cycles, so the collector
#: mostly walks live objects for nothing.
GC_THRESHOLD = 50_000


def relax_gc() -> None:
    """For a process that streams records: what exists now is kept out of collections
    (``gc.freeze``) and the youngest generation is collected less often."""
    gc.freeze()
    _, older, oldest = gc.get_threshold()
    gc.set_threshold(GC_THRESHOLD, older, oldest)


def pack_estimate(est: Estimate) -> tuple[Any, ...]:
    """An estimate as plain values (its arrays as bytes): several times cheaper to pickle than
    the object with its two numpy arrays."""
    x, P = est.x, est.P
    return (
        est.t_ns,
        x.dtype.str,
        x.shape,
        x.tobytes(),
        P.shape,
        P.tobytes(),
        est.nis,
        est.nis_dim,
        est.measurement,
        est.accepted,
        est.reinitialised,
    )


def unpack_estimate(parts: tuple[Any, ...]) -> Estimate:
    """The estimate ``pack_estimate`` was given (its arrays read-only views of the bytes)."""
    t_ns, dtype, x_shape, x, p_shape, P, nis, dim, measurement, accepted, reinit = parts
    return Estimate(
        t_ns,
        np.frombuffer(x, dtype).reshape(x_shape),
        np.frombuffer(P, dtype).reshape(p_shape),
        nis,
        dim,
        measurement,
        accepted,
        reinit,
    )


def _child(target: Callable[..., None], args: tuple[Any, ...], own: tuple[Connection, ...]) -> None:
    for conn in list(_PARENT_ENDS):
        if not any(conn is mine for mine in own):
            with contextlib.suppress(OSError):
                conn.close()
    _PARENT_ENDS.clear()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    relax_gc()
    target(*args)


__all__ = [
    "CONTEXT",
    "pack_estimate",
    "pipe",
    "relax_gc",
    "release",
    "start",
    "stop",
    "unpack_estimate",
]
