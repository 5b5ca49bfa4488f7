"""The wire log: every MAVLink 2 frame of a run, written to an MCAP file.

File layout (read back by :mod:`protocol.wirelog_read`, opened as-is in Foxglove):

* A metadata record named ``flysend`` written and flushed right after the
  header, so a file whose writer was killed still carries it: ``b0_bits``,
  ``budget_bits`` (``"none"`` when unbudgeted), ``period_steps``, ``map``,
  ``framework``, ``run_id``, ``version`` and whatever else the caller passes,
  all stringified (MCAP metadata is string to string).
* One channel per bus key expression / link name, registered the first time
  it is used, with message encoding ``mavlink2`` and no schema (schema id 0);
  each message's data is one raw frame, byte for byte.
* Beside it, every frame that decodes (the flysend dialect with common.xml) also
  as JSON on ``<key>/<MESSAGE_NAME>``, schema ``mavlink.<MESSAGE_NAME>`` generated
  from the dialect XML (:mod:`protocol.mavlink_json`), same log time and step, so
  Foxglove's panels show the fields.
* JSON channels with Foxglove well-known schemas (``foxglove.Grid`` for agent
  maps, ``foxglove.SceneUpdate`` for positions and paths, see
  :mod:`protocol.foxglove`) and ``flysend/rejections`` (schema
  ``flysend.Rejection``) for frames a receiver dropped and why.

Time and step: ``log_time`` and ``publish_time`` are the simulation clock in
ns, given by the caller (nothing here reads a clock). The simulation step of
every message is its MCAP ``sequence`` field (uint32), on every channel.

Chunks are zstd-compressed (Foxglove reads zstd and lz4 chunks; zstd
compresses these small frames better). :meth:`WireLogWriter.end_step` closes
the open chunk and flushes the file, so a killed process loses at most the
messages logged since the last ``end_step``.
"""
from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence

import numpy as np
from mcap.writer import CompressionType, Writer

from protocol import foxglove
from protocol.errors import UserError

MAVLINK2_ENCODING = "mavlink2"
JSON_ENCODING = "json"
JSONSCHEMA_ENCODING = "jsonschema"
METADATA_NAME = "flysend"
REJECTIONS_TOPIC = "flysend/rejections"
REJECTION_SCHEMA_NAME = "flysend.Rejection"
PROFILE = ""  # no MCAP profile fits raw MAVLink; "" is the spec's "none"

MAX_STEP = 2**32 - 1

REJECTION_SCHEMA: dict = {
    "title": REJECTION_SCHEMA_NAME,
    "description": "A frame a receiver dropped, and why",
    "type": "object",
    "properties": {
        "key": {"type": "string", "description": "Key expression or link the frame arrived on"},
        "reason": {"type": "string", "description": "Why it was dropped (decoder rejection reason)"},
        "step": {"type": "integer", "minimum": 0},
        "frame_len": {"type": "integer", "minimum": 0},
        "frame_hex": {"type": "string", "description": "The frame bytes, hex"},
    },
}

REQUIRED_METADATA = ("b0_bits", "budget_bits", "period_steps", "map", "framework", "run_id", "version")


def stringify_metadata(metadata: Mapping[str, object]) -> dict[str, str]:
    """MCAP metadata values: strings; a ``None`` budget becomes ``"none"``."""
    out: dict[str, str] = {}
    for key, value in metadata.items():
        if value is None:
            out[str(key)] = "none"
        elif isinstance(value, float) and value.is_integer():
            out[str(key)] = str(int(value))
        else:
            out[str(key)] = str(value)
    return out


REPORT_SCHEMA_NAME = "flysend.Report"
REPORT_SCHEMA = {"type": "object", "description": "An agent's final report of a run (services.processes.agents)."}


