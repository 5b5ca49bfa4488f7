"""Reading wire logs back, including files whose writer was killed, and recovering them.

A finished file (summary and footer present) is read with the normal seeking
MCAP reader. A file whose writer died (SIGKILL, power loss) has no footer: it
is read front to back with ``mcap.reader.NonSeekingReader(f)`` in file order
(``log_time_order=False``; sorting would need the whole, intact file), keeping
every complete chunk and stopping at the first torn record. Since
:meth:`protocol.wirelog.WireLogWriter.end_step` flushes a chunk per step, that
loses at most the step in progress.

The step of each message is its MCAP ``sequence`` field (see
:mod:`protocol.wirelog`).
"""
from __future__ import annotations

import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import NamedTuple

import zstandard
from mcap.exceptions import InvalidMagic, McapError
from mcap.reader import NonSeekingReader, SeekingReader
from mcap.records import Channel, Message, Schema
from mcap.writer import CompressionType, Writer

from protocol.errors import UserError
from protocol.wirelog import METADATA_NAME, PROFILE

MCAP_MAGIC = b"\x89MCAP0\r\n"

# What a torn tail raises inside the mcap reader: a record cut short
# (EndOfFile, struct.error), a length read from garbage (McapError), a chunk
# whose compressed bytes were cut (ZstdError, RuntimeError from lz4), a bad
# CRC (ValueError).
_TORN = (McapError, struct.error, ValueError, EOFError, zstandard.ZstdError, RuntimeError)


class Record(NamedTuple):
    """One logged message."""

    topic: str
    encoding: str
    log_time_ns: int
    step: int
    data: bytes


@dataclass(frozen=True)
class ChannelInfo:
    """A channel of the log with its schema (``schema_name == ""`` for none)."""

    topic: str
    encoding: str
    schema_name: str = ""
    schema_encoding: str = ""
    schema_data: bytes = b""
    metadata: dict[str, str] = field(default_factory=dict)


@dataclass
class LogContents:
    """Everything read from a wire log.

    ``metadata`` is the ``flysend`` metadata record (empty if the file has
    none); ``metadata_records`` all metadata records in file order;
    ``channels`` maps topic to channel; ``records`` is in file order;
    ``complete`` is False for a file whose writer never finished it.
    """

    path: str
    metadata: dict[str, str]
    metadata_records: list[tuple[str, dict[str, str]]]
    channels: dict[str, ChannelInfo]
    records: list[Record]
    complete: bool

    def __iter__(self) -> Iterator[Record]:
        return iter(self.records)


@dataclass
class _Scan:
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    messages: list[Message]
    metadata: list[tuple[str, dict[str, str]]]
    complete: bool


