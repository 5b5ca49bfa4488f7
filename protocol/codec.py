"""The frame codec: flysend message values <-> MAVLink 2 frames (bytes).

Modelled on pymavlink's own codec, but it never owns a transport: ``Codec``
turns values into frames, ``Decoder`` turns bytes (one frame or a datagram of
several) back into values. The same bytes travel over the in-process bus, over
Zenoh and into the logs. The dialect module (``protocol.dialect.flysend``) is
passed in explicitly; it is a MAVLink 2 build, so frames are always MAVLink 2.

Bad input never raises out of :meth:`Decoder.feed`: the frame is dropped, the
reason counted in ``Decoder.rejections`` and the decoder's state (partial
multi-part messages, signing timestamps) left as it was.
"""
from __future__ import annotations

import math
import numbers
import struct
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from types import ModuleType
from typing import Any, NamedTuple

import numpy as np

from .cells import CellCodec
from .messages import (
    CellsAck,
    MapCells,
    PathRequest,
    RunState,
    SensorPatch,
    StepDone,
    StepStatus,
    StepTick,
)
from .signing import MAX_FUTURE, NEW_STREAM_WINDOW, SigningConfig, signature

MAGIC_V2 = 0xFD
MAGIC_V1 = 0xFE
HEADER_LEN = 10
CRC_LEN = 2
SIGNATURE_LEN = 13
IFLAG_SIGNED = 0x01

MSG_ID_PATH_REQUEST = 54000
MSG_ID_MAP_CELLS = 54001
MSG_ID_SENSOR_PATCH = 54002
MSG_ID_STEP = 54003
MSG_ID_STEP_DONE = 54004
MSG_ID_CELLS_ACK = 54005

WAYPOINTS_PER_FRAME = 57
"""Length of FLYSEND_PATH_REQUEST's wp_x / wp_y arrays."""
NO_POSITION = 0xFFFF
"""FLYSEND_PATH_REQUEST pos_x / pos_y when the request carries no position."""
CELL_DATA_BYTES = 244
"""Length of FLYSEND_MAP_CELLS's data array."""
PATCH_VALUES_PER_FRAME = 242
"""Length of FLYSEND_SENSOR_PATCH's values array."""
MAX_PARTS = 255
MAX_PENDING = 1024
"""Partial multi-part messages kept at most (older ones are expired first)."""

# Wire order of FLYSEND_MAP_CELLS (mavgen sorts fields by size): step u32,
# seq u16, seeker, b0, count, part, part_count u8, data.
_MAP_CELLS_HEAD = struct.Struct("<IHBBBBB")

REJECTION_REASONS = (
    "truncated",       # fewer bytes than the header or the declared length
    "bad_magic",       # not a MAVLink frame start (bytes skipped up to the next 0xFD)
    "mavlink1",        # a MAVLink 1 frame: flysend speaks MAVLink 2 only
    "bad_flags",       # unknown incompat_flags bits
    "unknown_msgid",   # message id not in the dialect
    "bad_crc",
    "unsigned",        # signing on and the frame is unsigned
    "bad_signature",
    "replay",          # signature timestamp not newer than the stream's last, or stale
    "future_timestamp",  # signature timestamp more than MAX_FUTURE ahead of the receiver's now
    "bad_payload",     # pymavlink could not unpack the payload
    "bad_part",        # part >= part_count, part_count 0 or inconsistent with earlier parts
    "duplicate_part",
    "bad_count",       # more items in a frame than its array holds
    "bad_b0",          # MAP_CELLS b0 is not the decoder's cell codec's b0
    "cell_out_of_map",
    "too_many_waypoints",
    "bad_epsilon",     # NaN or outside [0, 1]
    "bad_occupancy",   # above phi_max
    "bad_patch",       # zero width or height
    "bad_enum",        # unknown FLYSEND_RUN_STATE / FLYSEND_STEP_STATUS value
    "pending_overflow",
    "incomplete",      # a multi-part set expired before all its parts arrived
)


class FrameInfo(NamedTuple):
    """What a MAVLink 2 frame's header says, without decoding the payload."""

    msgid: int
    sysid: int
    compid: int
    seq: int
    payload_len: int
    signed: bool
    total_len: int


