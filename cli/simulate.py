"""``twin simulate``: fly the built-in quadrotor and emit its MAVLink telemetry to a log or UDP.

twin simulate -o flight.mcap          # MAVLink-in-MCAP + /truth/state
twin simulate -o flight.tlog          # tlog + flight.truth.npz beside it
twin simulate --udp 127.0.0.1:14550   # live, at real-time pace (--speed 10: ten times faster)
twin simulate --vehicle px4-x500 --mission moving --telemetry radio -o px4.mcap
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

from twin.cli import EXIT_INTERRUPTED
from twin.cli._args import positive_float, writable_path
from twin.cli._signals import stop_on_signals
from twin.errors import ConfigError
from twin.simulator.mission import DEFAULT_MISSION, MISSION_HELP, MISSIONS
from twin.simulator.sensors import DEFAULT_TELEMETRY, TELEMETRY_HELP, TELEMETRY_PROFILES
from twin.vehicle.dynamics import DEFAULT_PRESET, DYNAMICS
from twin.vehicle.fleet import DEFAULT_VEHICLE, VEHICLE_HELP, VEHICLES

if TYPE_CHECKING:
    from twin.adapters.sim_output import OutputSummary

DEFAULT_UDP_TARGET = "127.0.0.1:14550"


def _speed(text: str) -> float:
    """A replay speed >= 0; 0 or inf: as fast as possible."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if math.isnan(value) or value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0 (0 or inf: no pacing), got {text}")
    return value


