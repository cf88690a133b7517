"""What ``--viewer-encoding protobuf`` costs against the JSON viewer channels, in one run.

Simulates a flight of the default mission (MAVLink-in-MCAP, with GPS: the map channels are
written too), then replays it as ``twin replay --single-process`` does, once with JSON viewer
channels (the baseline) and once with Foxglove protobuf ones, ``--repeats`` times interleaved
so that a change of machine load hits both alike. Prints the median wall time and x real time
of each, the ratio to the baseline, the output sizes and the viewer channels' message counts
(which must be equal).

    python bench/bench_viewer_encoding.py                 # 120 s flight, 3 repeats
    python bench/bench_viewer_encoding.py --duration 60 --repeats 1
"""

from __future__ import annotations

import argparse
import contextlib
import io
import statistics
import tempfile
import time
from pathlib import Path

from mcap.reader import make_reader

from twin.adapters.sim_output import write_mcap
from twin.cli import main as twin
from twin.simulator import default_mission, fly


def _viewer_counts(path: Path) -> dict[str, int]:
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    counts = summary.statistics.channel_message_counts
    return {
        c.topic: counts.get(i, 0)
        for i, c in summary.channels.items()
        if c.topic.startswith("/viewer/")
    }


def _replay(log: Path, out: Path, encoding: str) -> float:
    argv = ["replay", str(log), "-o", str(out), "--quiet", "--single-process"]
    start = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        code = twin([*argv, "--viewer-encoding", encoding])
    if code != 0:
        raise SystemExit(f"twin replay --viewer-encoding {encoding} exited {code}")
    return time.perf_counter() - start


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=120.0, help="flight length (s)")
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        log = folder / "flight.mcap"
        write_mcap(fly(default_mission(seed=0, duration_s=args.duration), seed=0), log)
        times: dict[str, list[float]] = {"json": [], "protobuf": []}
        for _ in range(args.repeats):
            for encoding in times:
                times[encoding].append(_replay(log, folder / f"{encoding}.mcap", encoding))
        base = statistics.median(times["json"])
        counts = {e: _viewer_counts(folder / f"{e}.mcap") for e in times}
        print(f"{args.duration:.0f} s flight, median of {args.repeats}, --single-process")
        for encoding, values in times.items():
            wall = statistics.median(values)
            size = (folder / f"{encoding}.mcap").stat().st_size / 1e6
            print(
                f"  {encoding:9s} {wall:6.2f} s  {args.duration / wall:6.1f}x real time  "
                f"x{wall / base:.3f} of json  output {size:.1f} MB  "
                f"{sum(counts[encoding].values()):,} viewer messages"
            )
        same = counts["json"] == counts["protobuf"]
        print(f"  viewer channels and counts equal: {same}; map channels: "
              f"{counts['json'].get('/viewer/location', 0):,} LocationFix, "
              f"{counts['json'].get('/viewer/forecast/geojson', 0):,} GeoJSON")  # fmt: skip


if __name__ == "__main__":
    main()
