"""The MAVLink mission microservice as sans-IO state machines.

Implements the mission protocol of the MAVLink developer guide
(https://mavlink.io/en/services/mission.html): upload, download, clear, set
current, progress messages. Nothing here opens a socket or reads a clock:

* messages in and out are pymavlink message objects built from the dialect
  module given to the constructor (``pymavlink.dialects.v20.common`` or any
  dialect that includes common.xml);
* the caller passes ``now`` (seconds, any monotonic origin) to every call that
  may start, advance or time out a transfer, and calls ``poll(now)`` at least
  every few tens of milliseconds (or at ``deadline``) to drive retries;
* every call returns the list of messages to send, already addressed to the
  peer. The adapter packs them with its own ``MAVLink`` object.

:class:`MissionServer` is the vehicle side, :class:`MissionClient` the ground
station / companion side. Timeouts and retries follow the guide's recommended
values: 1500 ms for a request, 250 ms while waiting for a mission item, at most
5 retries. A peer is identified by the (system id, component id) of the
frames it sends.

Coordinates in :class:`MissionItem` are always the integer ``x``/``y`` of
MISSION_ITEM_INT: degrees * 1e7 in global frames (also in the non-``_INT``
global frames, as QGroundControl, MAVProxy and MAVSDK do), metres * 1e4 in
local frames, and the raw value in MAV_FRAME_MISSION.
"""
from __future__ import annotations

import enum
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, fields, replace
from typing import Any

# MAV_MISSION_TYPE
MISSION_TYPE_MISSION = 0
MISSION_TYPE_FENCE = 1
MISSION_TYPE_RALLY = 2
MISSION_TYPE_ALL = 255

# MAV_MISSION_RESULT
MISSION_ACCEPTED = 0
MISSION_ERROR = 1
MISSION_UNSUPPORTED_FRAME = 2
MISSION_UNSUPPORTED = 3
MISSION_NO_SPACE = 4
MISSION_INVALID = 5
MISSION_INVALID_PARAM5_X = 10
MISSION_INVALID_PARAM6_Y = 11
MISSION_INVALID_PARAM7 = 12
MISSION_INVALID_SEQUENCE = 13
MISSION_DENIED = 14
MISSION_OPERATION_CANCELLED = 15

# MAV_FRAME
FRAME_GLOBAL = 0
FRAME_LOCAL_NED = 1
FRAME_MISSION = 2
FRAME_GLOBAL_RELATIVE_ALT = 3
FRAME_LOCAL_ENU = 4
FRAME_GLOBAL_INT = 5
FRAME_GLOBAL_RELATIVE_ALT_INT = 6
FRAME_LOCAL_OFFSET_NED = 7
FRAME_BODY_NED = 8
FRAME_BODY_OFFSET_NED = 9
FRAME_GLOBAL_TERRAIN_ALT = 10
FRAME_GLOBAL_TERRAIN_ALT_INT = 11
FRAME_BODY_FRD = 12
FRAME_LOCAL_FRD = 20
FRAME_LOCAL_FLU = 21

GLOBAL_FRAMES = frozenset({FRAME_GLOBAL, FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_INT,
                           FRAME_GLOBAL_RELATIVE_ALT_INT, FRAME_GLOBAL_TERRAIN_ALT,
                           FRAME_GLOBAL_TERRAIN_ALT_INT})
LOCAL_FRAMES = frozenset({FRAME_LOCAL_NED, FRAME_LOCAL_ENU, FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED,
                          FRAME_BODY_OFFSET_NED, FRAME_BODY_FRD, FRAME_LOCAL_FRD, FRAME_LOCAL_FLU})
DEFAULT_ACCEPTED_FRAMES = frozenset({FRAME_GLOBAL, FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_INT,
                                     FRAME_GLOBAL_RELATIVE_ALT_INT, FRAME_LOCAL_NED, FRAME_MISSION})

MAV_CMD_NAV_WAYPOINT = 16
MAV_SEVERITY_WARNING = 4
MISSION_STATE_UNKNOWN = 0
MISSION_STATE_NO_MISSION = 1

DEFAULT_TIMEOUT_S = 1.5
DEFAULT_ITEM_TIMEOUT_S = 0.25
DEFAULT_MAX_RETRIES = 5

RESULT_TIMEOUT = "timeout"
""":attr:`MissionClient.result` when the peer stopped answering (not a MAV_MISSION_RESULT)."""

_MISSION_MSG_TYPES = frozenset({
    "MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_REQUEST_LIST",
    "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK", "MISSION_CLEAR_ALL",
    "MISSION_SET_CURRENT",
})
_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1
_UINT16_MAX = 65535