def frame_info(frame: bytes | bytearray | memoryview) -> FrameInfo:
    """Header facts of the MAVLink 2 frame at the start of ``frame``.

    Reads only the 10 header bytes (ValueError if there are fewer, or the
    first byte is not 0xFD); ``total_len`` is ``12 + payload_len`` (+13 signed).
    """
    if len(frame) < HEADER_LEN:
        raise ValueError(f"frame_info: {len(frame)} bytes is shorter than a MAVLink 2 header")
    if frame[0] != MAGIC_V2:
        raise ValueError(f"frame_info: first byte 0x{frame[0]:02x} is not the MAVLink 2 marker 0xfd")
    plen, iflags = frame[1], frame[2]
    signed = bool(iflags & IFLAG_SIGNED)
    msgid = frame[7] | (frame[8] << 8) | (frame[9] << 16)
    total = HEADER_LEN + plen + CRC_LEN + (SIGNATURE_LEN if signed else 0)
    return FrameInfo(msgid, frame[5], frame[6], frame[4], plen, signed, total)


def map_cells_header(frame: bytes | bytearray | memoryview) -> tuple[int, int, int, int, int] | None:
    """``(seeker, step, seq, b0, count)`` of a FLYSEND_MAP_CELLS frame, else None.

    Cheap (no CRC check, no cell decode): meant for budget gates and log
    inspection of frames that are checked elsewhere.
    """
    if len(frame) < HEADER_LEN or frame[0] != MAGIC_V2:
        return None
    if (frame[7] | (frame[8] << 8) | (frame[9] << 16)) != MSG_ID_MAP_CELLS:
        return None
    plen = frame[1]
    head = bytes(frame[HEADER_LEN : HEADER_LEN + min(plen, _MAP_CELLS_HEAD.size)])
    if len(head) < min(plen, _MAP_CELLS_HEAD.size):
        return None
    # MAVLink 2 trims trailing zero bytes: restore them.
    head = head.ljust(_MAP_CELLS_HEAD.size, b"\0")
    step, seq, seeker, b0, count, _part, _parts = _MAP_CELLS_HEAD.unpack(head)
    return seeker, step, seq, b0, count


def _check_int(name: str, value: Any, low: int, high: int) -> int:
    if isinstance(value, np.integer):
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{name}={value!r} is not an integer")
    if not low <= value <= high:
        raise ValueError(f"{name}={value} is outside {low}..{high}")
    return value


def _check_dialect(dialect: ModuleType) -> None:
    version = getattr(dialect, "WIRE_PROTOCOL_VERSION", None)
    if version != "2.0":
        raise ValueError(f"dialect {getattr(dialect, '__name__', dialect)!r} is not a MAVLink 2.0 build (got {version!r})")
    if MSG_ID_MAP_CELLS not in getattr(dialect, "mavlink_map", {}):
        raise ValueError(f"dialect {dialect.__name__!r} has no FLYSEND messages")


