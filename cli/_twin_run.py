"""What ``twin replay`` and ``twin listen`` share: their options and the run itself."""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from twin.cli._args import positive_float, writable_path

#: Live runs flush smaller MCAP chunks: compressing one costs ~0.4 ms instead of ~3.5 ms for
#: 1 MiB, which would otherwise delay the packets behind it.
LIVE_CHUNK_BYTES = 128 * 1024
#: A live recording is synced to disk (chunk closed, flushed, fsynced) every this many seconds
#: of input, so a killed run loses at most about this much (``twin recover`` rebuilds the rest).
LIVE_SYNC_S = 1.0


def sysid_arg(text: str) -> int:
    """A MAVLink system id, 1..255 (argparse type)."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if not 1 <= value <= 255:
        raise argparse.ArgumentTypeError(f"a MAVLink system id is 1..255, got {text!r}")
    return value


def serve_address(text: str) -> str:
    """``--serve HOST:PORT``, checked (argparse type); ``LiveServer`` parses it again."""
    from twin.adapters.mcap.live_server import parse_address
    from twin.errors import ConfigError

    try:
        parse_address(text)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def require_viewer_sdk(args: argparse.Namespace) -> None:
    """Fails at once, with one line naming the extra, when ``--serve`` or ``--viewer-encoding
    protobuf`` is asked for without foxglove-sdk."""
    if getattr(args, "serve", None) is not None:
        from twin.adapters.mcap.live_server import require_sdk

        require_sdk()
    if getattr(args, "viewer_encoding", "json") == "protobuf" and not args.no_viewer:
        from twin.adapters.mcap.foxglove_protobuf import require_messages

        require_messages()


def add_twin_options(p: argparse.ArgumentParser) -> None:
    """Options of the streaming twin (model, configuration, outputs)."""
    p.add_argument(
        "--model",
        metavar="FILE",
        default=None,
        help="operator model file (default: the shipped model)",
    )
    p.add_argument(
        "--config",
        metavar="FILE",
        default=None,
        help="TOML/JSON with [estimator] [forecaster] [pipeline] sections "
        "(see --print-config for every key and its default)",
    )
    p.add_argument(
        "--rate",
        type=positive_float,
        default=None,
        metavar="HZ",
        help="forecasts per second of flight time (default 10)",
    )
    p.add_argument(
        "--sysid",
        type=sysid_arg,
        default=None,
        metavar="N",
        help="twin only the vehicle with this MAVLink system id (default: one twin per "
        "vehicle, each a system whose HEARTBEAT says it flies; the first keeps the /twin/... "
        "topics, others write /twin/<sysid>/...); ground stations, gimbals and companion "
        "computers are passed through, never fused",
    )
    p.add_argument(
        "--no-viewer", action="store_true", help="leave the Foxglove viewer channels out"
    )
    p.add_argument(
        "--viewer-encoding",
        choices=("json", "protobuf"),
        default="json",
        help="encoding of the /viewer/... channels: json (jsonschema, default) or protobuf "
        "(Foxglove's protobuf types, which Rerun and PlotJuggler also decode; needs pip "
        "install 'twin[viewer]'); the /twin/... channels stay JSON",
    )
    p.add_argument(
        "--no-passthrough",
        action="store_true",
        help="leave the input MAVLink messages out of the output",
    )
    p.add_argument(
        "--summary-json",
        type=writable_path,
        metavar="FILE",
        default=None,
        help="also write the final summary as JSON",
    )
    p.add_argument(
        "--serve",
        nargs="?",
        const="127.0.0.1:8765",
        default=None,
        type=serve_address,
        metavar="HOST:PORT",
        help="also serve the output's channels live over the Foxglove WebSocket protocol "
        "(default 127.0.0.1:8765; port 0: any free port); needs pip install 'twin[viewer]'",
    )
    p.add_argument("--quiet", action="store_true", help="no progress, no summary")
    p.add_argument(
        "--print-config",
        action="store_true",
        help="print the configuration (defaults, or --config merged) as TOML and exit",
    )


def load_twin_config(args: argparse.Namespace):  # -> TwinConfig
    """The configuration from ``--config`` with ``--rate`` applied."""
    from dataclasses import replace

    from twin.stream.config import load_config

    config = load_config(args.config)
    if args.rate is not None:
        config = replace(config, forecaster=replace(config.forecaster, rate_hz=args.rate))
    return config


def print_config(args: argparse.Namespace) -> int:
    from twin.stream.config import to_toml

    print(to_toml(load_twin_config(args)), end="")
    return 0


#: The log files ``twin replay`` reads (``twin.adapters.sources.FILE_SOURCES``; a test checks).
LOG_SUFFIXES = (".tlog", ".mcap", ".bin", ".log", ".ulg")


def expand_logs(specs: list[str]) -> list[Path]:
    """The log files named, folders expanded to the logs in them (sorted)."""
    from twin.errors import ConfigError

    out: list[Path] = []
    for spec in specs:
        path = Path(spec)
        if path.is_dir():
            found = sorted(p for p in path.iterdir() if p.suffix.lower() in LOG_SUFFIXES)
            if not found:
                raise ConfigError(f"{path} holds no logs ({', '.join(LOG_SUFFIXES)})")
            out += found
        else:
            out.append(path)
    return out


def default_output(spec: str) -> Path:
    """``flight.tlog`` (or .mcap, .bin, .log, .ulg) -> ``flight.twin.mcap`` here; a live link
    -> ``twin-live.mcap``."""
    path = Path(spec)
    if path.suffix.lower() in LOG_SUFFIXES:
        return Path(path.stem + ".twin.mcap")
    return Path("twin-live.mcap")


def _check_not_the_input(source: str, output: Path) -> None:
    """Refuses to write the output over the input log (it would destroy the input)."""
    from twin.errors import ConfigError

    src = Path(source)
    if src.exists() and output.exists() and os.path.samefile(src, output):
        raise ConfigError(f"the output {output} is the input log; give another -o FILE")


class Paced:
    """A source whose items come no faster than their arrival times, scaled by ``speed``
    (1 = as recorded); ``stop`` ends a wait early. ``pacer``: what paces instead (a served
    replay's ``PlaybackControl``, which the viewer pauses and speeds up; told the end)."""

    def __init__(self, source: Any, speed: float, stop: threading.Event, pacer: Any = None) -> None:
        from twin.adapters.mavlink.udp import Pacer

        self.source = source
        self.describe = source.describe
        self.size_hint = getattr(source, "size_hint", None)
        self._pacer = pacer if pacer is not None else Pacer(speed, should_stop=stop.is_set)

    @property
    def stats(self) -> Any:
        return self.source.stats  # (a worker's source replaces its stats as it goes)

    def __iter__(self) -> Iterator[Any]:
        for item in self.source:
            self._pacer.wait_until(item.arrival_ns)
            yield item
        ended = getattr(self._pacer, "ended", None)
        if ended is not None:
            ended()


def run_twin(
    source: Any,
    args: argparse.Namespace,
    output: Path,
    *,
    live: bool,
    stop: threading.Event,
    config: Any = None,
    estimator: Any = None,
    writer_process: bool = False,
    passthrough_from: Any = None,
    playback: Any = None,
) -> dict[str, Any]:
    """Runs the twin over an open ``source`` into ``output`` (+ console); returns the summary.

    ``config``: the TwinConfig (default: from the options); ``estimator``: the pipeline's
    estimator when not the configured Kalman filter (a worker's, see ``ProcessSource``);
    ``writer_process``: write the MCAP in a worker process (``ProcessSink``), which takes the
    passthrough from ``passthrough_from`` when given (a ``ProcessSource``'s pipe);
    ``playback``: the served replay's ``PlaybackControl`` (the app's playback controls).
    The output MCAP is finished (valid, with its summary record) however the run ends.
    """
    import contextlib
    import functools

    from tqdm import tqdm

    from twin import __version__
    from twin.adapters.mcap.twin_sink import McapTwinSink
    from twin.adapters.workers.process_sink import ProcessSink
    from twin.cli._console import ConsoleSink
    from twin.stream.assemble import assemble
    from twin.stream.sink import FanOut

    config = load_twin_config(args) if config is None else config
    _check_not_the_input(args.source, output)
    require_viewer_sdk(args)
    server = None
    if getattr(args, "serve", None) is not None:
        from twin.adapters.mcap.live_server import LiveServer, parse_address

        server = LiveServer(*parse_address(args.serve), playback=playback)  # no SDK: fails
        writer_process = False  # the server publishes what this process writes
    console = ConsoleSink(live=live, quiet=args.quiet)
    pipeline = assemble(config, FanOut([]), args.model, estimator)  # the model loads first
    metadata = {
        "version": __version__,
        "input": str(args.source),
        "model": str(args.model) if args.model else "shipped default",
        "model_id": pipeline.forecaster.model_id,
        "config": config.to_dict(),
    }
    make_mcap = functools.partial(
        McapTwinSink,
        output,
        metadata,
        passthrough=not args.no_passthrough,
        viewer=not args.no_viewer,
        viewer_encoding=getattr(args, "viewer_encoding", "json"),
        chunk_size=LIVE_CHUNK_BYTES if live or server is not None else 1 << 20,
        tee=None if server is None else server.tee,
        sync_interval_s=LIVE_SYNC_S if live else None,
    )
    if writer_process:
        mcap = ProcessSink(make_mcap, passthrough_from=passthrough_from)
    else:
        mcap = make_mcap()
    pipeline.sink = FanOut([mcap, console])
    total = getattr(source, "size_hint", None)
    with (
        contextlib.nullcontext() if server is None else server,
        mcap,
        tqdm(
            total=total,
            unit="msg",
            desc="replaying",
            disable=True if args.quiet or live else None,  # None: only on a terminal
            leave=False,
            file=sys.stderr,
        ) as bar,
    ):
        if server is not None:
            print(f"serving Foxglove WebSocket on {server.url}", file=sys.stderr, flush=True)
        summary = pipeline.run(source, stop=stop, on_item=lambda _: bar.update())
    problems = list(getattr(getattr(source, "source", source), "problems", []))
    if problems and not args.quiet:
        for problem in problems[:5]:
            print(f"warning: {problem}", file=sys.stderr)
        if len(problems) > 5:
            print(f"warning: ... and {len(problems) - 5} more problems", file=sys.stderr)
    if args.summary_json is not None:
        from twin.adapters.jsonable import jsonable

        Path(args.summary_json).write_text(json.dumps(jsonable(summary), indent=2) + "\n")
    if not args.quiet:
        print(f"wrote {output}", file=sys.stderr)
    return summary
