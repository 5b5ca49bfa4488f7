"""Export of wire-log frames to a telemetry log (``.tlog``, MAVProxy / QGroundControl).

A tlog is a plain concatenation of records: an 8-byte big-endian timestamp in
microseconds, then one raw MAVLink frame. pymavlink reads the low two bits of
the timestamp as a link number, so they are cleared here (link 0): times are
rounded down to a multiple of 4 µs. ``pymavlink.mavutil.mavlink_connection``
reads the result directly.

Tools (MAVExplorer, QGroundControl, mavlogdump) date a flight by these
timestamps, so each is the run's wall-clock start (``start_unix_ns``, the wire
log's ``start_unix_ns`` metadata) plus the frame's simulated log time.
"""
from __future__ import annotations

import os
import struct
from collections.abc import Iterable

from protocol.errors import UserError
from protocol.wirelog import MAVLINK2_ENCODING

_LINK_MASK = ~0x3


def tlog_timestamp_us(log_time_ns: int, start_unix_ns: int = 0) -> int:
    """The tlog timestamp of a log time: µs since the Unix epoch, link bits (low 2) zero."""
    if log_time_ns < 0 or start_unix_ns < 0:
        raise ValueError(f"log time and start must be >= 0 ns, got {log_time_ns}, {start_unix_ns}")
    return ((int(start_unix_ns) + int(log_time_ns)) // 1000) & _LINK_MASK


def export_tlog(records: Iterable, out_path: str | os.PathLike, start_unix_ns: int = 0) -> int:
    """Write the ``mavlink2`` records (``(topic, encoding, log_time_ns, step, data)``) as a tlog,
    dated from ``start_unix_ns`` (the run's wall-clock start).

    Records are written in log-time order (stable, so frames logged at the same
    time keep their order); other encodings are skipped. Returns the number
    of frames written.
    """
    frames = [
        (r[2], r[4]) for r in records if r[1] == MAVLINK2_ENCODING
    ]
    frames.sort(key=lambda tf: tf[0])
    out_path = os.fspath(out_path)
    try:
        out = open(out_path, "wb")
    except OSError as exc:
        raise UserError(f"export-tlog: cannot write {out_path}: {exc.strerror}") from None
    with out:
        for log_time_ns, data in frames:
            out.write(struct.pack(">Q", tlog_timestamp_us(log_time_ns, start_unix_ns)))
            out.write(data)
    return len(frames)