class InvalidItem(ValueError):
    """A received mission item that cannot be stored; ``result`` is the MAV_MISSION_RESULT to ack."""

    def __init__(self, result: int, message: str) -> None:
        super().__init__(message)
        self.result = result


def _float_xy_to_int(frame: int, value: float, result: int, name: str) -> int:
    """A legacy MISSION_ITEM float x/y -> the MISSION_ITEM_INT integer encoding."""
    if not math.isfinite(value):
        raise InvalidItem(result, f"MISSION_ITEM {name} is {value!r}")
    scale = 1e7 if frame in GLOBAL_FRAMES else 1e4 if frame in LOCAL_FRAMES else 1.0
    v = round(value * scale)
    if not _INT32_MIN <= v <= _INT32_MAX:
        raise InvalidItem(result, f"MISSION_ITEM {name}={value!r} overflows int32 in frame {frame}")
    return v


# Commands whose x / y / z (param5..7) are a position in the item's frame (common.xml MAV_CMD).
POSITION_COMMANDS = frozenset({
    16, 17, 18, 19, 21, 22, 31, 82, 84, 85, 94,   # NAV_WAYPOINT .. LOITER_TO_ALT, SPLINE, VTOL_TAKEOFF/LAND, PAYLOAD_PLACE
    195,                                          # DO_SET_ROI_LOCATION
    5001, 5002, 5003, 5004,                       # FENCE_POLYGON_VERTEX_* / FENCE_CIRCLE_* (z unused)
    5100,                                         # NAV_RALLY_POINT
})
_FENCE_COMMANDS = frozenset({5001, 5002, 5003, 5004})
_LAT_E7_MAX, _LON_E7_MAX = 90 * 10**7, 180 * 10**7


def check_item(item: MissionItem) -> None:
    """Raise :class:`InvalidItem` when an item names an impossible position (issue 14, item 5).

    For a command that flies to (or names) a position (:data:`POSITION_COMMANDS`):
    in a global frame the latitude ``x`` must lie in [-90, 90] degrees
    (MAV_MISSION_INVALID_PARAM5_X) and the longitude ``y`` in [-180, 180]
    (MAV_MISSION_INVALID_PARAM6_Y); in a global or local frame the altitude
    / z must be finite (MAV_MISSION_INVALID_PARAM7; geofence vertices leave z
    unused). Other commands carry parameters, not coordinates, in x/y/z, and
    NaN there means "unset" (MAVSDK sends it), so they are not checked.
    See https://mavlink.io/en/services/mission.html (MAV_MISSION_RESULT).
    """
    if item.command not in POSITION_COMMANDS:
        return
    if item.frame in GLOBAL_FRAMES:
        if not -_LAT_E7_MAX <= item.x <= _LAT_E7_MAX:
            raise InvalidItem(MISSION_INVALID_PARAM5_X,
                              f"item {item.seq}: latitude {item.x / 1e7:g} deg is outside [-90, 90]")
        if not -_LON_E7_MAX <= item.y <= _LON_E7_MAX:
            raise InvalidItem(MISSION_INVALID_PARAM6_Y,
                              f"item {item.seq}: longitude {item.y / 1e7:g} deg is outside [-180, 180]")
    if (item.frame in GLOBAL_FRAMES or item.frame in LOCAL_FRAMES) and item.command not in _FENCE_COMMANDS \
            and not math.isfinite(item.z):
        raise InvalidItem(MISSION_INVALID_PARAM7, f"item {item.seq}: altitude / z is {item.z!r}")


def _same_float(a: float, b: float) -> bool:
    return a == b or (math.isnan(a) and math.isnan(b))


