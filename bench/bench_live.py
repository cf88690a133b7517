"""Live: the simulator streams over UDP at real-time pace into ``twin listen``, in one run.

Starts ``twin listen udp:PORT`` as its own process (as a user would), streams a simulated flight
to 127.0.0.1:PORT at real-time pace with every stream's rate scaled to ~2,000 messages/s, stops
the listener with SIGTERM, and reads its JSON summary and its output MCAP (CRCs validated).
Prints messages sent and received (target: zero loss), and the latency from packet arrival to
forecast written, p50 and p99 (target: p99 <= 5 ms). The baseline measured in the same run is
the forecaster's own compute time per step.

With ``--vehicles N`` (N >= 2) it streams N simulated flights at once to the same port, vehicle
k with MAVLink system id k and seed ``--seed + k - 1`` (its own mission and sensor noise), each
from its own sender (thread or process) and UDP socket, all started together, every vehicle at
the single-vehicle rate (so the total rate is N times). First, in the same run, it measures the
single-vehicle baseline: vehicle 1 alone, same duration and rate, through a fresh listener.
Targets: zero loss in both runs, a twin with forecasts for every system id, and p99 latency
(over all vehicles) within the single-vehicle p99 + 1 ms.

    python bench/bench_live.py                    # 60 s at ~2,000 msg/s
    python bench/bench_live.py --duration 10 --rate-scale 1
    python bench/bench_live.py --vehicles 2       # 30 s: vehicle 1 alone, then 2 at once
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import multiprocessing as mp
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from pathlib import Path
from typing import Any

from mcap.reader import make_reader

from twin.adapters.sim_output import OutputSummary, stream_udp
from twin.simulator import SensorModel, SimulatedFlight, default_mission, fly

TARGET_P99_MS = 5.0  # the single-vehicle target
MULTI_MARGIN_MS = 1.0  # p99 with N vehicles at most the single-vehicle p99 + this
COMPID = 1  # the simulator's component id (SimulatedFlight.compid default)
SETTLE_S = 1.0  # after the last packet, before SIGTERM: let the last packets through


# --- flights and senders ---------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class VehicleSpec:
    """One simulated vehicle: its system id and its seed (mission and sensor noise)."""

    sysid: int
    seed: int


def make_flight(spec: VehicleSpec, duration_s: float, rate_scale: float) -> SimulatedFlight:
    flight = fly(
        default_mission(seed=spec.seed, duration_s=duration_s),
        sensors=SensorModel(rate_scale=rate_scale),
        seed=spec.seed,
    )
    return flight if flight.sysid == spec.sysid else dataclasses.replace(flight, sysid=spec.sysid)


def _stream_threads(
    specs: list[VehicleSpec], duration_s: float, rate_scale: float, target: str, ready: Any
) -> dict[int, OutputSummary]:
    """One thread per vehicle (flights built first), released together by a barrier."""
    flights = [make_flight(s, duration_s, rate_scale) for s in specs]
    ready()
    barrier = threading.Barrier(len(flights))
    results: dict[int, OutputSummary] = {}
    errors: list[str] = []

    def send(flight: SimulatedFlight) -> None:
        try:
            barrier.wait()
            results[flight.sysid] = stream_udp(flight, target, 1.0)
        except BaseException:  # reported below
            errors.append(f"sender for sysid {flight.sysid}:\n{traceback.format_exc()}")

    threads = [threading.Thread(target=send, args=(f,), daemon=True) for f in flights]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise SystemExit("\n".join(errors))
    return results


def _sender_process(
    spec: VehicleSpec,
    duration_s: float,
    rate_scale: float,
    target: str,
    ready_q: Any,
    go: Any,
    result_q: Any,
) -> None:
    """A sender process: builds its flight, says ready, waits for go, streams, reports."""
    try:
        flight = make_flight(spec, duration_s, rate_scale)
        ready_q.put(spec.sysid)
        go.wait()
        result_q.put((spec.sysid, stream_udp(flight, target, 1.0), None))
    except BaseException:  # reported by the parent
        ready_q.put(spec.sysid)
        result_q.put((spec.sysid, None, traceback.format_exc()))


def _stream_processes(
    specs: list[VehicleSpec], duration_s: float, rate_scale: float, target: str, ready: Any
) -> dict[int, OutputSummary]:
    """One spawned process per vehicle (each builds its own flight), released by one event."""
    ctx = mp.get_context("spawn")
    ready_q, result_q, go = ctx.Queue(), ctx.Queue(), ctx.Event()
    procs = [
        ctx.Process(
            target=_sender_process,
            args=(s, duration_s, rate_scale, target, ready_q, go, result_q),
            daemon=True,
        )
        for s in specs
    ]
    for p in procs:
        p.start()
    try:
        for _ in procs:
            ready_q.get(timeout=300)
        ready()
        go.set()
        results: dict[int, OutputSummary] = {}
        errors: list[str] = []
        for _ in procs:
            sysid, summary, error = result_q.get(timeout=duration_s + 300)
            if error is not None:
                errors.append(f"sender for sysid {sysid}:\n{error}")
            else:
                results[sysid] = summary
        if errors:
            raise SystemExit("\n".join(errors))
        return results
    finally:
        for p in procs:
            p.join(timeout=10 if go.is_set() else 0)
            if p.is_alive():
                p.terminate()


SENDERS = {"thread": _stream_threads, "process": _stream_processes}


# --- the listener ----------------------------------------------------------------------------


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_line(proc: subprocess.Popen, needle: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    assert proc.stderr is not None
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            if proc.poll() is not None:
                raise SystemExit(f"twin listen exited early with {proc.returncode}")
            continue
        if needle in line:
            return
    raise SystemExit(f"twin listen did not print {needle!r} within {timeout_s} s")


def _drain(stream: Any, tail: collections.deque[str]) -> None:
    """Keeps reading the listener's stderr (so a full pipe never blocks it); keeps the tail."""
    for line in stream:
        if line.strip():
            tail.append(line.rstrip())


