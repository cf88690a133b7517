"""Peak resident memory of a process tree, for the memory benchmarks (``bench_memory.py``,
``soak_live.py``): Linux ``/proc`` only.

A ``TreeSampler`` polls ``/proc/<pid>/status`` of a process and its descendants (the replay's
worker processes) on a thread; each process's peak is the kernel's own high-water mark
(``VmHWM``, MiB), read until the process ends, so sampling misses only what a process
allocates after its last sample. ``run_measured`` also takes ``wait4``'s ``ru_maxrss``: the
largest process of the tree that was reaped (the kernel's figure, exact).
"""

from __future__ import annotations

import os
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

_PROC = Path("/proc")


def _status_mib(pid: int) -> tuple[float, float] | None:
    """(VmRSS, VmHWM) of ``pid`` in MiB; None once it has gone."""
    try:
        text = (_PROC / str(pid) / "status").read_text()
    except OSError:
        return None
    values: dict[str, float] = {}
    for line in text.splitlines():
        key, _, rest = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            values[key] = int(rest.split()[0]) / 1024.0
    if "VmHWM" not in values:  # a zombie has no memory left
        return None
    return values.get("VmRSS", 0.0), values["VmHWM"]


def _children(pid: int) -> list[int]:
    """The direct children of ``pid`` (every thread's)."""
    out: list[int] = []
    try:
        tasks = list((_PROC / str(pid) / "task").iterdir())
    except OSError:
        return out
    for task in tasks:
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            continue
    return out


def descendants(pid: int) -> list[int]:
    """``pid`` and every process below it, parents first."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop(0)
        out.append(p)
        todo += _children(p)
    return out


@dataclass
class TreeSampler:
    """Polls a process tree every ``period_s``: ``peaks`` (pid -> VmHWM MiB), ``order`` (pids
    in the order first seen: the root first), and ``samples`` of the root's VmRSS
    ((seconds since start, MiB), one per poll)."""

    root: int
    period_s: float = 0.2
    peaks: dict[int, float] = field(default_factory=dict)
    order: list[int] = field(default_factory=list)
    samples: list[tuple[float, float]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._t0 = time.monotonic()

    def start(self) -> TreeSampler:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()

    def poll(self) -> None:
        """One look at every process of the tree."""
        for pid in descendants(self.root):
            found = _status_mib(pid)
            if found is None:
                continue
            rss, hwm = found
            if pid not in self.peaks:
                self.order.append(pid)
            self.peaks[pid] = max(self.peaks.get(pid, 0.0), hwm)
            if pid == self.root:
                self.samples.append((time.monotonic() - self._t0, rss))

    def _loop(self) -> None:
        while not self._stop.is_set():
            self.poll()
            self._stop.wait(self.period_s)

    def largest_mib(self) -> float:
        """The largest process's peak seen (MiB); 0 when none was."""
        return max(self.peaks.values(), default=0.0)

    def describe(self) -> str:
        """'main 212 MiB, worker 180 MiB, ...' in the order first seen."""
        names = ["main" if pid == self.root else "worker" for pid in self.order]
        return ", ".join(f"{n} {self.peaks[p]:.0f}" for n, p in zip(names, self.order, strict=True))


@dataclass(frozen=True)
class Measured:
    """One measured command: exit code, wall seconds, the sampler (per-process peaks) and the
    kernel's ``ru_maxrss`` of the largest reaped process of the tree (MiB)."""

    rc: int
    wall_s: float
    sampler: TreeSampler
    maxrss_mib: float

    @property
    def peak_mib(self) -> float:
        """The largest process's peak: the larger of the two figures."""
        return max(self.maxrss_mib, self.sampler.largest_mib())


def run_measured(cmd: list[str], period_s: float = 0.2, **popen: object) -> Measured:
    """Runs ``cmd`` to its end, sampling its tree; returns what ``Measured`` holds."""
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, **popen)  # type: ignore[call-overload]
    sampler = TreeSampler(proc.pid, period_s).start()
    try:
        _, status, usage = os.wait4(proc.pid, 0)
    finally:
        sampler.stop()
    proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - start
    return Measured(proc.returncode, wall, sampler, usage.ru_maxrss / 1024.0)