@dataclass(eq=False)
class MissionItem:
    """One mission item, as carried by MISSION_ITEM_INT.

    Equality treats NaN as equal to NaN: MAVSDK sends NaN ("use the default")
    in ``param4`` and sometimes ``z``, and those must survive a round trip.
    """

    seq: int
    frame: int
    command: int
    current: int = 0
    autocontinue: int = 1
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    y: int = 0
    z: float = 0.0
    mission_type: int = MISSION_TYPE_MISSION

    _FLOATS = ("param1", "param2", "param3", "param4", "z")

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, MissionItem):
            return NotImplemented
        for f in fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if f.name in self._FLOATS:
                if not _same_float(float(a), float(b)):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]

    @classmethod
    def waypoint(cls, seq: int, lat_e7: int, lon_e7: int, alt_m: float, *,
                 frame: int = FRAME_GLOBAL_RELATIVE_ALT_INT, hold_s: float = 0.0,
                 acceptance_radius_m: float = 0.0, yaw_deg: float = math.nan,
                 mission_type: int = MISSION_TYPE_MISSION) -> MissionItem:
        """A MAV_CMD_NAV_WAYPOINT item (yaw NaN = the vehicle's default, as MAVSDK sends)."""
        return cls(seq, frame, MAV_CMD_NAV_WAYPOINT, 0, 1, hold_s, acceptance_radius_m, 0.0, yaw_deg,
                   lat_e7, lon_e7, alt_m, mission_type)

    def to_msg(self, mav: Any, target_system: int, target_component: int) -> Any:
        """This item as a MISSION_ITEM_INT message of dialect module ``mav``."""
        return mav.MAVLink_mission_item_int_message(
            target_system, target_component, self.seq, self.frame, self.command,
            int(self.current), int(self.autocontinue),
            float(self.param1), float(self.param2), float(self.param3), float(self.param4),
            int(self.x), int(self.y), float(self.z), self.mission_type)

    @classmethod
    def from_msg(cls, msg: Any) -> MissionItem:
        """An item from MISSION_ITEM_INT, or from the legacy float MISSION_ITEM.

        Legacy float x/y are converted to the integer encoding (degrees * 1e7
        in global frames, metres * 1e4 in local frames); raises
        :class:`InvalidItem` when they are not finite or overflow int32.
        """
        kind = msg.get_type()
        if kind == "MISSION_ITEM_INT":
            x, y = int(msg.x), int(msg.y)
        elif kind == "MISSION_ITEM":
            x = _float_xy_to_int(msg.frame, msg.x, MISSION_INVALID_PARAM5_X, "x")
            y = _float_xy_to_int(msg.frame, msg.y, MISSION_INVALID_PARAM6_Y, "y")
        else:
            raise TypeError(f"not a mission item message: {kind}")
        return cls(msg.seq, msg.frame, msg.command, msg.current, msg.autocontinue,
                   msg.param1, msg.param2, msg.param3, msg.param4, x, y, msg.z,
                   getattr(msg, "mission_type", 0) or 0)


class TransferState(str, enum.Enum):
    """Where a :class:`MissionClient` operation stands."""

    IDLE = "idle"
    IN_PROGRESS = "in-progress"
    DONE = "done"
    FAILED = "failed"


def _targets_me(msg: Any, system_id: int, component_id: int) -> bool:
    ts = getattr(msg, "target_system", 0)
    tc = getattr(msg, "target_component", 0)
    return ts in (0, system_id) and tc in (0, component_id)


def _peer_of(msg: Any) -> tuple[int, int]:
    return msg.get_srcSystem(), msg.get_srcComponent()


def _mission_type_of(msg: Any) -> int:
    # MAVLink 1 frames have no extension fields: the type is implied MISSION.
    return getattr(msg, "mission_type", 0) or 0


# ---------------------------------------------------------------------------
# vehicle side
# ---------------------------------------------------------------------------

@dataclass
class _ServerTransfer:
    kind: str                      # "upload" (we receive) or "download" (we send)
    peer: tuple[int, int]
    mission_type: int
    count: int
    deadline: float
    next_seq: int = 0              # upload: the item we are waiting for
    retries: int = 0
    items: list[MissionItem] | None = None


