"""Foxglove's official JSON schemas (npm ``@foxglove/schemas``, pinned), fetched once.

``official_schemas()`` reads them from ``build/foxglove-schemas/<version>/`` and fetches them
there first if needed: ``npm pack`` of the pinned version, its sha512 checked against the one
npm publishes, and the schemas read out of the package's ``dist/jsonschema/index.js`` (JSON
object literals, ``exports.<Name> = {...};``; nothing of the package is run). Without npm or the
network the caller gets ``UnavailableError`` with the reason (the tests skip on it).

foxglove-sdk on PyPI was considered and does not do: its wheel ships no JSON schemas (its typed
channels are protobuf, built into the extension module).

``python tests/adapters/_foxglove_official.py`` fetches them (``make test`` runs it first).
"""

from __future__ import annotations

import base64
import hashlib
import json
import re
import shutil
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path
from typing import Any

PACKAGE = "@foxglove/schemas"
VERSION = "2.1.0"
#: ``npm view @foxglove/schemas@2.1.0 dist.integrity``
INTEGRITY = "sha512-Av19oG2AdRG5k/36iR/44bRrQB8fI7B5kad1gamXg9morMzklYlhl9+s578eXCR/V8RIeUo+zoUIf1UUt6gyZQ=="  # noqa: E501
ROOT = Path(__file__).resolve().parents[2]
CACHE = ROOT / "build" / "foxglove-schemas" / VERSION
_SCHEMAS_JS = "package/dist/jsonschema/index.js"
_EXPORT = re.compile(r"^exports\.(\w+) = ", re.MULTILINE)


class UnavailableError(RuntimeError):
    """The official schemas are not cached and could not be fetched (the message says why)."""


def parse_schemas_js(text: str) -> dict[str, dict[str, Any]]:
    """``{title: schema}`` of every ``exports.<Name> = {...};`` in the package's schema module."""
    parts = _EXPORT.split(text)
    schemas: dict[str, dict[str, Any]] = {}
    for body in parts[2::2]:
        body = body.strip()
        if body.startswith("{"):
            schema = json.loads(body.removesuffix(";"))
            schemas[schema["title"]] = schema
    if "foxglove.PoseInFrame" not in schemas:
        raise UnavailableError(f"{PACKAGE}@{VERSION}: no schemas found in {_SCHEMAS_JS}")
    return schemas


def _integrity(data: bytes) -> str:
    return "sha512-" + base64.b64encode(hashlib.sha512(data).digest()).decode()


def fetch(dest: Path = CACHE) -> None:
    """``npm pack`` the pinned package, check it, and write one ``<title>.json`` per schema into
    ``dest``."""
    npm = shutil.which("npm")
    if npm is None:
        raise UnavailableError(
            "npm is not installed (needed once to fetch Foxglove's JSON schemas)"
        )
    with tempfile.TemporaryDirectory() as tmp:
        try:
            subprocess.run(
                [npm, "pack", f"{PACKAGE}@{VERSION}", "--pack-destination", tmp],
                check=True,
                capture_output=True,
                timeout=180,
            )
        except (subprocess.CalledProcessError, subprocess.TimeoutExpired) as exc:
            err = (getattr(exc, "stderr", b"") or b"").decode(errors="replace").splitlines()
            said = [line for line in err if line.startswith("npm error code")] or [str(exc)]
            raise UnavailableError(f"npm could not fetch {PACKAGE}@{VERSION}: {said[0]}") from None
        (tarball,) = Path(tmp).glob("*.tgz")
        data = tarball.read_bytes()
        if _integrity(data) != INTEGRITY:
            raise UnavailableError(f"{tarball.name}: sha512 differs from the published integrity")
        with tarfile.open(tarball) as tar:
            member = tar.extractfile(_SCHEMAS_JS)
            if member is None:
                raise UnavailableError(f"{tarball.name} has no {_SCHEMAS_JS}")
            schemas = parse_schemas_js(member.read().decode())
    staging = dest.with_name(dest.name + ".partial")
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    for title, schema in schemas.items():
        (staging / f"{title}.json").write_text(json.dumps(schema, indent=1))
    shutil.rmtree(dest, ignore_errors=True)
    staging.rename(dest)


def official_schemas(cache: Path = CACHE) -> dict[str, dict[str, Any]]:
    """``{title: schema}`` of Foxglove's JSON schemas, from the cache (fetched on first use)."""
    if not (cache / "foxglove.PoseInFrame.json").is_file():
        fetch(cache)
    return {p.stem: json.loads(p.read_text()) for p in sorted(cache.glob("*.json"))}


if __name__ == "__main__":
    try:
        found = official_schemas()
    except UnavailableError as exc:
        print(f"foxglove schemas: not fetched: {exc}", file=sys.stderr)
        raise SystemExit(1) from None
    print(f"foxglove schemas: {len(found)} from {PACKAGE}@{VERSION} in {CACHE}")
