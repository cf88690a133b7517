"""Shared helpers of the command-line tests."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from twin.cli import main


def run_twin(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """Exit code, stdout and stderr of ``twin ARGV`` (argparse errors raise SystemExit)."""
    try:
        code = main(argv)
    except SystemExit as exc:
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return code, out, err


def assert_model_replays(
    log: Path, model: Path, model_id: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``twin replay LOG --model MODEL`` runs, and its summary names ``model_id`` and holds
    forecasts."""
    js = tmp_path / "s.json"
    code, _, err = run_twin(
        ["replay", str(log), "-o", str(tmp_path / "r.mcap"), "--model", str(model),
         "--summary-json", str(js), "--quiet"],
        capsys,
    )  # fmt: skip
    assert code == 0, err
    summary = json.loads(js.read_text())
    assert summary["model_id"] == model_id and summary["forecasts"] > 100


def rewrite_mcap(
    src: Path,
    dst: Path,
    *,
    chunk_size: int = 1 << 20,
    edit: Callable[[str, bytes], bytes] | None = None,
) -> None:
    """Copies an MCAP's messages to ``dst`` with mcap's own writer (``chunk_size``), passing each
    message's data through ``edit(topic, data)``."""
    with src.open("rb") as f, dst.open("wb") as out:
        writer = Writer(out, chunk_size=chunk_size)
        writer.start()
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        for schema, channel, message in make_reader(f).iter_messages():
            if schema is not None and schema.id not in schema_ids:
                schema_ids[schema.id] = writer.register_schema(
                    schema.name, schema.encoding, schema.data
                )
            if channel.id not in channel_ids:
                channel_ids[channel.id] = writer.register_channel(
                    channel.topic, channel.message_encoding, schema_ids.get(channel.schema_id, 0)
                )
            data = message.data if edit is None else edit(channel.topic, message.data)
            writer.add_message(
                channel_ids[channel.id],
                message.log_time,
                data,
                message.publish_time,
                message.sequence,
            )
        writer.finish()