def _check_file(path: str) -> None:
    if not os.path.exists(path):
        raise UserError(f"wire log {path}: no such file")
    if not os.path.isfile(path):
        raise UserError(f"wire log {path}: not a file")
    if os.path.getsize(path) == 0:
        raise UserError(f"wire log {path}: file is empty")
    with open(path, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
    if head != MCAP_MAGIC:
        raise UserError(f"wire log {path}: not an MCAP file (bad magic)")


def _scan_finished(path: str) -> _Scan | None:
    """Read a finished file with the seeking reader; None if it is not finished."""
    with open(path, "rb") as f:
        f.seek(-len(MCAP_MAGIC), os.SEEK_END)
        if f.read() != MCAP_MAGIC or os.path.getsize(path) < 2 * len(MCAP_MAGIC):
            return None
        f.seek(0)
        try:
            reader = SeekingReader(f)
            summary = reader.get_summary()
            metadata = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
            schemas: dict[int, Schema] = dict(summary.schemas) if summary else {}
            channels: dict[int, Channel] = dict(summary.channels) if summary else {}
            messages = []
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                channels.setdefault(channel.id, channel)
                if schema is not None:
                    schemas.setdefault(schema.id, schema)
                messages.append(message)
        except _TORN:
            return None
    return _Scan(schemas, channels, messages, metadata, complete=True)


def _scan_killed(path: str) -> _Scan:
    """Read every complete record of a file whose writer did not finish it."""
    metadata: list[tuple[str, dict[str, str]]] = []
    with open(path, "rb") as f:
        try:
            for m in NonSeekingReader(f).iter_metadata():
                metadata.append((m.name, dict(m.metadata)))
        except _TORN:
            pass
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    messages: list[Message] = []
    with open(path, "rb") as f:
        try:
            for schema, channel, message in NonSeekingReader(f).iter_messages(log_time_order=False):
                channels.setdefault(channel.id, channel)
                if schema is not None:
                    schemas.setdefault(schema.id, schema)
                messages.append(message)
        except InvalidMagic as exc:
            raise UserError(f"wire log {path}: not an MCAP file ({exc})") from None
        except _TORN:
            pass
    return _Scan(schemas, channels, messages, metadata, complete=False)


def _scan(path: str | os.PathLike) -> _Scan:
    path = os.fspath(path)
    _check_file(path)
    return _scan_finished(path) or _scan_killed(path)


def read_log(path: str | os.PathLike) -> LogContents:
    """Read a wire log, finished or killed; bad input raises :class:`UserError` naming the file."""
    path = os.fspath(path)
    scan = _scan(path)
    channels_by_id: dict[int, ChannelInfo] = {}
    for cid, ch in scan.channels.items():
        schema = scan.schemas.get(ch.schema_id) if ch.schema_id else None
        channels_by_id[cid] = ChannelInfo(
            topic=ch.topic,
            encoding=ch.message_encoding,
            schema_name=schema.name if schema else "",
            schema_encoding=schema.encoding if schema else "",
            schema_data=bytes(schema.data) if schema else b"",
            metadata=dict(ch.metadata),
        )
    records = [
        Record(
            topic=channels_by_id[m.channel_id].topic,
            encoding=channels_by_id[m.channel_id].encoding,
            log_time_ns=m.log_time,
            step=m.sequence,
            data=bytes(m.data),
        )
        for m in scan.messages
    ]
    flysend = next((dict(md) for name, md in scan.metadata if name == METADATA_NAME), {})
    return LogContents(
        path=path,
        metadata=flysend,
        metadata_records=scan.metadata,
        channels={c.topic: c for c in channels_by_id.values()},
        records=records,
        complete=scan.complete,
    )


def recover(path: str | os.PathLike, out_path: str | os.PathLike) -> int:
    """Rewrite ``path`` (typically a killed log) into a finished MCAP at ``out_path``.

    Keeps the schemas, channels, metadata records and every readable message
    (with its log time, publish time and step); returns the number of messages.
    """
    path, out_path = os.fspath(path), os.fspath(out_path)
    if os.path.exists(out_path) and os.path.samefile(path, out_path):
        raise UserError(f"recover: output {out_path} is the input file")
    scan = _scan(path)
    try:
        out = open(out_path, "wb")
    except OSError as exc:
        raise UserError(f"recover: cannot write {out_path}: {exc.strerror}") from None
    with out:
        writer = Writer(out, compression=CompressionType.ZSTD)
        writer.start(profile=PROFILE, library="flysend-wirelog-recover")
        for name, md in scan.metadata:
            writer.add_metadata(name, md)
        schema_ids = {
            old: writer.register_schema(name=s.name, encoding=s.encoding, data=bytes(s.data))
            for old, s in sorted(scan.schemas.items())
        }
        channel_ids = {
            old: writer.register_channel(
                topic=c.topic,
                message_encoding=c.message_encoding,
                schema_id=schema_ids.get(c.schema_id, 0),
                metadata=dict(c.metadata),
            )
            for old, c in sorted(scan.channels.items())
        }
        for m in scan.messages:
            writer.add_message(
                channel_id=channel_ids[m.channel_id], log_time=m.log_time, data=bytes(m.data),
                publish_time=m.publish_time, sequence=m.sequence,
            )
        writer.finish()
    return len(scan.messages)
