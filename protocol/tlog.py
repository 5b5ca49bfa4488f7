"""Export of wire-log frames to a telemetry log (``.tlog``, MAVProxy / QGroundControl).

A tlog is a plain concatenation of records: an 8-byte big-endian timestamp in
microseconds, then one raw MAVLink frame. pymavlink reads the low two bits of
the timestamp as a link number, so they are cleared here (link 0): times are
rounded down to a multiple of 4 µs. ``pymavlink.mavutil.mavlink_connection``
reads the result directly.
"""
from __future__ import annotations

import os
import struct
from collections.abc import Iterable

from protocol.errors import UserError
from protocol.wirelog import MAVLINK2_ENCODING

_LINK_MASK = ~0x3


def tlog_timestamp_us(log_time_ns: int) -> int:
    """The tlog timestamp of a log time: µs, link bits (low 2) zero."""
    if log_time_ns < 0:
        raise ValueError(f"log time must be >= 0 ns, got {log_time_ns}")
    return (int(log_time_ns) // 1000) & _LINK_MASK


def export_tlog(records: Iterable, out_path: str | os.PathLike) -> int:
    """Write the ``mavlink2`` records (``(topic, encoding, log_time_ns, step, data)``) as a tlog.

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
            out.write(struct.pack(">Q", tlog_timestamp_us(log_time_ns)))
            out.write(data)
    return len(frames)
