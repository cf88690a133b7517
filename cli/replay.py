"""``twin replay``: run the streaming twin over a log (.tlog or MAVLink-in-MCAP).

twin replay flight.tlog -o flight.twin.mcap     # Kalman filter -> forecasts -> realised errors
twin replay flight.mcap --realtime               # paced as recorded
twin replay logs/ -o replays/ --jobs 2           # many logs, in parallel, into a folder
"""

from __future__ import annotations

import argparse
import threading
from pathlib import Path
from typing import Any

from twin.cli import EXIT_INTERRUPTED
from twin.cli._args import positive_float, writable_path
from twin.cli._signals import stop_on_signals
from twin.cli._twin_run import (
    Paced,
    add_twin_options,
    default_output,
    expand_logs,
    load_twin_config,
    print_config,
    require_viewer_sdk,
    run_twin,
)


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "replay",
        help="run the twin over a log (.tlog, .mcap, .bin, .log, .ulg) into an output MCAP",
        description="Reads a MAVLink log (a .tlog, or MAVLink in MCAP as `twin simulate` and "
        "`twin convert` write), estimates the 12-D state with a Kalman filter, forecasts the "
        "next 2.5 s with the B-spline operator at 10 Hz, measures each forecast's realised "
        "error, and writes inputs, estimates, forecasts, errors, stats and Foxglove viewer "
        "channels to an MCAP file. Prints a summary table.",
    )
    p.add_argument(
        "source",
        metavar="LOG",
        nargs="+",
        help="the log to replay: .tlog, .mcap, DataFlash .bin/.log, ULog .ulg; several, or "
        "folders of them, are replayed in parallel into the folder -o names",
    )
    p.add_argument(
        "-o",
        "--output",
        metavar="FILE",
        default=None,
        help="output MCAP (default: <log stem>.twin.mcap here); with several logs, a folder "
        "(default: replays/) receiving <stem>.twin.mcap and <stem>.json for each",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=None,
        metavar="N",
        help="with several logs: replays at once (default: the number of cores)",
    )
    p.add_argument(
        "--realtime",
        action="store_true",
        help="pace the replay at the log's own speed (see --speed)",
    )
    p.add_argument(
        "--speed",
        type=positive_float,
        default=None,
        help="with --realtime or --serve: pace multiplier (default 1 = as recorded); served, "
        "the Foxglove app's playback controls then pause, speed up and seek forward",
    )
    p.add_argument(
        "--single-process",
        action="store_true",
        help="read, filter, forecast and write in this one process (by default one worker "
        "process reads the log and runs the Kalman filter, another writes the output and "
        "this one forecasts: a replay uses two cores)",
    )
    add_twin_options(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Replays; 0 on success, 130 when stopped by Ctrl-C or SIGTERM (the output is still
    valid, with its summary)."""
    from twin.adapters.sources import open_source
    from twin.adapters.workers import _worker
    from twin.adapters.workers.process_source import ProcessSource
    from twin.errors import ConfigError
    from twin.stream.estimator import KalmanEstimator

    if args.print_config:
        return print_config(args)
    require_viewer_sdk(args)  # without the SDK: say so before anything starts
    logs = expand_logs(args.source)
    if len(logs) > 1 or Path(args.source[0]).is_dir():
        return run_many(args, logs)
    args.source = str(logs[0])
    if args.output is not None:
        try:
            args.output = writable_path(args.output)
        except argparse.ArgumentTypeError as exc:
            raise ConfigError(str(exc)) from None
    if args.speed is not None and not (args.realtime or args.serve is not None):
        raise ConfigError("--speed paces a replay; use it with --realtime or --serve")
    output = args.output or default_output(args.source)
    config = load_twin_config(args)
    stop = threading.Event()
    workers = not args.single_process
    _worker.relax_gc()  # this process streams short-lived records (see _worker.relax_gc)
    direct = None  # the reader's passthrough pipe to the writer
    if workers:  # read and filter in one worker, write in another (see --single-process)
        if not args.no_passthrough and args.serve is None:  # (served: this process writes)
            direct = _worker.pipe(between_workers=True)
        source = ProcessSource(
            args.source,
            estimator=KalmanEstimator(config.estimator),
            passthrough_to=None if direct is None else direct[1],
            keep_dropped=True,
            sysid=args.sysid,
        )
    else:
        source = open_source(args.source, keep_dropped=True, sysid=args.sysid)
    try:
        with source, stop_on_signals(stop, sigterm=True):
            pace = args.realtime or args.serve is not None  # a viewer watches as recorded
            playback = None
            if args.serve is not None:  # the app's playback controls, over the log's span
                from twin.adapters.mcap.live_playback import PlaybackControl, log_time_span

                with open_source(args.source, keep_dropped=True, sysid=args.sysid) as scan:
                    span = log_time_span(scan)
                playback = PlaybackControl(args.speed or 1.0, span, should_stop=stop.is_set)
            paced = Paced(source, args.speed or 1.0, stop, pacer=playback) if pace else source
            summary = run_twin(
                paced,
                args,
                output,
                live=False,
                stop=stop,
                config=config,
                estimator=source.estimates() if workers else None,
                writer_process=workers,
                passthrough_from=None if direct is None else direct[0],
                playback=playback,
            )
    finally:
        if direct is not None:
            _worker.release(*direct)  # (the workers' copies are theirs)
    if summary["status"] == "stopped":
        return EXIT_INTERRUPTED
    return _stopped_early(source.problems, output)


def _stopped_early(problems: list[str], output: Path) -> int:
    """1 (with one error line) when the input MCAP was damaged or cut off before its end, so
    the replay (written whole to ``output``) stopped there; else 0."""
    from twin.cli._damage import report_stopped_early

    return report_stopped_early("replay", problems, f"{output} holds the replay of those")


#: Options ``run_many`` hands on to each replay (name -> flag), and the flags without a value.
_HANDED_ON = {"model": "--model", "config": "--config", "rate": "--rate", "sysid": "--sysid"}
_FLAGS = {"no_viewer": "--no-viewer", "no_passthrough": "--no-passthrough"}


def run_many(args: argparse.Namespace, logs: list[Path]) -> int:
    """Replays every log in its own process (``--jobs`` at once) into a folder; prints a line
    per log as it ends and a table at the end; 1 when any failed."""
    import os
    import subprocess
    import sys
    from concurrent.futures import ThreadPoolExecutor

    from tqdm import tqdm

    from twin.errors import ConfigError

    if args.realtime:
        raise ConfigError("--realtime paces one log; replay several without it")
    if args.serve is not None:
        raise ConfigError("--serve shows one log; replay several without it")
    if args.summary_json:
        raise ConfigError(
            "--summary-json is for one log; with several, each goes to DIR/<stem>.json"
        )
    jobs = args.jobs if args.jobs is not None else (os.cpu_count() or 1)
    if jobs < 1:
        raise ConfigError(f"--jobs must be >= 1, got {jobs}")
    out_dir = Path(args.output or "replays")
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError(f"{out_dir} is a file; with several logs -o names a folder")
    out_dir.mkdir(parents=True, exist_ok=True)
    stems = [p.stem for p in logs]
    names = [s if stems.count(s) == 1 else f"{s}.{i}" for i, s in enumerate(stems)]
    extra: list[str] = []
    for name, flag in _HANDED_ON.items():
        if getattr(args, name) is not None:
            extra += [flag, str(getattr(args, name))]
    extra += [flag for name, flag in _FLAGS.items() if getattr(args, name)]
    extra += ["--viewer-encoding", args.viewer_encoding]

    def one(i: int) -> tuple[int, int, str]:
        out, js = out_dir / f"{names[i]}.twin.mcap", out_dir / f"{names[i]}.json"
        cmd = [sys.executable, "-m", "twin", "replay", str(logs[i]), "-o", str(out)]
        cmd += ["--single-process", "--quiet", "--summary-json", str(js), *extra]
        done = subprocess.run(cmd, capture_output=True, text=True, check=False)
        lines = [x for x in done.stderr.splitlines() if x.strip()]
        return i, done.returncode, lines[-1] if lines else ""

    results: dict[int, tuple[int, str]] = {}
    bar = None if args.quiet else tqdm(total=len(logs), desc="replaying", unit="log")
    with ThreadPoolExecutor(max_workers=min(jobs, len(logs))) as pool:
        for i, code, last in pool.map(one, range(len(logs))):
            results[i] = (code, last)
            if bar is not None:
                bar.update()
    if bar is not None:
        bar.close()
    rows = [_row(logs[i], out_dir / f"{names[i]}.json", *results[i]) for i in range(len(logs))]
    if not args.quiet:
        print("\n".join(rows), file=sys.stderr)
        ok = sum(code == 0 for code, _ in results.values())
        print(f"wrote {ok} of {len(logs)} replays to {out_dir}/", file=sys.stderr)
    return 1 if any(code not in (0, EXIT_INTERRUPTED) for code, _ in results.values()) else 0


def _row(log: Path, summary_path: Path, code: int, last: str) -> str:
    """One line of the table: the log, its forecasts and speed, its position RMSE at the last
    horizon against constant velocity (setpoint held), or its error."""
    import json

    if code != 0 or not summary_path.is_file():
        return f"  {log.name:40s} FAILED ({last or f'exit code {code}'})"
    summary: dict[str, Any] = json.loads(summary_path.read_text())
    from twin.stream.error_tracker import last_horizon_position

    found = last_horizon_position(summary.get("error_summary") or {})
    if found is None:
        errors = "no realised errors with the setpoint held"
    else:
        reference, twin, cv = found
        errors = f"held: twin {twin:.3f} m vs cv {cv:.3f} m (vs {reference})"
    return (
        f"  {log.name:40s} {summary.get('forecasts', 0):6,} forecasts, "
        f"{summary.get('x_realtime') or 0:6.1f}x real time; {errors}"
    )