@dataclasses.dataclass
class Run:
    """One listener run: what was sent per system id, and what the listener made of it."""

    label: str
    sysids: list[int]
    sent: dict[int, OutputSummary]
    rc: int
    summary: dict[str, Any]
    topics: collections.Counter[str]
    duration_s: float

    # totals -----------------------------------------------------------------------------
    @property
    def sent_total(self) -> int:
        return sum(s.total for s in self.sent.values())

    @property
    def received(self) -> int:
        return int(self.summary.get("inputs", {}).get("messages", 0))

    @property
    def lost(self) -> int:
        return self.sent_total - self.received

    @property
    def latency(self) -> dict[str, Any]:
        return self.summary.get("latency") or {}

    @property
    def p99_ms(self) -> float:
        return _ms(self.latency.get("p99_us"))

    # per vehicle ------------------------------------------------------------------------
    def received_by(self, sysid: int) -> int | None:
        by = self.summary.get("inputs", {}).get("by_component", {})
        n = by.get(f"{sysid}:{COMPID}")
        return None if n is None else int(n)

    @property
    def vehicles(self) -> list[dict[str, Any]] | None:
        """The per-twin records, or None where the listener's summary has none."""
        v = self.summary.get("vehicles")
        return v if isinstance(v, list) else None

    def twin(self, sysid: int) -> dict[str, Any] | None:
        for v in self.vehicles or []:
            if isinstance(v, dict) and v.get("sysid") == sysid:
                return v
        return None

    def forecasts_of(self, sysid: int) -> int:
        twin = self.twin(sysid)
        return int(twin.get("forecasts") or 0) if twin else 0


def listen_run(
    label: str,
    specs: list[VehicleSpec],
    duration_s: float,
    rate_scale: float,
    senders: str,
    tmp: Path,
) -> Run:
    """Starts ``twin listen``, streams ``specs`` at once, SIGTERMs it, reads summary and MCAP."""
    port = free_udp_port()
    name = label.split(",")[0].replace(" ", "-")
    out, summary_path = tmp / f"{name}.mcap", tmp / f"{name}.summary.json"
    cmd = [sys.executable, "-m", "twin", "listen", f"udp:{port}", "-o", str(out)]
    cmd += ["--summary-json", str(summary_path)]
    tail: collections.deque[str] = collections.deque(maxlen=20)
    state: dict[str, subprocess.Popen] = {}

    def start_listener() -> None:  # once the flights are built, just before they stream
        proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
        state["proc"] = proc
        wait_for_line(proc, "listening", 60.0)
        threading.Thread(target=_drain, args=(proc.stderr, tail), daemon=True).start()

    try:
        sent = SENDERS[senders](specs, duration_s, rate_scale, f"127.0.0.1:{port}", start_listener)
        time.sleep(SETTLE_S)
    finally:
        proc = state.get("proc")
        rc = -1
        if proc is not None:
            proc.send_signal(signal.SIGTERM)
            rc = proc.wait(timeout=60)
    if not summary_path.exists():
        raise SystemExit(
            f"{label}: twin listen (exit code {rc}) wrote no summary; its stderr ended:\n"
            + "\n".join(tail)
        )
    summary = json.loads(summary_path.read_text())
    topics: collections.Counter[str] = collections.Counter()
    with out.open("rb") as f:
        for _, channel, _ in make_reader(f, validate_crcs=True).iter_messages():
            topics[channel.topic] += 1
    if rc != 0:
        print(f"{label}: twin listen exited with {rc}; its stderr ended:", *tail, sep="\n  ")
    return Run(label, [s.sysid for s in specs], sent, rc, summary, topics, duration_s)


