"""Reading wire logs back, including files whose writer was killed, and recovering them.

A finished file (summary and footer present) is read with the normal seeking
MCAP reader. A file whose writer died (SIGKILL, power loss) has no footer: it
is read front to back, record by record, in file order, keeping every chunk
that passes its CRC and parses, skipping (and listing in ``skipped``) every one
that does not, and finding the next whole chunk after garbage or a length that
runs past the end of the file. Since
:meth:`protocol.wirelog.WireLogWriter.end_step` flushes a chunk per step, that
loses at most the step in progress.

The step of each message is its MCAP ``sequence`` field (see
:mod:`protocol.wirelog`).
"""
from __future__ import annotations

import io
import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import NamedTuple

import zstandard
from mcap.exceptions import McapError
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk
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
    skipped: list[str] = field(default_factory=list)
    """What could not be read (one line each: a damaged chunk, a garbage stretch); empty when none."""

    def __iter__(self) -> Iterator[Record]:
        return iter(self.records)


@dataclass
class _Scan:
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    messages: list[Message]
    metadata: list[tuple[str, dict[str, str]]]
    complete: bool
    skipped: list[str] = field(default_factory=list)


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


MAX_CHUNK_BYTES = 1 << 30
"""A chunk decompresses to at most this many bytes, whatever its header claims (flysend writes one
chunk per step: kilobytes)."""
_OPCODES = {int(o) for o in Opcode}


def _chunk_records(body: bytes) -> list:
    """The schema, channel and message records of one chunk record's body; raises on any damage.

    Decompresses at most MAX_CHUNK_BYTES (a header claiming 2**40 bytes costs nothing) and checks
    the chunk's CRC (when it has one) before parsing anything inside it."""
    chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
    if chunk.compression == "zstd":
        limit = min(chunk.uncompressed_size, MAX_CHUNK_BYTES)
        dobj = zstandard.ZstdDecompressor().decompressobj()
        data = dobj.decompress(chunk.data)
        if len(data) > limit:
            raise ValueError(f"chunk decompresses to more than {limit} bytes")
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise ValueError(f"chunk compression {chunk.compression!r} is not supported")
    if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        raise ValueError("chunk CRC mismatch")
    if len(data) != chunk.uncompressed_size:
        if chunk.uncompressed_crc == 0:
            raise ValueError("chunk size differs from its header and there is no CRC to vouch for it")
        # The CRC vouches for the bytes: only the size field is wrong; keep what is there.
    return breakup_chunk(Chunk(compression="", data=data, message_end_time=chunk.message_end_time,
                               message_start_time=chunk.message_start_time, uncompressed_crc=0,
                               uncompressed_size=len(data)))


def _whole_metadata(body: bytes) -> bool:
    """Whether ``body`` is exactly one Metadata record's content (every byte accounted for)."""
    stream = ReadDataStream(io.BytesIO(body))
    Metadata.read(stream)
    return stream.count == len(body)


def _resync(data: bytes, start: int) -> int | None:
    """Offset of the next chunk (CRC and all) or metadata record at or after ``start`` that reads back whole."""
    best = None
    for op, check, least in ((0x06, _chunk_records, 36), (0x0C, _whole_metadata, 8)):
        i = data.find(bytes((op,)), start)
        while i >= 0 and (best is None or i < best):
            if i + 9 <= len(data):
                length = int.from_bytes(data[i + 1:i + 9], "little")
                if least <= length <= len(data) - i - 9:
                    try:
                        if check(data[i + 9:i + 9 + length]) is not False:
                            best = i
                            break
                    except Exception:  # not such a record after all: keep looking
                        pass
            i = data.find(bytes((op,)), i + 1)
    return best


def _scan_killed(path: str) -> _Scan:
    """Every record of a damaged or unfinished file that reads back whole, in file order.

    Walks the records itself: a chunk that fails its CRC or does not parse is skipped (and said
    so in ``skipped``) and the walk goes on after it; a record whose length runs past the end
    of the file (garbage, or a torn tail) is skipped by looking for the next whole chunk."""
    with open(path, "rb") as f:
        data = f.read()
    metadata: list[tuple[str, dict[str, str]]] = []
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    messages: list[Message] = []
    skipped: list[str] = []
    orphans = 0
    pos = len(MCAP_MAGIC)

    def take(records) -> None:
        nonlocal orphans
        for r in records:
            if isinstance(r, Schema):
                schemas.setdefault(r.id, r)
            elif isinstance(r, Channel):
                channels.setdefault(r.id, r)
            elif isinstance(r, Message):
                if r.channel_id in channels:
                    messages.append(r)
                else:
                    orphans += 1

    while pos + 9 <= len(data):
        op = data[pos]
        length = int.from_bytes(data[pos + 1:pos + 9], "little")
        end = pos + 9 + length
        if op not in _OPCODES or end > len(data):
            nxt = _resync(data, pos + 1)
            what = "unknown record" if op not in _OPCODES else f"record claiming {length} bytes"
            gone = (len(data) if nxt is None else nxt) - pos
            if nxt is not None or gone > 0:
                skipped.append(f"{what} at byte {pos} ({gone} bytes skipped)")
            if nxt is None:
                break
            pos = nxt
            continue
        body = data[pos + 9:end]
        try:
            if op == Opcode.CHUNK:
                take(_chunk_records(body))
            elif op in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE):
                stream = ReadDataStream(io.BytesIO(body))
                rec = (Schema.read(stream) if op == Opcode.SCHEMA else Channel.read(stream) if op == Opcode.CHANNEL
                       else Message.read(stream, length))
                take([rec])
            elif op == Opcode.METADATA:
                m = Metadata.read(ReadDataStream(io.BytesIO(body)))
                metadata.append((m.name, dict(m.metadata)))
            elif op == Opcode.FOOTER:
                break
        except Exception as exc:  # a damaged record: skip it, keep going
            kind = Opcode(op).name.lower()
            skipped.append(f"{kind} at byte {pos} ({type(exc).__name__}: {' '.join(str(exc).split())[:80]})")
        pos = end
    if orphans:
        skipped.append(f"{orphans} messages of channels whose declaration was lost")
    scan = _Scan(schemas, channels, messages, metadata, complete=False)
    scan.skipped = skipped
    return scan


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
        skipped=list(scan.skipped),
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
    if not scan.complete and not (scan.messages or scan.metadata or scan.channels):
        raise UserError(f"recover: {path}: no readable record after the MCAP magic"
                        + (f" ({scan.skipped[0]})" if scan.skipped else ""))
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