class Codec:
    """Encodes flysend values (and standard pymavlink messages) as MAVLink 2 frames.

    One codec per sending agent: it owns the MAVLink sequence number (wraps at
    256) and, with ``signing``, the outgoing signing timestamp.
    """

    def __init__(
        self,
        dialect: ModuleType,
        system_id: int,
        component_id: int,
        *,
        cell_codec: CellCodec,
        signing: SigningConfig | None = None,
        phi_max: int = 100,
    ) -> None:
        _check_dialect(dialect)
        _check_int("system_id", system_id, 0, 255)
        _check_int("component_id", component_id, 0, 255)
        self.dialect = dialect
        self.cell_codec = cell_codec
        self.signing = signing
        self.phi_max = phi_max
        self._mav = dialect.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        if signing is not None:
            self._mav.signing.secret_key = bytes(signing.key)
            self._mav.signing.link_id = signing.link_id
            self._mav.signing.sign_outgoing = True
        self._cells_per_frame = min(255, cell_codec.cells_in(CELL_DATA_BYTES))
        if self._cells_per_frame < 1:
            raise ValueError(f"cell codec b0={cell_codec.b0} does not fit one cell in {CELL_DATA_BYTES} bytes")

    @property
    def system_id(self) -> int:
        return self._mav.srcSystem

    @property
    def component_id(self) -> int:
        return self._mav.srcComponent

    @property
    def seq(self) -> int:
        """The MAVLink sequence number the next frame will carry."""
        return self._mav.seq

    def encode_mavlink(self, msg: Any) -> bytes:
        """One MAVLink 2 frame for a pymavlink message object of this dialect."""
        mav = self._mav
        if self.signing is not None:
            mav.signing.timestamp = max(mav.signing.timestamp, int(self.signing.timestamp_fn()))
        frame = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        return frame

    def encode(self, msg: PathRequest | MapCells | SensorPatch | StepTick | StepDone | CellsAck) -> list[bytes]:
        """The frames for one value (several for a multi-part message).

        Raises ValueError (one line, naming the field) if the value cannot be
        sent; nothing is consumed (sequence numbers stay) in that case.
        """
        try:
            msgs = self.to_mavlink(msg)
        except (TypeError, IndexError) as exc:  # e.g. a goal that is not an (x, y) pair
            raise ValueError(f"cannot encode {type(msg).__name__}: {exc}") from None
        return [self.encode_mavlink(m) for m in msgs]

    def to_mavlink(self, msg: Any) -> list[Any]:
        """The pymavlink message objects for ``msg`` (validated, not yet packed)."""
        d = self.dialect
        if isinstance(msg, MapCells):
            return self._map_cells(msg)
        if isinstance(msg, PathRequest):
            return self._path_request(msg)
        if isinstance(msg, SensorPatch):
            return self._sensor_patch(msg)
        if isinstance(msg, StepTick):
            step = _check_int("StepTick.step", msg.step, 0, 0xFFFFFFFF)
            state = _check_int("StepTick.state", int(msg.state), 0, 255)
            if state not in RunState._value2member_map_:
                raise ValueError(f"StepTick.state={state} is not a RunState")
            return [d.MAVLink_flysend_step_message(step, state)]
        if isinstance(msg, StepDone):
            agent = _check_int("StepDone.agent", msg.agent, 0, 255)
            step = _check_int("StepDone.step", msg.step, 0, 0xFFFFFFFF)
            status = _check_int("StepDone.status", int(msg.status), 0, 255)
            if status not in StepStatus._value2member_map_:
                raise ValueError(f"StepDone.status={status} is not a StepStatus")
            return [d.MAVLink_flysend_step_done_message(agent, step, status)]
        if isinstance(msg, CellsAck):
            return [
                d.MAVLink_flysend_cells_ack_message(
                    _check_int("CellsAck.seeker", msg.seeker, 0, 255),
                    _check_int("CellsAck.seq", msg.seq, 0, 0xFFFF),
                    _check_int("CellsAck.bitmap", msg.bitmap, 0, 0xFFFFFFFF),
                )
            ]
        raise ValueError(f"cannot encode {type(msg).__name__}: not a flysend message value")

    def _map_cells(self, msg: MapCells) -> list[Any]:
        seeker = _check_int("MapCells.seeker", msg.seeker, 0, 255)
        step = _check_int("MapCells.step", msg.step, 0, 0xFFFFFFFF)
        seq = _check_int("MapCells.seq", msg.seq, 0, 0xFFFF)
        cc = self.cell_codec
        if msg.b0 != cc.b0:
            raise ValueError(f"MapCells.b0={msg.b0} does not match the codec's b0={cc.b0}")
        cells = list(msg.cells)
        for i, cell in enumerate(cells):
            try:
                too_big = cell[0] > self.phi_max
            except (TypeError, IndexError):
                raise ValueError(f"MapCells.cells[{i}]={cell!r} is not an (o, x, y) triple") from None
            if too_big:
                raise ValueError(f"MapCells.cells[{i}]: occupancy o={cell[0]} exceeds phi_max={self.phi_max}")
        per = self._cells_per_frame
        parts = max(1, math.ceil(len(cells) / per))
        if parts > MAX_PARTS:
            raise ValueError(f"MapCells.cells: {len(cells)} cells need {parts} frames, more than {MAX_PARTS}")
        out = []
        for part in range(parts):
            chunk = cells[part * per : (part + 1) * per]
            data = cc.pack(chunk)
            out.append(
                self.dialect.MAVLink_flysend_map_cells_message(
                    seeker, step, seq, cc.b0, len(chunk), part, parts, data.ljust(CELL_DATA_BYTES, b"\0")
                )
            )
        return out

    def _path_request(self, msg: PathRequest) -> list[Any]:
        seeker = _check_int("PathRequest.seeker", msg.seeker, 0, 255)
        step = _check_int("PathRequest.step", msg.step, 0, 0xFFFFFFFF)
        eps = msg.epsilon
        if isinstance(eps, bool) or not isinstance(eps, numbers.Real) or not (0.0 <= float(eps) <= 1.0):
            raise ValueError(f"PathRequest.epsilon={eps!r} must be a number in [0, 1]")
        gx = _check_int("PathRequest.goal x", msg.goal[0], 0, 0xFFFF)
        gy = _check_int("PathRequest.goal y", msg.goal[1], 0, 0xFFFF)
        wps = [
            (_check_int(f"PathRequest.waypoints[{i}] x", x, 0, 0xFFFF), _check_int(f"PathRequest.waypoints[{i}] y", y, 0, 0xFFFF))
            for i, (x, y) in enumerate(msg.waypoints)
        ]
        if msg.pos is None:
            px = py = NO_POSITION
        else:
            px = _check_int("PathRequest.pos x", msg.pos[0], 0, NO_POSITION - 1)
            py = _check_int("PathRequest.pos y", msg.pos[1], 0, NO_POSITION - 1)
        per = WAYPOINTS_PER_FRAME
        parts = max(1, math.ceil(len(wps) / per))
        if parts > MAX_PARTS:
            raise ValueError(f"PathRequest.waypoints: {len(wps)} way-points need {parts} frames, more than {MAX_PARTS}")
        out = []
        pad = [0] * per
        for part in range(parts):
            chunk = wps[part * per : (part + 1) * per]
            xs = [x for x, _ in chunk] + pad[len(chunk) :]
            ys = [y for _, y in chunk] + pad[len(chunk) :]
            out.append(
                self.dialect.MAVLink_flysend_path_request_message(
                    seeker, step, float(eps), gx, gy, part, parts, len(chunk), px, py, xs, ys
                )
            )
        return out

    def _sensor_patch(self, msg: SensorPatch) -> list[Any]:
        agent = _check_int("SensorPatch.agent", msg.agent, 0, 255)
        step = _check_int("SensorPatch.step", msg.step, 0, 0xFFFFFFFF)
        x0 = _check_int("SensorPatch.x0", msg.x0, 0, 0xFFFF)
        y0 = _check_int("SensorPatch.y0", msg.y0, 0, 0xFFFF)
        w = _check_int("SensorPatch.width", msg.width, 1, 255)
        h = _check_int("SensorPatch.height", msg.height, 1, 255)
        values = list(msg.values)
        if len(values) != w * h:
            raise ValueError(f"SensorPatch.values has {len(values)} entries, width*height = {w * h}")
        try:
            ok = max(bytes(values)) <= self.phi_max
        except (TypeError, ValueError):
            ok = False
        if not ok:  # find the offender for the message
            for i, v in enumerate(values):
                _check_int(f"SensorPatch.values[{i}]", v, 0, self.phi_max)
        per = PATCH_VALUES_PER_FRAME
        parts = math.ceil(w * h / per)
        if parts > MAX_PARTS:
            raise ValueError(f"SensorPatch: {w}x{h} values need {parts} frames, more than {MAX_PARTS}")
        out = []
        for part in range(parts):
            chunk = values[part * per : (part + 1) * per]
            out.append(
                self.dialect.MAVLink_flysend_sensor_patch_message(
                    agent, step, x0, y0, w, h, part, parts, chunk + [0] * (per - len(chunk))
                )
            )
        return out