def _named_choice(
    p: argparse.ArgumentParser,
    flag: str,
    metavar: str,
    what: str,
    registry: Mapping[str, object],
    helps: Mapping[str, str],
    default: str,
) -> None:
    """An option choosing one name of a registry, each name explained in ``--help``."""
    p.add_argument(
        flag,
        choices=list(registry),
        default=default,
        metavar=metavar,
        help=f"{what}: "
        + "; ".join(f"{k}: {helps.get(k, '')}" for k in registry)
        + f" (default {default})",
    )


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "simulate",
        help="fly the built-in quadrotor; write MAVLink telemetry to .mcap/.tlog or send it by UDP",
        description="Flies a mission (hover, waypoints, disturbances) with the built-in "
        "closed-loop quadrotor and emits realistic MAVLink 2 telemetry (rates, noise, "
        "dropouts): to an MCAP file (MAVLink JSON channels + /truth/state), to a tlog "
        "(+ <stem>.truth.npz), or live over UDP at real-time pace.",
    )
    out = p.add_mutually_exclusive_group(required=True)
    out.add_argument(
        "-o",
        "--output",
        type=writable_path,
        metavar="FILE",
        help="output log; the format follows the suffix: .mcap or .tlog",
    )
    out.add_argument(
        "--udp",
        nargs="?",
        const=DEFAULT_UDP_TARGET,
        metavar="HOST:PORT",
        help=f"send over UDP to a ground station (default {DEFAULT_UDP_TARGET})",
    )
    p.add_argument(
        "--speed",
        type=_speed,
        default=None,
        help="with --udp: pace multiplier, 1 = real time (default), 0 or inf = no pacing",
    )
    p.add_argument(
        "--duration", type=positive_float, default=60.0, help="flight time, s (default 60)"
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (mission, noise, dropouts)")
    p.add_argument(
        "--preset",
        choices=sorted(DYNAMICS),
        default=None,
        help=f"dynamics of the reference vehicle (default {DEFAULT_PRESET}; foreign vehicles "
        "are rigid bodies)",
    )
    _named_choice(
        p, "--vehicle", "NAME", "airframe and autopilot", VEHICLES, VEHICLE_HELP, DEFAULT_VEHICLE
    )
    _named_choice(p, "--mission", "NAME", "what to fly", MISSIONS, MISSION_HELP, DEFAULT_MISSION)
    _named_choice(
        p,
        "--telemetry",
        "PROFILE",
        "telemetry rates and link",
        TELEMETRY_PROFILES,
        TELEMETRY_HELP,
        DEFAULT_TELEMETRY,
    )
    p.add_argument(
        "--rate-scale",
        type=positive_float,
        default=None,
        help="multiply every telemetry stream's rate (e.g. 0.5 halves them)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    p.set_defaults(run=run)


def _human_bytes(n: int) -> str:
    size = float(n)
    for unit in ("B", "kB", "MB", "GB"):
        if size < 1000 or unit == "GB":
            return f"{size:.0f} {unit}" if unit == "B" else f"{size:.1f} {unit}"
        size /= 1000
    raise AssertionError  # unreachable


def _print_summary(s: OutputSummary, args: argparse.Namespace, flight_s: float) -> None:
    emitted = s.total + s.dropped
    share = 100.0 * s.dropped / emitted if emitted else 0.0
    what = args.preset or DEFAULT_PRESET
    if args.vehicle != DEFAULT_VEHICLE:
        what = args.vehicle
    extras = [v for v, d in ((args.mission, DEFAULT_MISSION), (args.telemetry, DEFAULT_TELEMETRY))
              if v != d]  # fmt: skip
    what = ", ".join([what, *extras])
    print(
        f"simulated {flight_s:.1f} s (seed {args.seed}, {what}): {s.total} messages "
        f"delivered, {s.dropped} dropped ({share:.1f} %)"
    )
    for name, count in sorted(s.messages.items()):
        print(f"  {name:<28} {count:>8}  {count / flight_s if flight_s else 0.0:7.1f} Hz")
    rate = s.total / s.seconds if s.seconds > 0 else float("inf")
    verb = "sent" if s.format == "udp" else "wrote"
    truth = f"; truth in {s.truth}" if s.truth else "; truth not sent over UDP"
    print(
        f"{verb} {s.destination} ({s.format}): {_human_bytes(s.bytes)} in {s.seconds:.2f} s "
        f"({rate:,.0f} msg/s){truth}"
    )


def run(args: argparse.Namespace) -> int:
    """Simulates, then writes or streams; returns the exit code (130 when stopped by Ctrl-C)."""
    from tqdm import tqdm

    from twin.adapters import sim_output
    from twin.adapters.mavlink.udp import parse_target

    # Check every argument before the (slower) simulation.
    if args.output is not None:
        suffix = Path(args.output).suffix.lower()
        if suffix not in sim_output.FILE_WRITERS:
            choices = " or ".join(sorted(sim_output.FILE_WRITERS))
            raise ConfigError(
                f"cannot tell the format of {args.output}: give a file ending in {choices}"
            )
        if args.speed is not None:
            raise ConfigError("--speed paces a UDP stream; use it with --udp, not -o")
    else:
        parse_target(args.udp)

    import dataclasses

    from twin.simulator import fly, make_mission, telemetry_profile
    from twin.vehicle.closed_loop import ClosedLoop
    from twin.vehicle.fleet import get_vehicle

    if args.vehicle == DEFAULT_VEHICLE:
        vehicle = ClosedLoop.reference(args.preset or DEFAULT_PRESET)
    elif args.preset not in (None, DEFAULT_PRESET):
        raise ConfigError(
            f"--preset {args.preset} applies to the reference vehicle only; "
            f"{args.vehicle} is a rigid body"
        )
    else:
        vehicle = get_vehicle(args.vehicle)
    sensors = telemetry_profile(args.telemetry)
    if args.rate_scale is not None:
        sensors = dataclasses.replace(sensors, rate_scale=args.rate_scale)

    flight = fly(
        make_mission(args.mission, seed=args.seed, duration_s=args.duration),
        vehicle=vehicle,
        sensors=sensors,
        seed=args.seed,
    )

    stop = threading.Event()
    what = "sending" if args.output is None else "writing"
    with (
        tqdm(
            total=len(flight.emissions),
            unit="msg",
            desc=what,
            disable=args.quiet,
            leave=False,
            file=sys.stderr,
        ) as bar,
        stop_on_signals(stop),
    ):
        if args.output is None:
            summary = sim_output.stream_udp(
                flight,
                args.udp,
                1.0 if args.speed is None else args.speed,
                progress=bar.update,
                should_stop=stop.is_set,
            )
        else:
            writer = sim_output.FILE_WRITERS[Path(args.output).suffix.lower()]
            summary = writer(flight, args.output, progress=bar.update, should_stop=stop.is_set)

    if summary.interrupted:
        done = (
            f"sent {summary.total} messages to {summary.destination}"
            if args.output is None
            else f"{summary.destination} is a valid log of the first {summary.total} messages"
        )
        print(f"twin simulate: interrupted; {done}", file=sys.stderr)
        return EXIT_INTERRUPTED
    if not args.quiet:
        t = flight.truth_t_ns
        flight_s = (int(t[-1]) - int(t[0])) * 1e-9 if len(t) > 1 else args.duration
        _print_summary(summary, args, flight_s)
    return 0