# --- reporting -------------------------------------------------------------------------------


def _ms(us: Any) -> float:
    return float(us) / 1000 if isinstance(us, int | float) else float("inf")


def _fmt_ms(us: Any) -> str:
    return f"{float(us) / 1000:.2f} ms" if isinstance(us, int | float) else "n/a"


def print_run(run: Run) -> None:
    lat, proc_us = run.latency, run.summary.get("processing") or {}
    n_out = sum(run.topics.values())
    rate = run.sent_total / run.duration_s
    seconds = max(s.seconds for s in run.sent.values())
    print(
        f"{run.label}: streamed {run.sent_total:,} messages in {seconds:.1f} s "
        f"({rate:,.0f} msg/s offered); received {run.received:,}, lost {run.lost:,}; "
        f"exit code {run.rc}; output {n_out:,} messages"
    )
    ratio = ""
    if isinstance(lat.get("p50_us"), int | float) and proc_us.get("p50_us"):
        ratio = f" (latency/compute at p50: {lat['p50_us'] / proc_us['p50_us']:.1f}x)"
    compute = (
        f"; compute per forecast step p50 {proc_us['p50_us']:.0f} us{ratio}"
        if isinstance(proc_us.get("p50_us"), int | float)
        else ""
    )
    print(
        f"  latency arrival -> forecast written over {lat.get('n', 0):,} forecasts: "
        f"p50 {_fmt_ms(lat.get('p50_us'))}, p99 {_fmt_ms(lat.get('p99_us'))}, "
        f"max {_fmt_ms(lat.get('max_us'))}{compute}"
    )


def print_vehicles(run: Run) -> None:
    """One line per sysid sent, then any twin the listener opened for a sysid nobody sent."""
    if run.vehicles is None:
        print(
            f"  the listener's summary has no 'vehicles' list (a twin per vehicle is not in this "
            f"build of twin listen?); top-level keys: {', '.join(sorted(run.summary))}"
        )
    for sysid in run.sysids:
        sent = run.sent[sysid].total
        got = run.received_by(sysid)
        link = f"sent {sent:,}, received {'n/a' if got is None else f'{got:,}'}"
        if got is not None:
            link += f", lost {sent - got:,}"
        twin = run.twin(sysid)
        # forecasts in the MCAP: the primary keeps /twin/..., another writes /twin/<sysid>/...
        primary = bool(twin.get("primary")) if twin is not None else sysid == 1
        prefix = "/twin" if primary else f"/twin/{sysid}"
        in_mcap = run.topics.get(f"{prefix}/forecast", 0)
        if twin is None:
            what = "no twin in the summary" if run.vehicles is not None else "twin: n/a"
            print(f"  vehicle {sysid}: {link}; {what}; {prefix}/forecast in MCAP: {in_mcap:,}")
            continue
        lat = twin.get("latency") or {}
        role = "primary" if primary else "secondary"
        forecasts = int(twin.get("forecasts") or 0)
        mcap = f"{in_mcap:,} on {prefix}/forecast"
        if in_mcap != forecasts:
            mcap += " - MISMATCH"
        print(
            f"  vehicle {sysid} ({role}, {twin.get('status', '?')}): {link}; "
            f"estimates {twin.get('estimates', 0):,}, forecasts {forecasts:,} "
            f"({mcap}), errors {twin.get('errors', 0):,}; latency over "
            f"{lat.get('n', 0):,}: p50 {_fmt_ms(lat.get('p50_us'))}, "
            f"p99 {_fmt_ms(lat.get('p99_us'))}"
        )
    for v in run.vehicles or []:
        if isinstance(v, dict) and v.get("sysid") not in run.sysids:
            print(
                f"  unexpected twin for sysid {v.get('sysid')}: forecasts {v.get('forecasts', 0)}"
            )


def _verdict(name: str, ok: bool) -> str:
    return f"{name}: {'PASS' if ok else 'FAIL'}"