class WireLogWriter:
    """Writes the wire log of one run (see the module docstring for the layout).

    Use as a context manager; :meth:`close` finishes the file (summary,
    indexes, footer) so the normal MCAP reader and Foxglove's seek work.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        metadata: Mapping[str, str | int | float | None],
        chunk_size: int = 1024 * 1024,
        decode_mavlink: bool = True,
        live=None,
    ) -> None:
        """``decode_mavlink``: also log each frame decoded as JSON (see the module docstring).
        ``live``: an optional sink that gets every channel and message as they are written
        (``channel(cid, topic, encoding, schema_name, schema_bytes)`` and
        ``message(cid, log_time_ns, data)``; e.g. a Foxglove WebSocket server)."""
        missing = [k for k in REQUIRED_METADATA if k not in metadata]
        if missing:
            raise ValueError(f"wire log metadata is missing {', '.join(missing)}")
        self.path = os.fspath(path)
        try:
            self._file = open(self.path, "wb")
        except OSError as exc:
            raise UserError(f"wire log {self.path}: cannot write: {exc.strerror}") from None
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library="flysend-wirelog")
        self.metadata = stringify_metadata(metadata)
        self._writer.add_metadata(METADATA_NAME, self.metadata)
        self._writer.flush()
        self._channels: dict[tuple[str, str], int] = {}
        self._schemas: dict[str, int] = {}
        self._closed = False
        self.messages = 0
        self._schema_data: dict[int, tuple[str, bytes]] = {}
        self.live = live
        self._decoder = None
        if decode_mavlink:
            from protocol.mavlink_json import FrameDecoder

            self._decoder = FrameDecoder()

    # ------------------------------------------------------------- channels
    def _schema_id(self, name: str, schema: dict | bytes) -> int:
        """The id of schema ``name``; ``schema`` a dict, or bytes embedded as they are (official schemas)."""
        sid = self._schemas.get(name)
        if sid is None:
            data = schema if isinstance(schema, bytes) else json.dumps(schema).encode()
            sid = self._writer.register_schema(name=name, encoding=JSONSCHEMA_ENCODING, data=data)
            self._schemas[name] = sid
            self._schema_data[sid] = (name, data)
        return sid

    def _channel(self, topic: str, encoding: str, schema_id: int = 0) -> int:
        cid = self._channels.get((topic, encoding))
        if cid is None:
            if any(t == topic for t, _ in self._channels):
                raise ValueError(f"wire log topic {topic!r} is already used with another encoding")
            cid = self._writer.register_channel(topic=topic, message_encoding=encoding, schema_id=schema_id)
            self._channels[(topic, encoding)] = cid
            if self.live is not None:
                name, data = self._schema_data.get(schema_id, ("", b""))
                self.live.channel(cid, topic, encoding, name, data)
        return cid

    def _add(self, cid: int, log_time_ns: int, step: int, data: bytes) -> None:
        if self._closed:
            raise ValueError(f"wire log {self.path} is closed")
        if not 0 <= step <= MAX_STEP:
            raise ValueError(f"step must be in 0..{MAX_STEP}, got {step}")
        if log_time_ns < 0:
            raise ValueError(f"log time must be >= 0 ns, got {log_time_ns}")
        self._writer.add_message(
            channel_id=cid, log_time=int(log_time_ns), data=data,
            publish_time=int(log_time_ns), sequence=int(step),
        )
        self.messages += 1
        if self.live is not None:
            self.live.message(cid, int(log_time_ns), data)

    def _add_json(self, topic: str, schema_name: str, schema: dict | bytes, obj: dict, log_time_ns: int, step: int) -> None:
        cid = self._channel(topic, JSON_ENCODING, self._schema_id(schema_name, schema))
        self._add(cid, log_time_ns, step, json.dumps(obj, separators=(",", ":")).encode())

    # ------------------------------------------------------------- logging
    def log_frame(self, key: str, frame: bytes, log_time_ns: int, step: int) -> None:
        """Log one raw MAVLink 2 frame seen on bus key / link ``key`` (and, when it decodes, its JSON)."""
        frame = bytes(frame)
        self._add(self._channel(key, MAVLINK2_ENCODING), log_time_ns, step, frame)
        if self._decoder is not None:
            decoded = self._decoder.decode(frame)
            if decoded is not None:
                from protocol.mavlink_json import message_schema, schema_name

                name, msgid, obj = decoded
                self._add_json(f"{key}/{name}", schema_name(name), message_schema(msgid), obj, log_time_ns, step)

    def log_report(self, key: str, report: dict, log_time_ns: int, step: int) -> None:
        """Log an agent's final report (validated JSON) on its report key."""
        self._add_json(key, REPORT_SCHEMA_NAME, REPORT_SCHEMA, report, log_time_ns, step)

    def log_rejection(self, key: str, reason: str, frame: bytes, log_time_ns: int, step: int) -> None:
        """Log a frame dropped by a receiver on ``key`` with its rejection ``reason``."""
        frame = bytes(frame)
        obj = {"key": key, "reason": reason, "step": int(step), "frame_len": len(frame), "frame_hex": frame.hex()}
        self._add_json(REJECTIONS_TOPIC, REJECTION_SCHEMA_NAME, REJECTION_SCHEMA, obj, log_time_ns, step)

    def log_grid(
        self,
        topic: str,
        occupancy: np.ndarray,
        *,
        log_time_ns: int,
        step: int,
        resolution: float = 1.0,
        origin: tuple[float, float] = (0.0, 0.0),
        frame_id: str = "map",
    ) -> None:
        """Log an agent's ``[y, x]`` occupancy map as a ``foxglove.Grid`` (unknown = 255)."""
        msg = foxglove.grid(occupancy, timestamp_ns=log_time_ns, resolution=resolution, origin=origin, frame_id=frame_id)
        self._add_json(topic, foxglove.GRID_SCHEMA_NAME, foxglove.GRID_SCHEMA_BYTES, msg, log_time_ns, step)

    def log_scene(
        self,
        topic: str,
        *,
        log_time_ns: int,
        step: int,
        positions: Mapping[str, tuple[int, int]] | None = None,
        paths: Mapping[str, Sequence[tuple[int, int]]] | None = None,
        colors: Mapping[str, foxglove.RGBA] | None = None,
        shape: str = "cube",
        resolution: float = 1.0,
        origin: tuple[float, float] = (0.0, 0.0),
        frame_id: str = "map",
    ) -> None:
        """Log agent positions (cubes or spheres) and paths (line strips) as a ``foxglove.SceneUpdate``.

        Cells are 0-indexed ``(x, y)``; see :func:`protocol.foxglove.scene_of`.
        """
        msg = foxglove.scene_of(
            timestamp_ns=log_time_ns, positions=positions, paths=paths,
            colors=colors, shape=shape, resolution=resolution, origin=origin, frame_id=frame_id,
        )
        self.log_scene_update(topic, msg, log_time_ns=log_time_ns, step=step)

    def log_scene_update(self, topic: str, update: dict, *, log_time_ns: int, step: int) -> None:
        """Log a ready-made ``foxglove.SceneUpdate`` dict (built with :mod:`protocol.foxglove`)."""
        self._add_json(topic, foxglove.SCENE_UPDATE_SCHEMA_NAME, foxglove.SCENE_UPDATE_SCHEMA_BYTES, update,
                       log_time_ns, step)

    def end_step(self, step: int) -> None:
        """Step ``step`` is over: close the open chunk and flush it to the file."""
        if not self._closed:
            self._writer.flush()

    # ------------------------------------------------------------- lifetime
    def close(self) -> None:
        """Finish the file (summary, indexes, footer) and close it. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._file.close()

    def __enter__(self) -> WireLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
