"""Shared checks of a wire log against the official Foxglove schemas and Foxglove's own MCAP reader."""
from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import jsonschema
from mcap.reader import make_reader

from protocol import foxglove
from protocol.mavlink_json import FrameDecoder

READER_DIR = Path(__file__).resolve().parent / "foxglove_reader"
OFFICIAL = {foxglove.GRID_SCHEMA_NAME: foxglove.GRID_SCHEMA_BYTES,
            foxglove.SCENE_UPDATE_SCHEMA_NAME: foxglove.SCENE_UPDATE_SCHEMA_BYTES}


def validate_log(path: Path) -> dict[str, int]:
    """Every JSON message validates against its channel's schema, the Foxglove ones being the official
    schemas byte for byte; every raw frame that decodes has its JSON twin. Returns messages per schema."""
    validators: dict[int, jsonschema.protocols.Validator] = {}
    counts: dict[str, int] = {}
    raw_decodable = 0
    twins = 0
    decoder = FrameDecoder()
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.message_encoding == "mavlink2":
                assert schema is None
                raw_decodable += decoder.decode(message.data) is not None
                continue
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema", channel.topic
            if schema.name in OFFICIAL:
                assert schema.data == OFFICIAL[schema.name], f"{schema.name} is not the official schema"
            if schema.id not in validators:
                doc = json.loads(schema.data)
                cls = jsonschema.validators.validator_for(doc)
                cls.check_schema(doc)
                validators[schema.id] = cls(doc)
            validators[schema.id].validate(json.loads(message.data))
            counts[schema.name] = counts.get(schema.name, 0) + 1
            twins += schema.name.startswith("mavlink.")
    assert twins == raw_decodable > 0
    return counts


def foxglove_reader(path: Path) -> dict:
    """``tests/foxglove_reader/check.js`` on ``path`` (Foxglove's @mcap/core reader)."""
    node = shutil.which("node")
    assert node, "node (Node.js) is needed for Foxglove's TypeScript MCAP reader"
    assert (READER_DIR / "node_modules" / "@mcap" / "core").is_dir(), \
        "run `make install` (npm ci --prefix tests/foxglove_reader)"
    out = subprocess.run([node, str(READER_DIR / "check.js"), str(path)], capture_output=True, text=True,
                         check=True, timeout=120)
    return json.loads(out.stdout)


def assert_reader_has_no_problems(path: Path) -> dict:
    """Foxglove's reader loads ``path``; no problem on any decoded (JSON) channel, and the raw frame
    channels report only that Foxglove cannot decode ``mavlink2`` (their JSON twins carry the fields)."""
    report = foxglove_reader(path)
    for c in report["channels"]:
        if c["encoding"] == "mavlink2":
            assert c["problems"] == ["Unsupported encoding mavlink2"], c
        else:
            assert c["problems"] == [], c
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert report["messages"] == summary.statistics.message_count
    return report