class MissionServer:
    """The vehicle side of the mission protocol, one store per mission type.

    ``capacity`` is the largest mission (per type) it accepts; larger uploads
    are refused with MAV_MISSION_NO_SPACE. Items in a frame outside
    ``accepted_frames`` end the upload with MAV_MISSION_UNSUPPORTED_FRAME. A
    failed or cancelled upload keeps the previous mission.

    When an upload completes (or a mission is cleared) the flag
    :attr:`new_mission` is set and ``on_new_mission(mission_type, items)`` is
    called; the owner resets the flag.
    """

    def __init__(self, mav: Any, system_id: int = 1, component_id: int = 1, *,
                 capacity: int = _UINT16_MAX,
                 accepted_frames: Iterable[int] = DEFAULT_ACCEPTED_FRAMES,
                 mission_types: Iterable[int] = (MISSION_TYPE_MISSION, MISSION_TYPE_FENCE,
                                                 MISSION_TYPE_RALLY),
                 timeout_s: float = DEFAULT_TIMEOUT_S,
                 item_timeout_s: float = DEFAULT_ITEM_TIMEOUT_S,
                 max_retries: int = DEFAULT_MAX_RETRIES,
                 on_new_mission: Callable[[int, list[MissionItem]], None] | None = None) -> None:
        self.mav = mav
        self.system_id = system_id
        self.component_id = component_id
        self.capacity = capacity
        self.accepted_frames = frozenset(accepted_frames)
        self.mission_types = frozenset(mission_types)
        self.timeout_s = timeout_s
        self.item_timeout_s = item_timeout_s
        self.max_retries = max_retries
        self.on_new_mission = on_new_mission
        self.new_mission = False
        self.current_seq = 0
        self._missions: dict[int, list[MissionItem]] = {t: [] for t in self.mission_types}
        self._transfer: _ServerTransfer | None = None
        # (peer, mission_type, count) of the last accepted upload: if our final
        # ACK is lost the peer resends the last item, and must get the ACK again.
        self._last_accepted: tuple[tuple[int, int], int, int] | None = None

    # -- state --------------------------------------------------------------

    def state(self) -> dict:
        """The stored missions, the current item and the last accepted upload (a picklable dict):
        what a restarted vehicle needs to answer as before. A transfer in progress is not kept: the
        peer's retries restart it, as after any lost link."""
        return {"missions": {t: list(items) for t, items in self._missions.items()},
                "current_seq": self.current_seq, "last_accepted": self._last_accepted}

    def restore(self, st: dict) -> None:
        """Put the server back in the :meth:`state` it had."""
        self._missions = {t: list(items) for t, items in st["missions"].items()}
        self.current_seq, self._last_accepted = st["current_seq"], st["last_accepted"]

    def items(self, mission_type: int = MISSION_TYPE_MISSION) -> list[MissionItem]:
        """A copy of the stored mission of ``mission_type``."""
        return [replace(it) for it in self._missions.get(mission_type, [])]

    def load(self, items: Sequence[MissionItem], mission_type: int = MISSION_TYPE_MISSION) -> None:
        """Replace the stored mission without a transfer (e.g. a mission built on board)."""
        if mission_type not in self.mission_types:
            raise ValueError(f"mission type {mission_type} is not served")
        self._missions[mission_type] = [replace(it, seq=i, mission_type=mission_type)
                                        for i, it in enumerate(items)]
        if mission_type == MISSION_TYPE_MISSION:
            self.current_seq = 0

    @property
    def busy(self) -> bool:
        """Whether a transfer is in progress."""
        return self._transfer is not None

    @property
    def deadline(self) -> float | None:
        """When :meth:`poll` next has something to do (None: nothing pending)."""
        return self._transfer.deadline if self._transfer else None

    # -- vehicle helpers ----------------------------------------------------

    def set_current(self, seq: int) -> bool:
        """Make ``seq`` the current item of the flight plan; False if there is no such item."""
        if not 0 <= seq < len(self._missions.get(MISSION_TYPE_MISSION, [])):
            return False
        self.current_seq = seq
        return True

    def mission_current(self, mission_state: int | None = None, mission_mode: int = 0,
                        seq: int | None = None) -> Any:
        """A MISSION_CURRENT for the current item (broadcast it on change and periodically).

        ``seq`` overrides :attr:`current_seq`, e.g. ``seq == total`` once the
        mission is finished, which MAVSDK reads as "mission complete".
        """
        n = len(self._missions.get(MISSION_TYPE_MISSION, []))
        if mission_state is None:
            mission_state = MISSION_STATE_UNKNOWN if n else MISSION_STATE_NO_MISSION
        # total: UINT16_MAX means "no mission on the vehicle" (common.xml).
        return self.mav.MAVLink_mission_current_message(
            self.current_seq if seq is None else seq, n if n else _UINT16_MAX, mission_state, mission_mode)

    def item_reached(self, seq: int) -> Any:
        """A MISSION_ITEM_REACHED for ``seq`` (broadcast it when the vehicle reaches an item)."""
        return self.mav.MAVLink_mission_item_reached_message(seq)

    # -- protocol -----------------------------------------------------------

    def cancel(self, now: float) -> list[Any]:
        """Abort the transfer in progress (the stored missions are unchanged)."""
        t = self._transfer
        if t is None:
            return []
        self._transfer = None
        return [self._ack(t.peer, MISSION_OPERATION_CANCELLED, t.mission_type)]

    def poll(self, now: float) -> list[Any]:
        """Retries and timeouts due at ``now``."""
        t = self._transfer
        if t is None or now < t.deadline:
            return []
        if t.kind == "upload" and t.retries < self.max_retries:
            t.retries += 1
            t.deadline = now + self.item_timeout_s
            return [self._request(t)]
        return self._expire(now)

    def _expire(self, now: float) -> list[Any]:
        """End a transfer whose peer has been silent for good."""
        t = self._transfer
        if t is None or now < t.deadline:
            return []
        if t.kind == "download":
            # The client drives a download; silence means it has gone.
            self._transfer = None
            return []
        if t.retries < self.max_retries:
            return []
        self._transfer = None
        return [self._ack(t.peer, MISSION_OPERATION_CANCELLED, t.mission_type)]

    def handle(self, msg: Any, now: float) -> list[Any]:
        """React to one received message; returns the replies (and any retries due)."""
        # A dead transfer must not make us deny a new peer; but retries are
        # sent after the message, which may make them unnecessary.
        out = self._expire(now)
        kind = msg.get_type()
        if kind in _MISSION_MSG_TYPES and _targets_me(msg, self.system_id, self.component_id):
            handler = getattr(self, "_on_" + kind.lower().removeprefix("mission_"))
            out += handler(msg, _peer_of(msg), now)
        return out + self.poll(now)

    # -- message builders -----------------------------------------------------

    def _ack(self, peer: tuple[int, int], result: int, mission_type: int) -> Any:
        return self.mav.MAVLink_mission_ack_message(peer[0], peer[1], result, mission_type)

    def _request(self, t: _ServerTransfer) -> Any:
        return self.mav.MAVLink_mission_request_int_message(
            t.peer[0], t.peer[1], t.next_seq, t.mission_type)

    def _busy_with_other(self, peer: tuple[int, int]) -> bool:
        return self._transfer is not None and self._transfer.peer != peer

    def _begin(self, msg: Any, peer: tuple[int, int], *, allow_all: bool = False) -> tuple[int, list[Any] | None]:
        """Start an operation: (mission type, None), or (mission type, the refusing ack).

        Refused: an unsupported mission type (MISSION_TYPE_ALL only with ``allow_all``),
        or a transfer in progress with another peer. Otherwise a transfer of this
        same peer is superseded.
        """
        mtype = _mission_type_of(msg)
        if not (allow_all and mtype == MISSION_TYPE_ALL) and mtype not in self.mission_types:
            return mtype, [self._ack(peer, MISSION_UNSUPPORTED, mtype)]
        if self._busy_with_other(peer):
            return mtype, [self._ack(peer, MISSION_DENIED, mtype)]
        self._abort_own(peer)
        return mtype, None

    def _abort_own(self, peer: tuple[int, int]) -> None:
        """A new operation from the transfer's own peer supersedes the transfer."""
        if self._transfer is not None and self._transfer.peer == peer:
            self._transfer = None

    def _commit(self, mission_type: int, items: list[MissionItem]) -> None:
        self._missions[mission_type] = items
        if mission_type == MISSION_TYPE_MISSION:
            flagged = [it.seq for it in items if it.current]
            self.current_seq = flagged[0] if flagged else 0
        self.new_mission = True
        if self.on_new_mission is not None:
            self.on_new_mission(mission_type, self.items(mission_type))

    # -- handlers -------------------------------------------------------------

    def _on_count(self, msg: Any, peer: tuple[int, int], now: float) -> list[Any]:
        mtype, refused = self._begin(msg, peer)
        if refused:
            return refused
        self._last_accepted = None
        if msg.count > self.capacity:
            return [self._ack(peer, MISSION_NO_SPACE, mtype)]
        if msg.count == 0:
            # An empty upload is a clear (mission protocol, "Upload a Mission").
            self._commit(mtype, [])
            self._last_accepted = (peer, mtype, 0)
            return [self._ack(peer, MISSION_ACCEPTED, mtype)]
        t = _ServerTransfer("upload", peer, mtype, msg.count, now + self.item_timeout_s, items=[])
        self._transfer = t
        return [self._request(t)]

    def _on_item(self, msg: Any, peer: tuple[int, int], now: float) -> list[Any]:
        return self._on_item_int(msg, peer, now)

    def _on_item_int(self, msg: Any, peer: tuple[int, int], now: float) -> list[Any]:
        mtype = _mission_type_of(msg)
        t = self._transfer
        if t is None or t.kind != "upload" or t.peer != peer:
            if t is not None and t.peer != peer:
                return [self._ack(peer, MISSION_DENIED, mtype)]
            last = self._last_accepted
            if last is not None and last == (peer, mtype, msg.seq + 1):
                return [self._ack(peer, MISSION_ACCEPTED, mtype)]
            # Not expecting items: the peer's transfer ended (cancelled or timed out).
            return [self._ack(peer, MISSION_ERROR, mtype)]
        if mtype != t.mission_type:
            t.deadline = now + self.item_timeout_s
            return [self._request(t)]
        if msg.seq > t.next_seq:
            # Never requested (we ask for items in order): the spec's "item received out of
            # sequence". The upload ends and the stored mission is kept.
            self._transfer = None
            return [self._ack(peer, MISSION_INVALID_SEQUENCE, mtype)]
        if msg.seq < t.next_seq:
            # A late answer to a request we already retried. Re-requesting here
            # would make the peer answer twice from now on; the pending request
            # and its timeout already cover a loss.
            return []
        if msg.frame not in self.accepted_frames:
            self._transfer = None
            return [self._ack(peer, MISSION_UNSUPPORTED_FRAME, mtype)]
        try:
            item = MissionItem.from_msg(msg)
            check_item(item)
        except InvalidItem as exc:
            self._transfer = None
            return [self._ack(peer, exc.result, mtype)]
        assert t.items is not None
        t.items.append(replace(item, mission_type=mtype))
        t.next_seq += 1
        if t.next_seq == t.count:
            self._transfer = None
            self._commit(mtype, t.items)
            self._last_accepted = (peer, mtype, t.count)
            return [self._ack(peer, MISSION_ACCEPTED, mtype)]
        t.retries = 0
        t.deadline = now + self.item_timeout_s
        return [self._request(t)]

    def _on_request_list(self, msg: Any, peer: tuple[int, int], now: float) -> list[Any]:
        mtype, refused = self._begin(msg, peer)
        if refused:
            return refused
        n = len(self._missions[mtype])
        if n:
            self._transfer = _ServerTransfer("download", peer, mtype, n, now + self.timeout_s)
        return [self.mav.MAVLink_mission_count_message(peer[0], peer[1], n, mtype)]

    def _on_request(self, msg: Any, peer: tuple[int, int], now: float) -> list[Any]:
        # Legacy MISSION_REQUEST is answered with MISSION_ITEM_INT all the same.
        return self._on_request_int(msg, peer, now)

    def _on_request_int(self, msg: Any, peer: tuple[int, int], now: float) -> list[Any]:
        mtype = _mission_type_of(msg)
        if mtype not in self.mission_types:
            return [self._ack(peer, MISSION_UNSUPPORTED, mtype)]
        t = self._transfer
        if t is not None and (t.peer != peer or t.kind != "download"):
            return [self._ack(peer, MISSION_DENIED, mtype)]
        stored = self._missions[mtype]
        if not 0 <= msg.seq < len(stored):
            self._transfer = None
            return [self._ack(peer, MISSION_INVALID_SEQUENCE, mtype)]
        # Requests are answered even without a preceding MISSION_REQUEST_LIST
        # (as ArduPilot does): a client whose retry outlived our download state
        # still gets its item.
        if t is None or t.mission_type != mtype:
            t = self._transfer = _ServerTransfer("download", peer, mtype, len(stored), now)
        t.deadline = now + self.timeout_s
        item = stored[msg.seq]
        if mtype == MISSION_TYPE_MISSION:
            item = replace(item, current=int(msg.seq == self.current_seq))
        return [item.to_msg(self.mav, peer[0], peer[1])]

    def _on_ack(self, msg: Any, peer: tuple[int, int], now: float) -> list[Any]:
        t = self._transfer
        if t is not None and t.peer == peer and t.mission_type == _mission_type_of(msg):
            # The end of a download, or the peer cancelling / failing an upload.
            self._transfer = None
        return []

    def _on_clear_all(self, msg: Any, peer: tuple[int, int], now: float) -> list[Any]:
        mtype, refused = self._begin(msg, peer, allow_all=True)
        if refused:
            return refused
        self._last_accepted = None
        for t in (self.mission_types if mtype == MISSION_TYPE_ALL else (mtype,)):
            self._commit(t, [])
        return [self._ack(peer, MISSION_ACCEPTED, mtype)]

    def _on_set_current(self, msg: Any, peer: tuple[int, int], now: float) -> list[Any]:
        if self.set_current(msg.seq):
            return [self.mission_current()]
        text = f"MISSION_SET_CURRENT: no item {msg.seq}"
        return [self.mav.MAVLink_statustext_message(MAV_SEVERITY_WARNING, text.encode("ascii"))]