class _Reject(Exception):
    """Internal: drop the current frame for ``reason``."""

    def __init__(self, reason: str) -> None:
        self.reason = reason


@dataclass
class _Pending:
    """A multi-part message being reassembled."""

    step: int
    header: tuple
    part_count: int
    parts: dict[int, Any]
    waypoints: int = 0


Decoded = Any
"""A value from protocol.messages, or a pymavlink message for standard ids."""


class Decoder:
    """Turns MAVLink 2 frames back into flysend values, validating everything.

    ``feed`` takes one frame or a datagram of back-to-back frames and returns
    the values completed by it (multi-part messages come out once their last
    part arrives) and standard pymavlink messages for non-flysend ids.

    Rejected input is counted in ``rejections`` (see ``REJECTION_REASONS``)
    and passed to ``on_reject(reason, frame_bytes)`` if given (``b""`` for an
    expired ``incomplete`` set).

    Each ``feed`` is one datagram: a frame cut at its end is dropped as
    ``truncated``, not buffered for the next call (the buses carry whole
    frames). Not thread-safe: feed it from one thread (e.g. the event loop
    that Zenoh callbacks hand samples to).

    ``map_size=(W, H)`` rejects cells, goals, way-points and patch windows
    outside the map, and more way-points in one request than the map has
    cells; ``max_waypoints`` caps them further. With ``signing``, unsigned,
    wrongly signed and replayed frames are rejected, and so are frames
    timestamped more than ``signing.MAX_FUTURE`` (60 s) ahead of the
    receiver's ``timestamp_fn()``; a frame's signing timestamp is recorded
    only once the whole frame is accepted.
    """

    def __init__(
        self,
        dialect: ModuleType,
        *,
        cell_codec: CellCodec,
        map_size: tuple[int, int] | None = None,
        max_waypoints: int | None = None,
        signing: SigningConfig | None = None,
        phi_max: int = 100,
        on_reject: Callable[[str, bytes], None] | None = None,
    ) -> None:
        _check_dialect(dialect)
        self.dialect = dialect
        self.cell_codec = cell_codec
        self.map_size = None if map_size is None else (int(map_size[0]), int(map_size[1]))
        limits = [n for n in (max_waypoints, None if map_size is None else self.map_size[0] * self.map_size[1]) if n is not None]
        self.waypoint_limit: int | None = min(limits) if limits else None
        self.signing = signing
        self.phi_max = phi_max
        self.on_reject = on_reject
        self.rejections: Counter[str] = Counter()
        self.accepted = 0
        """Frames accepted (a multi-part message counts each of its frames)."""
        self.accepted_bytes = 0
        """Bytes of accepted frames: with the rejected frames' bytes, all bytes fed."""
        self._mav = dialect.MAVLink(None)  # no secret key: signatures are checked here
        self._map = dialect.mavlink_map
        self._stream_ts: dict[tuple[int, int, int], int] = {}
        self._pending: dict[tuple, dict[tuple, _Pending]] = {}
        self._npending = 0

    # -- public -------------------------------------------------------------

    def feed(self, data: bytes | bytearray | memoryview) -> list[Decoded]:
        """Values completed by the frames in ``data``; bad frames are dropped and counted."""
        buf = bytes(data)
        out: list[Decoded] = []
        i, n = 0, len(buf)
        while i < n:
            b = buf[i]
            if b != MAGIC_V2:
                if b == MAGIC_V1 and n - i >= 2 and n - i >= 8 + buf[i + 1]:
                    end = i + 8 + buf[i + 1]
                    self._reject("mavlink1", buf[i:end])
                    i = end
                    continue
                j = buf.find(bytes((MAGIC_V2,)), i + 1)
                end = n if j < 0 else j
                self._reject("bad_magic", buf[i:end])
                i = end
                continue
            if n - i < HEADER_LEN:
                self._reject("truncated", buf[i:])
                break
            signed = bool(buf[i + 2] & IFLAG_SIGNED)
            total = HEADER_LEN + buf[i + 1] + CRC_LEN + (SIGNATURE_LEN if signed else 0)
            if n - i < total:
                self._reject("truncated", buf[i:])
                break
            frame = buf[i : i + total]
            i += total
            try:
                value = self._frame(frame)
            except _Reject as r:
                self._reject(r.reason, frame)
                continue
            if value is not None:
                out.append(value)
        return out

    def expire(self, step: int) -> int:
        """Drop partial messages of steps before ``step``; each counts as ``incomplete``."""
        dropped = 0
        for stream in list(self._pending):
            dropped += self._expire_stream(stream, step)
        return dropped

    @property
    def pending(self) -> int:
        """Number of partial multi-part messages held."""
        return self._npending

    # -- internals ----------------------------------------------------------

    def _reject(self, reason: str, frame: bytes) -> None:
        self.rejections[reason] += 1
        if self.on_reject is not None:
            self.on_reject(reason, frame)

    def _frame(self, frame: bytes) -> Decoded | None:
        iflags = frame[2]
        if iflags & ~IFLAG_SIGNED:
            raise _Reject("bad_flags")
        signed = bool(iflags & IFLAG_SIGNED)
        msgid = frame[7] | (frame[8] << 8) | (frame[9] << 16)
        msgtype = self._map.get(msgid)
        if msgtype is None:
            raise _Reject("unknown_msgid")
        body_end = len(frame) - (SIGNATURE_LEN if signed else 0)
        crc = self.dialect.x25crc(frame[1 : body_end - CRC_LEN])
        crc.accumulate(bytes((msgtype.crc_extra,)))
        if crc.crc != (frame[body_end - 2] | (frame[body_end - 1] << 8)):
            raise _Reject("bad_crc")
        commit_ts = None
        if self.signing is not None:
            if not signed:
                raise _Reject("unsigned")
            if signature(self.signing.key, frame[:-6]) != frame[-6:]:
                raise _Reject("bad_signature")
            link_id = frame[-13]
            ts = int.from_bytes(frame[-12:-6], "little")
            key = (link_id, frame[5], frame[6])
            last = self._stream_ts.get(key)
            if last is not None and ts <= last:
                raise _Reject("replay")
            now = int(self.signing.timestamp_fn())
            if ts > now + MAX_FUTURE:
                raise _Reject("future_timestamp")
            if last is None and ts + NEW_STREAM_WINDOW < now:
                raise _Reject("replay")
            commit_ts = (key, ts)
        try:
            m = self._mav.decode(bytearray(frame))
        except Exception:  # pymavlink raises MAVError, struct.error, ...
            raise _Reject("bad_payload") from None
        value = self._value(m, msgid, frame[5], frame[6])
        if commit_ts is not None:
            self._stream_ts[commit_ts[0]] = commit_ts[1]
            if value is m:  # pymavlink only marks frames it verified itself
                m._signed, m._link_id = True, frame[-13]
        self.accepted += 1
        self.accepted_bytes += len(frame)
        return value

    def _value(self, m: Any, msgid: int, sysid: int, compid: int) -> Decoded | None:
        if msgid == MSG_ID_MAP_CELLS:
            return self._map_cells(m, sysid, compid)
        if msgid == MSG_ID_PATH_REQUEST:
            return self._path_request(m, sysid, compid)
        if msgid == MSG_ID_SENSOR_PATCH:
            return self._sensor_patch(m, sysid, compid)
        if msgid == MSG_ID_STEP:
            if m.state not in RunState._value2member_map_:
                raise _Reject("bad_enum")
            return StepTick(m.step, RunState(m.state))
        if msgid == MSG_ID_STEP_DONE:
            if m.status not in StepStatus._value2member_map_:
                raise _Reject("bad_enum")
            return StepDone(m.agent, m.step, StepStatus(m.status))
        if msgid == MSG_ID_CELLS_ACK:
            return CellsAck(m.seeker, m.seq, m.bitmap)
        return m

    def _check_cell(self, x: int, y: int) -> None:
        if self.map_size is not None and not (x < self.map_size[0] and y < self.map_size[1]):
            raise _Reject("cell_out_of_map")

    def _map_cells(self, m: Any, sysid: int, compid: int) -> MapCells | None:
        cc = self.cell_codec
        if m.b0 != cc.b0:
            raise _Reject("bad_b0")
        if cc.packed_len(m.count) > CELL_DATA_BYTES:
            raise _Reject("bad_count")
        cells = cc.unpack(bytes(m.data), m.count)
        for o, x, y in cells:
            if o > self.phi_max:
                raise _Reject("bad_occupancy")
            self._check_cell(x, y)
        stream = (MSG_ID_MAP_CELLS, sysid, compid, m.seeker)
        done = self._assemble(stream, (m.step, m.seq), m.step, (m.b0,), m.part, m.part_count, tuple(cells))
        if done is None:
            return None
        return MapCells(m.seeker, m.step, m.b0, tuple(c for part in done for c in part), m.seq)

    def _path_request(self, m: Any, sysid: int, compid: int) -> PathRequest | None:
        eps = m.epsilon
        if not (0.0 <= eps <= 1.0):  # also False for NaN
            raise _Reject("bad_epsilon")
        if m.count > WAYPOINTS_PER_FRAME:
            raise _Reject("bad_count")
        self._check_cell(m.goal_x, m.goal_y)
        wps = tuple(zip(m.wp_x[: m.count], m.wp_y[: m.count]))
        for x, y in wps:
            self._check_cell(x, y)
        pos = None if (m.pos_x, m.pos_y) == (NO_POSITION, NO_POSITION) else (m.pos_x, m.pos_y)
        if pos is not None:
            self._check_cell(*pos)
        stream = (MSG_ID_PATH_REQUEST, sysid, compid, m.seeker)
        header = (struct.pack("<d", eps), m.goal_x, m.goal_y, pos)
        done = self._assemble(stream, (m.step,), m.step, header, m.part, m.part_count, wps)
        if done is None:
            return None
        return PathRequest(m.seeker, m.step, eps, (m.goal_x, m.goal_y), tuple(w for part in done for w in part), pos)

    def _sensor_patch(self, m: Any, sysid: int, compid: int) -> SensorPatch | None:
        w, h = m.width, m.height
        if w == 0 or h == 0:
            raise _Reject("bad_patch")
        per = PATCH_VALUES_PER_FRAME
        if m.part_count != math.ceil(w * h / per):
            raise _Reject("bad_part")
        if self.map_size is not None and (m.x0 + w > self.map_size[0] or m.y0 + h > self.map_size[1]):
            raise _Reject("cell_out_of_map")
        start = m.part * per
        chunk = tuple(m.values[: max(0, min(per, w * h - start))])
        if any(v > self.phi_max for v in chunk):
            raise _Reject("bad_occupancy")
        stream = (MSG_ID_SENSOR_PATCH, sysid, compid, m.agent)
        done = self._assemble(stream, (m.step,), m.step, (m.x0, m.y0, w, h), m.part, m.part_count, chunk)
        if done is None:
            return None
        return SensorPatch(m.agent, m.step, m.x0, m.y0, w, h, tuple(v for part in done for v in part))

    def _assemble(
        self, stream: tuple, key: tuple, step: int, header: tuple, part: int, part_count: int, content: tuple
    ) -> list[tuple] | None:
        """Check a part against its set; return all parts in order once complete.

        Validates everything before touching state, so a rejected part leaves
        the pending sets exactly as they were.
        """
        if part_count == 0 or part >= part_count:
            raise _Reject("bad_part")
        sets = self._pending.get(stream, {})
        pend = sets.get(key)
        is_path = stream[0] == MSG_ID_PATH_REQUEST
        if pend is not None:
            if pend.header != header or pend.part_count != part_count:
                raise _Reject("bad_part")
            if part in pend.parts:
                raise _Reject("duplicate_part")
        if is_path and self.waypoint_limit is not None:
            so_far = pend.waypoints if pend is not None else 0
            if so_far + len(content) > self.waypoint_limit:
                raise _Reject("too_many_waypoints")
        if part_count > 1 and pend is None and self._npending >= MAX_PENDING:
            raise _Reject("pending_overflow")
        # Accepted: a newer step of this stream expires older partial sets.
        self._expire_stream(stream, step)
        if part_count == 1:
            return [content]
        sets = self._pending.setdefault(stream, {})
        pend = sets.get(key)
        if pend is None:
            pend = sets[key] = _Pending(step, header, part_count, {})
            self._npending += 1
        pend.parts[part] = content
        pend.waypoints += len(content) if is_path else 0
        if len(pend.parts) < part_count:
            return None
        del sets[key]
        self._npending -= 1
        if not sets:
            del self._pending[stream]
        return [pend.parts[p] for p in range(part_count)]

    def _expire_stream(self, stream: tuple, step: int) -> int:
        sets = self._pending.get(stream)
        if not sets:
            return 0
        old = [k for k, p in sets.items() if p.step < step]
        for k in old:
            del sets[k]
            self._npending -= 1
            self.rejections["incomplete"] += 1
            if self.on_reject is not None:
                self.on_reject("incomplete", b"")
        if not sets:
            del self._pending[stream]
        return len(old)


def iter_frames(data: bytes | bytearray | memoryview) -> Iterable[bytes]:
    """Split a datagram of back-to-back MAVLink 2 frames (by header lengths only)."""
    buf = bytes(data)
    i = 0
    while i + HEADER_LEN <= len(buf) and buf[i] == MAGIC_V2:
        total = frame_info(buf[i:]).total_len
        if i + total > len(buf):
            return
        yield buf[i : i + total]
        i += total
