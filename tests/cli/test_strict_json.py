"""Every JSON text of a ``twin replay`` output parses as strict JSON (no ``NaN`` / ``Infinity``
tokens, which browsers and ``JSON.parse`` refuse): messages, passthrough included, schemas
and metadata. On a log whose JSON holds such tokens, on one small real log (fast), and on every
log in ``../shared/data`` (``-m slow``)."""

from __future__ import annotations

import contextlib
import io
import json
import re
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from tests.adapters._mcap_read import rewrite_mcap
from twin.adapters.mcap.twin_output import non_strict_json, strict_loads
from twin.adapters.sim_output import write_mcap
from twin.cli import main
from twin.simulator import default_mission, fly

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
REAL_LOGS = sorted(p for p in DATA.glob("*") if p.suffix in {".tlog", ".bin", ".log", ".ulg"})
#: The fast variant's log: small, and an onboard log (its JSON is the twin's own encoding).
SMALL_LOG = DATA / "arducopter-4.1-takeoff-hover.bin"


def _replay(log: Path, out: Path) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        code = main(["replay", str(log), "-o", str(out)])
    return code, err.getvalue()


def _replay_or_skip(log: Path, out: Path) -> None:
    code, err = _replay(log, out)
    lines = [line for line in err.splitlines() if "error:" in line]
    if code != 0 and lines and not out.exists():
        pytest.skip(f"twin replay cannot read {log.name}: {lines[-1]}")
    assert code == 0, err


def _with_tokens(src: Path, dst: Path) -> int:
    """``src`` rewritten with mcap's own writer, HIGHRES_IMU's temperature ``NaN`` and its
    diff_pressure ``-Infinity`` (as Python's json writes them); returns how many it changed."""

    def loosen(topic: str, data: bytes) -> bytes:
        if not topic.endswith("/HIGHRES_IMU"):
            return data
        data = re.sub(rb'"temperature":[^,}]+', b'"temperature":NaN', data)
        return re.sub(rb'"diff_pressure":[^,}]+', b'"diff_pressure":-Infinity', data)

    return rewrite_mcap(src, dst, loosen)


def test_the_count_finds_every_kind_of_non_strict_text(tmp_path):
    path = tmp_path / "loose.mcap"
    with path.open("wb") as f:
        writer = Writer(f)
        writer.start()
        schema = writer.register_schema("s", "jsonschema", b'{"type":"object","maximum":NaN}')
        channel = writer.register_channel("/a", "json", schema)
        for i, data in enumerate(
            (b'{"v":NaN}', b'{"v":1.5}', b'{"v":[-Infinity]}', b'{"s":"NaN"}')
        ):
            writer.add_message(channel, i, data, i)
        writer.add_metadata("twin", {"summary": '{"x":Infinity}', "model": "NaN", "ok": "{}"})
        writer.finish()
    assert non_strict_json(path) == {"/a": 2, "schema:s": 1, "metadata:twin": 1}
    with pytest.raises(ValueError):
        strict_loads(b'{"v":NaN}')
    assert strict_loads(b'{"s":"NaN"}') == {"s": "NaN"}


def test_a_log_with_nan_and_infinity_tokens_replays_to_strict_json(tmp_path):
    write_mcap(fly(default_mission(seed=2, duration_s=5.0), seed=2), tmp_path / "sim.mcap")
    assert _with_tokens(tmp_path / "sim.mcap", tmp_path / "in.mcap") > 100
    assert non_strict_json(tmp_path / "in.mcap")["/mavlink/1/1/HIGHRES_IMU"] > 100
    out = tmp_path / "out.mcap"
    code, err = _replay(tmp_path / "in.mcap", out)
    assert code == 0, err
    assert non_strict_json(out) == {}
    with out.open("rb") as f:
        imu = [
            json.loads(m.data)
            for _, c, m in make_reader(f).iter_messages(topics=["/mavlink/1/1/HIGHRES_IMU"])
        ]
    assert len(imu) > 100  # passed through, the tokens as null
    assert all(m["temperature"] is None and m["diff_pressure"] is None for m in imu)


@pytest.mark.skipif(not SMALL_LOG.is_file(), reason=f"{SMALL_LOG} is not here")
def test_a_small_real_log_replays_to_strict_json(tmp_path):
    _replay_or_skip(SMALL_LOG, tmp_path / "out.mcap")
    assert non_strict_json(tmp_path / "out.mcap") == {}


@pytest.mark.slow
@pytest.mark.skipif(not REAL_LOGS, reason=f"no logs in {DATA}; see ../shared/data/README.md")
@pytest.mark.parametrize("log", REAL_LOGS, ids=[p.name for p in REAL_LOGS])
def test_every_real_log_replays_to_strict_json(tmp_path, log):
    _replay_or_skip(log, tmp_path / "out.mcap")
    assert non_strict_json(tmp_path / "out.mcap") == {}