# ---------------------------------------------------------------------------
# ground station / companion side
# ---------------------------------------------------------------------------

class MissionClient:
    """The ground-station side: upload, download or clear one mission at a time.

    Start an operation with :meth:`start_upload`, :meth:`start_download` or
    :meth:`start_clear`, feed every received message to :meth:`handle`, call
    :meth:`poll` regularly, and watch :attr:`state`. When it is DONE or
    FAILED, :attr:`result` holds the MAV_MISSION_RESULT of the final ack (or
    :data:`RESULT_TIMEOUT`), :attr:`detail` a readable explanation, and after
    a download :attr:`items` the mission.
    """

    def __init__(self, mav: Any, system_id: int = 255, component_id: int = 190,
                 target_system: int = 1, target_component: int = 1, *,
                 timeout_s: float = DEFAULT_TIMEOUT_S,
                 item_timeout_s: float = DEFAULT_ITEM_TIMEOUT_S,
                 max_retries: int = DEFAULT_MAX_RETRIES) -> None:
        self.mav = mav
        self.system_id = system_id
        self.component_id = component_id
        self.target_system = target_system
        self.target_component = target_component
        self.timeout_s = timeout_s
        self.item_timeout_s = item_timeout_s
        self.max_retries = max_retries
        self.state = TransferState.IDLE
        self.result: int | str | None = None
        self.detail = ""
        self.items: list[MissionItem] = []
        self.mission_type = MISSION_TYPE_MISSION
        self._op = ""               # "upload", "download", "clear"
        self._phase = ""            # "count" (waiting for the first answer) or "items"
        self._deadline: float | None = None
        self._retries = 0
        self._resend: Callable[[], Any] | None = None
        self._outgoing: list[MissionItem] = []
        self._highest_requested = -1
        self._next_seq = 0
        self._count = 0

    @property
    def deadline(self) -> float | None:
        """When :meth:`poll` next has something to do (None: nothing pending)."""
        return self._deadline if self.state is TransferState.IN_PROGRESS else None

    # -- starting -------------------------------------------------------------

    def _check_idle(self) -> None:
        if self.state is TransferState.IN_PROGRESS:
            raise RuntimeError(f"a mission {self._op} is already in progress")

    def _start(self, op: str, mission_type: int, now: float, first: Callable[[], Any]) -> list[Any]:
        self.state = TransferState.IN_PROGRESS
        self.result, self.detail = None, ""
        self._op, self._phase = op, "count"
        self.mission_type = mission_type
        self._retries = 0
        self._resend = first
        self._deadline = now + self.timeout_s
        return [first()]

    def start_upload(self, items: Sequence[MissionItem], now: float,
                     mission_type: int = MISSION_TYPE_MISSION) -> list[Any]:
        """Begin uploading ``items`` (renumbered 0..n-1); returns MISSION_COUNT."""
        self._check_idle()
        self._outgoing = [replace(it, seq=i, mission_type=mission_type) for i, it in enumerate(items)]
        self._highest_requested = -1
        self._count = len(self._outgoing)
        return self._start("upload", mission_type, now, lambda: self.mav.MAVLink_mission_count_message(
            self.target_system, self.target_component, self._count, mission_type))

    def start_download(self, now: float, mission_type: int = MISSION_TYPE_MISSION) -> list[Any]:
        """Begin downloading the vehicle's mission; returns MISSION_REQUEST_LIST."""
        self._check_idle()
        self.items = []
        self._next_seq = 0
        return self._start("download", mission_type, now,
                           lambda: self.mav.MAVLink_mission_request_list_message(
                               self.target_system, self.target_component, mission_type))

    def start_clear(self, now: float, mission_type: int = MISSION_TYPE_MISSION) -> list[Any]:
        """Ask the vehicle to delete its mission; returns MISSION_CLEAR_ALL."""
        self._check_idle()
        return self._start("clear", mission_type, now,
                           lambda: self.mav.MAVLink_mission_clear_all_message(
                               self.target_system, self.target_component, mission_type))

    # -- ending -----------------------------------------------------------------

    def _finish(self, state: TransferState, result: int | str, detail: str) -> None:
        self.state, self.result, self.detail = state, result, detail
        self._deadline = None

    def _ack(self, result: int) -> Any:
        return self.mav.MAVLink_mission_ack_message(
            self.target_system, self.target_component, result, self.mission_type)

    def cancel(self, now: float) -> list[Any]:
        """Abort the operation in progress; the peer is told with OPERATION_CANCELLED."""
        if self.state is not TransferState.IN_PROGRESS:
            return []
        self._finish(TransferState.FAILED, MISSION_OPERATION_CANCELLED, f"{self._op} cancelled")
        return [self._ack(MISSION_OPERATION_CANCELLED)]

    # -- driving ------------------------------------------------------------------

    def poll(self, now: float) -> list[Any]:
        """Retries and timeouts due at ``now``."""
        if self.state is not TransferState.IN_PROGRESS or self._deadline is None or now < self._deadline:
            return []
        if self._retries >= self.max_retries:
            what = {"count": "no answer to the first request",
                    "items": "no answer from the vehicle"}[self._phase]
            self._finish(TransferState.FAILED, RESULT_TIMEOUT,
                         f"{self._op} timed out: {what} after {self.max_retries} retries")
            # Tell the vehicle too, so that it leaves its transfer state now.
            return [self._ack(MISSION_OPERATION_CANCELLED)]
        self._retries += 1
        waiting_for_item = self._op == "download" and self._phase == "items"
        self._deadline = now + (self.item_timeout_s if waiting_for_item else self.timeout_s)
        assert self._resend is not None
        return [self._resend()]

    def _from_target(self, msg: Any) -> bool:
        src_sys, src_comp = _peer_of(msg)
        return (src_sys == self.target_system
                and self.target_component in (0, src_comp)
                and _targets_me(msg, self.system_id, self.component_id))

    def handle(self, msg: Any, now: float) -> list[Any]:
        """React to one received message; returns the replies (and any retries due)."""
        # The message first: an answer arriving at the deadline still counts.
        return self._dispatch(msg, now) + self.poll(now)

    def _dispatch(self, msg: Any, now: float) -> list[Any]:
        kind = msg.get_type()
        if kind not in _MISSION_MSG_TYPES or not self._from_target(msg):
            return []
        if _mission_type_of(msg) != self.mission_type:
            return []
        if self.state is TransferState.DONE and self._op == "download":
            # Our final ACK was lost and the vehicle resent the last item.
            if kind in ("MISSION_ITEM_INT", "MISSION_ITEM") and self.items and msg.seq == len(self.items) - 1:
                return [self._ack(MISSION_ACCEPTED)]
            return []
        if self.state is not TransferState.IN_PROGRESS:
            return []
        if kind == "MISSION_ACK":
            return self._on_ack(msg)
        if self._op == "upload" and kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            return self._on_request(msg, now)
        if self._op == "download" and kind == "MISSION_COUNT":
            return self._on_count(msg, now)
        if self._op == "download" and kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            return self._on_item(msg, now)
        return []

    def _on_ack(self, msg: Any) -> list[Any]:
        if msg.type != MISSION_ACCEPTED:
            self._finish(TransferState.FAILED, msg.type, f"{self._op} refused by the vehicle: "
                         f"MAV_MISSION_RESULT {msg.type}")
            return []
        if self._op == "clear" or (self._op == "upload" and (
                self._count == 0 or self._highest_requested == self._count - 1)):
            self._finish(TransferState.DONE, MISSION_ACCEPTED, f"{self._op} accepted")
        # Otherwise a stray ACCEPTED (e.g. from an earlier upload): keep going.
        return []

    def _on_request(self, msg: Any, now: float) -> list[Any]:
        seq = msg.seq
        if not 0 <= seq < self._count:
            self._finish(TransferState.FAILED, MISSION_INVALID_SEQUENCE,
                         f"vehicle requested item {seq} of a {self._count}-item mission")
            return [self._ack(MISSION_INVALID_SEQUENCE)]
        self._phase = "items"
        if seq > self._highest_requested:
            self._highest_requested = seq
            self._retries = 0
        item = self._outgoing[seq]
        self._resend = lambda: item.to_msg(self.mav, self.target_system, self.target_component)
        self._deadline = now + self.timeout_s
        return [self._resend()]

    def _request(self) -> Any:
        return self.mav.MAVLink_mission_request_int_message(
            self.target_system, self.target_component, self._next_seq, self.mission_type)

    def _on_count(self, msg: Any, now: float) -> list[Any]:
        if self._phase != "count":
            return []               # a duplicate answer to a retried MISSION_REQUEST_LIST
        self._count = msg.count
        if msg.count == 0:
            self._finish(TransferState.DONE, MISSION_ACCEPTED, "download accepted: no items")
            return [self._ack(MISSION_ACCEPTED)]
        self._phase, self._next_seq, self._retries = "items", 0, 0
        self._resend = self._request
        self._deadline = now + self.item_timeout_s
        return [self._request()]

    def _on_item(self, msg: Any, now: float) -> list[Any]:
        if self._phase != "items" or msg.seq < self._next_seq:
            return []               # late duplicate; the pending request covers a loss
        if msg.seq > self._next_seq:
            self._deadline = now + self.item_timeout_s
            return [self._request()]
        try:
            item = MissionItem.from_msg(msg)
        except InvalidItem as exc:
            self._finish(TransferState.FAILED, exc.result, f"download: {exc}")
            return [self._ack(exc.result)]
        self.items.append(item)
        self._next_seq += 1
        if self._next_seq == self._count:
            self._finish(TransferState.DONE, MISSION_ACCEPTED, f"download accepted: {self._count} items")
            return [self._ack(MISSION_ACCEPTED)]
        self._retries = 0
        self._deadline = now + self.item_timeout_s
        return [self._request()]
