"""The streaming twin's configuration: one file, three sections, documented defaults.

A TOML (or JSON) file with optional sections ``[estimator]``, ``[forecaster]`` and
``[pipeline]``; every key is optional and defaults as documented on ``EstimatorConfig``,
``ForecasterConfig`` and ``PipelineConfig``. ``twin replay --config FILE`` reads it;
``twin replay --print-config`` prints the defaults in this format.
"""

from __future__ import annotations

import json
import os
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from twin.errors import ConfigError, DataError
from twin.stream.estimator import EstimatorConfig
from twin.stream.forecaster import ForecasterConfig
from twin.stream.pipeline import PipelineConfig

SECTIONS = ("estimator", "forecaster", "pipeline")


@dataclass(frozen=True)
class TwinConfig:
    """Estimator, forecaster and pipeline settings."""

    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    forecaster: ForecasterConfig = field(default_factory=ForecasterConfig)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)

    @classmethod
    def from_mapping(cls, data: dict[str, Any]) -> TwinConfig:
        """From ``{"estimator": {...}, "forecaster": {...}, "pipeline": {...}}``."""
        if not isinstance(data, dict):
            raise ConfigError("a twin configuration is a table of sections")
        unknown = sorted(set(data) - set(SECTIONS))
        if unknown:
            raise ConfigError(
                f"unknown configuration section(s) {', '.join(unknown)}; "
                f"valid: {', '.join(SECTIONS)}"
            )
        for name in SECTIONS:
            if not isinstance(data.get(name, {}), dict):
                raise ConfigError(f"configuration section [{name}] must be a table")
        pipeline = data.get("pipeline", {})
        valid = set(PipelineConfig.__dataclass_fields__)
        bad = sorted(set(pipeline) - valid)
        if bad:
            raise ConfigError(
                f"unknown [pipeline] key(s) {', '.join(bad)}; valid: {', '.join(sorted(valid))}"
            )
        try:
            pipe = PipelineConfig(**pipeline)
        except TypeError as exc:
            raise ConfigError(f"[pipeline]: {exc}") from None
        return cls(
            EstimatorConfig.from_mapping(data.get("estimator", {})),
            ForecasterConfig.from_mapping(data.get("forecaster", {})),
            pipe,
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready sections (what the output's metadata records)."""
        return {
            "estimator": self.estimator.to_dict(),
            "forecaster": self.forecaster.to_dict(),
            "pipeline": asdict(self.pipeline),
        }


def load_config(path: str | os.PathLike[str] | None) -> TwinConfig:
    """The configuration in ``path`` (.toml or .json), or the defaults when None."""
    if path is None:
        return TwinConfig()
    path = Path(path)
    if not path.is_file():
        raise DataError(f"configuration file {path} does not exist (or is not a file)")
    try:
        text = path.read_text(encoding="utf-8")
        data = json.loads(text) if path.suffix.lower() == ".json" else tomllib.loads(text)
    except (UnicodeDecodeError, json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise DataError(f"cannot parse configuration file {path}: {exc}") from None
    try:
        return TwinConfig.from_mapping(data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def to_toml(config: TwinConfig) -> str:
    """The configuration as TOML text (flat sections of numbers, strings, booleans, lists)."""
    lines: list[str] = []
    for section, values in config.to_dict().items():
        lines.append(f"[{section}]")
        for key, value in values.items():
            lines.append(f"{key} = {_toml_value(value)}")
        lines.append("")
    return "\n".join(lines)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(v)}" for k, v in value.items()) + " }"
    raise ConfigError(f"cannot write {value!r} as TOML")