def single_vehicle(args: argparse.Namespace, tmp: Path) -> int:
    run = listen_run(
        "1 vehicle", [VehicleSpec(1, args.seed)], args.duration, args.rate_scale, args.senders, tmp
    )
    print_run(run)
    ok = run.lost == 0 and run.rc == 0 and run.p99_ms <= TARGET_P99_MS
    print(f"targets: zero loss, p99 <= {TARGET_P99_MS:g} ms: {'PASS' if ok else 'FAIL'}")
    return 0 if ok else 1


def multi_vehicle(args: argparse.Namespace, tmp: Path) -> int:
    n = args.vehicles
    specs = [VehicleSpec(k, args.seed + k - 1) for k in range(1, n + 1)]
    base = None
    if not args.no_baseline:
        label = "baseline, vehicle 1 alone"
        base = listen_run(label, specs[:1], args.duration, args.rate_scale, args.senders, tmp)
        print_run(base)
    multi = listen_run(
        f"{n} vehicles at once", specs, args.duration, args.rate_scale, args.senders, tmp
    )
    print_run(multi)
    print_vehicles(multi)

    checks: list[tuple[str, bool]] = []
    runs = [r for r in (base, multi) if r is not None]
    checks.append(
        (
            "zero loss" + (" in both runs" if base else ""),
            all(r.lost == 0 for r in runs),
        )
    )
    checks.append(("listener exit code 0", all(r.rc == 0 for r in runs)))
    twins = "both twins" if n == 2 else f"all {n} twins"
    if multi.vehicles is None:
        checks.append((f"{twins} (summary has no 'vehicles')", False))
    else:
        missing = [s.sysid for s in specs if multi.forecasts_of(s.sysid) <= 0]
        label = f"{twins} (sysids 1..{n} each with forecasts > 0)"
        if missing:
            label += f"; none for sysid {', '.join(map(str, missing))}"
        checks.append((label, not missing))
    p99 = f"p99 with {n} vehicles {multi.p99_ms:.2f} ms"
    if base is not None:
        bound = base.p99_ms + MULTI_MARGIN_MS
        p99 += f" <= single {base.p99_ms:.2f} ms + {MULTI_MARGIN_MS:g} ms = {bound:.2f} ms"
        print(
            f"for information: single-vehicle p99 <= {TARGET_P99_MS:g} ms: "
            f"{'yes' if base.p99_ms <= TARGET_P99_MS else 'no'}"
        )
    else:
        bound = TARGET_P99_MS
        p99 += f" <= {TARGET_P99_MS:g} ms (no baseline)"
    checks.append((p99, multi.p99_ms <= bound))
    for name, ok in checks:
        print("target " + _verdict(name, ok))
    ok = all(ok for _, ok in checks)
    print(f"targets: {'PASS' if ok else 'FAIL'}")
    return 0 if ok else 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument(
        "--duration", type=float, default=None, help="flight time, s (default 60; 30 with N >= 2)"
    )
    ap.add_argument(
        "--rate-scale",
        type=float,
        default=8.4,
        help="stream rate multiplier, per vehicle (8.4: ~2,000 msg/s)",
    )
    ap.add_argument("--seed", type=int, default=0, help="vehicle k flies seed + k - 1")
    ap.add_argument(
        "--vehicles",
        type=int,
        default=1,
        metavar="N",
        help="simulated vehicles streaming at once, system ids 1..N (default 1)",
    )
    ap.add_argument(
        "--senders",
        choices=sorted(SENDERS),
        default="thread",
        help="one sender thread or process per vehicle (default thread)",
    )
    ap.add_argument(
        "--no-baseline",
        action="store_true",
        help=f"N >= 2: skip the single-vehicle run (then target p99 <= {TARGET_P99_MS:g} ms)",
    )
    ap.add_argument(
        "--keep", type=Path, default=None, metavar="DIR", help="keep summaries and MCAPs in DIR"
    )
    args = ap.parse_args(argv)
    if args.vehicles < 1 or args.vehicles > 254:
        ap.error("--vehicles must be in 1..254")
    if args.duration is None:
        args.duration = 60.0 if args.vehicles == 1 else 30.0
    with tempfile.TemporaryDirectory() as tmp:
        where = Path(tmp) if args.keep is None else args.keep
        where.mkdir(parents=True, exist_ok=True)
        run = single_vehicle if args.vehicles == 1 else multi_vehicle
        return run(args, where)


if __name__ == "__main__":
    sys.exit(main())
