"""The vehicle link over MAVLink 2: a service's companion-computer side.

:class:`MavlinkCompanion` implements :class:`protocol.vehicle_link.VehicleLink`
with standard MAVLink 2 messages (common.xml) plus the flysend lockstep tick
and sensor patch, over any :class:`FrameTransport` (datagrams of whole
frames). :class:`MavlinkVehicleLink` is the UDP one, for a ``flysend sitl``
process or a real autopilot; ``sim_vehicles.links.InProcessVehicleLink`` runs
the same code over an in-process loopback, so both carry the same bytes.

What goes on the wire (compid 191 -> the autopilot, compid 1):

* :meth:`connect`: HEARTBEAT until the vehicle's HEARTBEAT, then COMMAND_LONG
  MAV_CMD_COMPONENT_ARM_DISARM (retried with rising ``confirmation``);
* :meth:`observe`: FLYSEND_STEP(k), answered by MISSION_CURRENT,
  LOCAL_POSITION_NED, GLOBAL_POSITION_INT and FLYSEND_SENSOR_PATCH(k); the
  position is the last LOCAL_POSITION_NED heard before the patch completed;
* :meth:`move`: SET_POSITION_TARGET_LOCAL_NED at the cell's centre, answered
  by POSITION_TARGET_LOCAL_NED: the commanded cell if accepted, the vehicle's
  own cell (plus a STATUSTEXT warning) if refused;
* :meth:`set_path`: the mission microservice (:class:`protocol.mission.MissionClient`),
  MAV_FRAME_GLOBAL_RELATIVE_ALT_INT waypoints at the cells' centres, then
  MAV_CMD_MISSION_START.

With a signing key every frame sent is MAVLink 2 signed and every frame
received must be signed with the same key: unsigned, wrongly signed and
replayed frames are dropped by the link's :class:`protocol.codec.Decoder` and
counted in :attr:`MavlinkCompanion.rejections`. Signing timestamps follow the
link's ``clock`` plus ``signing_offset_s`` (see :func:`signing_offset`).

Nothing here knows the services or the simulated vehicles: the cell geometry
(:class:`protocol.geo.CellFrame`, which also gives the map size) is passed in.
"""
from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable
from types import ModuleType
from typing import Any, Protocol

from protocol.cells import CellCodec
from protocol.codec import Codec, Decoder, iter_frames
from protocol.dialect import flysend
from protocol.geo import CellFrame
from protocol.ids import AUTOPILOT_COMPID, COMPANION_COMPID, sysid_agent
from protocol.messages import Cell, SensorPatch, StepTick
from protocol.mission import (
    FRAME_GLOBAL_RELATIVE_ALT_INT,
    MissionClient,
    MissionItem,
    TransferState,
)
from protocol.signing import SigningConfig, timestamp_from_seconds
from protocol.udp import UdpEndpoint
from protocol.vehicle_link import VehicleLink, VehicleLinkError, VehicleObservation

MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN = 246
MAV_CMD_MISSION_START = 300
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_RESULT_ACCEPTED = 0
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MISSION_STATE_ACTIVE = 3
_POSITION_ONLY = 0b110111111000  # SET_POSITION_TARGET type_mask: use x, y, z only
_NO_MISSION = 65535

SIGNING_EPOCH_UNIX_S = 1_420_070_400
"""2015-01-01 00:00:00 UTC, the origin of MAVLink 2 signing timestamps, in Unix seconds."""


def signing_offset(wall_s: float, clock_s: float) -> float:
    """Seconds to add to a clock reading ``clock_s`` to get seconds since the signing epoch.

    ``wall_s`` is the Unix time read at the same instant (by the caller, once):
    signing timestamps then follow the monotonic clock but sit where other
    MAVLink peers (pymavlink, MAVProxy, autopilots) expect them, so their
    "stale new stream" checks accept ours and ours accept theirs.
    """
    return wall_s - SIGNING_EPOCH_UNIX_S - clock_s


def clock_signing(key: bytes, clock: Callable[[], float], offset_s: float = 0.0, link_id: int = 0) -> SigningConfig:
    """A :class:`SigningConfig` whose timestamps are ``clock() + offset_s`` seconds (never negative)."""
    return SigningConfig(bytes(key), link_id, lambda: timestamp_from_seconds(max(0.0, clock() + offset_s)))


def monotonic_signing_offset() -> float:
    """:func:`signing_offset` of this process's monotonic clock, read now (once per process or link):
    what a process passes as ``signing_offset_s``, so its timestamps follow ``time.monotonic``."""
    return signing_offset(time.time(), time.monotonic())


def monotonic_signing(key: bytes, link_id: int = 0) -> SigningConfig:
    """A process's signing: timestamps from its monotonic clock shifted once to the signing epoch, so a
    restarted process is newer than its predecessor and within every receiver's 60 s bounds."""
    return clock_signing(key, time.monotonic, monotonic_signing_offset(), link_id)


Tap = Callable[[str, bytes], None]
"""``tap(direction, frame)``: ``"out"`` for frames to the vehicle, ``"in"`` for frames from it."""


class FrameTransport(Protocol):
    """Datagrams of whole MAVLink frames to and from one vehicle.

    ``synchronous`` transports answer at once: ``recv`` returning None means
    nothing more will come (an in-process vehicle), not "not yet".
    """

    synchronous: bool

    def send(self, data: bytes) -> None: ...

    def recv(self, timeout_s: float) -> bytes | None: ...

    def close(self) -> None: ...


class UdpTransport:
    """A :class:`FrameTransport` over one :class:`protocol.udp.UdpEndpoint`."""

    synchronous = False

    def __init__(self, url: str, *, allow_any_interface: bool = False) -> None:
        self.endpoint = UdpEndpoint(url, allow_any_interface=allow_any_interface)

    def send(self, data: bytes) -> None:
        self.endpoint.send(data)

    def recv(self, timeout_s: float) -> bytes | None:
        got = self.endpoint.recv()
        if got is None and self.endpoint.wait(timeout_s):
            got = self.endpoint.recv()
        return None if got is None else got[0]

    def close(self) -> None:
        self.endpoint.close()


class MavlinkCompanion(VehicleLink):
    """The :class:`VehicleLink` contract in MAVLink 2 over a :class:`FrameTransport`.

    ``sysid`` is the vehicle's system id (the link speaks as component 191 of
    the same system, the vehicle's companion computer); ``agent`` the agent
    number its sensor patches carry (default: from the sysid). ``timeout_s``
    bounds every wait for the vehicle; requests are re-sent every ``retry_s``.
    ``clock`` times those waits and, with ``signing_key``, the signing
    timestamps (``clock() + signing_offset_s`` seconds since the signing epoch).
    """

    def __init__(self, transport: FrameTransport, *, sysid: int, cell_frame: CellFrame,
                 dialect: ModuleType = flysend, agent: int | None = None, tap: Tap | None = None,
                 timeout_s: float = 5.0, retry_s: float = 0.25, clock: Callable[[], float] = time.monotonic,
                 phi_max: int = 100, compid: int = COMPANION_COMPID, altitude_m: float = 10.0,
                 signing_key: bytes | None = None, signing_offset_s: float = 0.0, signing_link_id: int = 0) -> None:
        self.transport = transport
        self.sysid = sysid
        self.compid = compid
        self.frame = cell_frame
        self.dialect = dialect
        self.agent = sysid_agent(sysid) if agent is None else agent
        self.tap = tap
        self.timeout_s = timeout_s
        self.retry_s = retry_s
        self.clock = clock
        self.altitude_m = altitude_m
        cc = CellCodec.for_map(cell_frame.width, cell_frame.height, phi_max)
        self.signing = None if signing_key is None else clock_signing(signing_key, clock, signing_offset_s,
                                                                      signing_link_id)
        self._codec = Codec(dialect, sysid, compid, cell_codec=cc, phi_max=phi_max, signing=self.signing)
        self._decoder = Decoder(dialect, cell_codec=cc, map_size=(cell_frame.width, cell_frame.height),
                                phi_max=phi_max, signing=self.signing)
        self._mission = MissionClient(dialect, sysid, compid, sysid, AUTOPILOT_COMPID)
        self.connected = False
        self.uploads = 0
        """Missions uploaded by :meth:`set_path` (a clear is not counted)."""
        self.position: Cell | None = None
        self.mission_seq: int | None = None
        self.mission_running = False
        self.loaded: list[Cell] = []
        """The cells of the mission this link uploaded (what the vehicle holds)."""
        self.statustext: list[str] = []
        self._last_local: Cell | None = None
        self._patches: dict[int, tuple[SensorPatch, Cell | None, int | None]] = {}
        self._acks: dict[int, int] = {}
        self._target_echo: Cell | None = None
        self._heard_heartbeat = False
        self._last_hb_sent = -1e9
        self._closed = False

    @property
    def rejections(self) -> Counter[str]:
        """Frames from the vehicle dropped, per reason (``unsigned``, ``bad_signature``, ``replay``, ...)."""
        return self._decoder.rejections

    @property
    def accepted(self) -> int:
        """Frames from the vehicle accepted."""
        return self._decoder.accepted

    # -- wire -----------------------------------------------------------------

    def _send(self, msg: Any) -> None:
        if isinstance(msg, StepTick):
            frames = self._codec.encode(msg)
        else:
            frames = [self._codec.encode_mavlink(msg)]
        for f in frames:
            if self.tap is not None:
                self.tap("out", f)
            self.transport.send(f)

    def _heartbeat(self) -> None:
        self._last_hb_sent = self.clock()
        self._send(self.dialect.MAVLink_heartbeat_message(MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID,
                                                          0, 0, 4, 3))

    def _feed(self, data: bytes) -> None:
        if self.tap is not None:
            for f in iter_frames(data):
                self.tap("in", f)
        now = self.clock()
        for m in self._decoder.feed(data):
            self._on_message(m, now)

    def _on_message(self, m: Any, now: float) -> None:
        if isinstance(m, SensorPatch):
            if m.agent == self.agent:
                self._patches[m.step] = (m, self._last_local, self.mission_seq)
            return
        if not hasattr(m, "get_srcSystem") or m.get_srcSystem() != self.sysid \
                or m.get_srcComponent() != AUTOPILOT_COMPID:
            return
        kind = m.get_type()
        if self._mission.state is TransferState.IN_PROGRESS:
            for reply in self._mission.handle(m, now):
                self._send(reply)
        if kind == "HEARTBEAT":
            self._heard_heartbeat = True
        elif kind == "LOCAL_POSITION_NED":
            self._last_local = self._cell_of(m.x, m.y)
        elif kind == "MISSION_CURRENT":
            total = getattr(m, "total", 0)
            loaded = total not in (0, _NO_MISSION)
            self.mission_seq = m.seq if loaded and m.seq < total else None
            self.mission_running = loaded and getattr(m, "mission_state", 0) == MISSION_STATE_ACTIVE
        elif kind == "COMMAND_ACK":
            if getattr(m, "target_system", 0) in (0, self.sysid) and getattr(m, "target_component", 0) in (0, self.compid):
                self._acks[m.command] = m.result
        elif kind == "POSITION_TARGET_LOCAL_NED":
            self._target_echo = self._cell_of(m.x, m.y)
        elif kind == "STATUSTEXT":
            self.statustext.append(m.text if isinstance(m.text, str) else m.text.decode("ascii", "replace"))
            del self.statustext[:-50]

    def _cell_of(self, north: float, east: float) -> Cell | None:
        try:
            return self.frame.local_ned_to_cell(float(north), float(east))
        except ValueError:
            return None

    def _pump(self, done: Callable[[], bool], what: str, resend: Callable[[], None] | None = None,
              timeout_s: float | None = None) -> None:
        """Receive until ``done()``; re-send with ``resend`` every ``retry_s``; VehicleLinkError on timeout."""
        limit = self.timeout_s if timeout_s is None else timeout_s
        start = self.clock()
        deadline = start + limit
        next_resend = start + self.retry_s
        while not done():
            now = self.clock()
            if now >= deadline:
                raise VehicleLinkError(f"vehicle sysid {self.sysid}: no {what} within {limit:g} s")
            # A synchronous (in-process) vehicle needs no keep-alive, and its frames stay deterministic.
            if not self.transport.synchronous and now - self._last_hb_sent >= 1.0:
                self._heartbeat()
            for m in self._mission.poll(now):
                self._send(m)
            wake = min(deadline, next_resend, now + 1.0)
            if self._mission.deadline is not None:
                wake = min(wake, self._mission.deadline)
            data = self.transport.recv(max(0.0, wake - now))
            if data is not None:
                self._feed(data)
                continue
            if self.transport.synchronous:
                raise VehicleLinkError(f"vehicle sysid {self.sysid}: no {what}")
            if resend is not None and self.clock() >= next_resend:
                resend()
                next_resend = self.clock() + self.retry_s

    def _command(self, command: int, *params: float) -> int:
        """COMMAND_LONG ``command`` until its COMMAND_ACK; returns MAV_RESULT."""
        p = list(params) + [0.0] * (7 - len(params))
        self._acks.pop(command, None)
        confirmation = [0]

        def send() -> None:
            self._send(self.dialect.MAVLink_command_long_message(
                self.sysid, AUTOPILOT_COMPID, command, min(confirmation[0], 255), *p))
            confirmation[0] += 1

        send()
        self._pump(lambda: command in self._acks, f"COMMAND_ACK for command {command}", send)
        return self._acks.pop(command)

    # -- VehicleLink ------------------------------------------------------------

    def connect(self, timeout_s: float = 10.0) -> None:
        self._heard_heartbeat = False

        def hello() -> None:
            # Our HEARTBEAT makes us known; asking for the vehicle's saves waiting up to its 1 s period.
            self._heartbeat()
            self._send(self.dialect.MAVLink_command_long_message(
                self.sysid, AUTOPILOT_COMPID, MAV_CMD_REQUEST_MESSAGE, 0, 0.0, 0, 0, 0, 0, 0, 0))

        hello()
        self._pump(lambda: self._heard_heartbeat, "HEARTBEAT from compid 1", hello, timeout_s)
        result = self._command(MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        if result != MAV_RESULT_ACCEPTED:
            raise VehicleLinkError(f"vehicle sysid {self.sysid} refused to arm (MAV_RESULT {result})")
        self.connected = True

    def reboot_vehicle(self) -> None:
        """MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN(1): a simulated vehicle restarts at its start cell, disarmed.

        Then :meth:`connect` again. (Lets tests share one vehicle process.)
        """
        result = self._command(MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1.0)
        if result != MAV_RESULT_ACCEPTED:
            raise VehicleLinkError(f"vehicle sysid {self.sysid} refused to reboot (MAV_RESULT {result})")
        self.connected = self.mission_running = False
        self.loaded, self.mission_seq, self.position = [], None, None
        self._patches.clear()

    def observe(self, step: int) -> VehicleObservation:
        if not 0 <= step <= 0xFFFFFFFF:
            raise ValueError(f"step {step} does not fit FLYSEND_STEP")
        self._patches.pop(step, None)
        tick = StepTick(step)
        self._send(tick)
        self._pump(lambda: step in self._patches, f"observation for step {step}",
                   lambda: self._send(tick))
        patch, pos, seq = self._patches.pop(step)
        for old in [k for k in self._patches if k < step]:
            del self._patches[old]
        if pos is None or not (patch.x0 <= pos[0] < patch.x0 + patch.width
                               and patch.y0 <= pos[1] < patch.y0 + patch.height):
            raise VehicleLinkError(f"vehicle sysid {self.sysid}: step {step} position {pos} is outside "
                                   f"its sensor window at ({patch.x0}, {patch.y0}) {patch.width}x{patch.height}")
        self.position = pos
        return VehicleObservation(step, pos, patch, seq)

    def move(self, cell: Cell) -> bool:
        cell = (int(cell[0]), int(cell[1]))
        if not self.frame.contains(*cell):
            return False
        north, east, _ = self.frame.cell_to_local_ned(*cell)
        msg = self.dialect.MAVLink_set_position_target_local_ned_message(
            0, self.sysid, AUTOPILOT_COMPID, 1, _POSITION_ONLY, north, east, 0.0,
            0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self._target_echo = None
        self._send(msg)
        self._pump(lambda: self._target_echo is not None, "POSITION_TARGET_LOCAL_NED answer",
                   lambda: self._send(msg))
        return self._target_echo == cell

    def set_path(self, cells: list[Cell]) -> None:
        cells = [(int(x), int(y)) for x, y in cells]
        for c in cells:
            if not self.frame.contains(*c):
                raise ValueError(f"set_path: cell {c} is off the {self.frame.width}x{self.frame.height} map")
        cur = self.mission_seq if self.mission_seq is not None else len(self.loaded)
        remaining = self.loaded[cur:]
        if not cells:
            if remaining or self.mission_running:
                self._run_mission_op(self._mission.start_clear(self.clock()), "mission clear")
                self.loaded, self.mission_seq, self.mission_running = [], None, False
            return
        # The loaded mission already continues with these cells (as far as both go, and
        # at least half of them are still loaded): the vehicle flies on, nothing to
        # upload. The caller sets the path every step, so a divergence is caught in time.
        common = min(len(remaining), len(cells))
        if remaining == cells or (2 * common >= len(cells) and remaining[:common] == cells[:common]):
            if not self.mission_running:
                self._start_mission(cur, len(self.loaded) - 1)
            return
        items = []
        for i, (x, y) in enumerate(cells):
            lat, lon = self.frame.cell_to_global_int(x, y)
            items.append(MissionItem.waypoint(i, lat, lon, self.altitude_m, frame=FRAME_GLOBAL_RELATIVE_ALT_INT))
        self._run_mission_op(self._mission.start_upload(items, self.clock()), "mission upload")
        self.uploads += 1
        self.loaded, self.mission_seq, self.mission_running = cells, 0, False
        self._start_mission(0, len(cells) - 1)

    def _run_mission_op(self, first: list[Any], what: str) -> None:
        for m in first:
            self._send(m)
        # The mission client times out on its own (retries included).
        self._pump(lambda: self._mission.state is not TransferState.IN_PROGRESS, f"end of {what}",
                   timeout_s=max(self.timeout_s, 30.0))
        if self._mission.state is not TransferState.DONE:
            raise VehicleLinkError(f"vehicle sysid {self.sysid}: {what} failed: {self._mission.detail}")

    def _start_mission(self, first: int, last: int) -> None:
        result = self._command(MAV_CMD_MISSION_START, float(first), float(last))
        if result != MAV_RESULT_ACCEPTED:
            raise VehicleLinkError(f"vehicle sysid {self.sysid} refused MAV_CMD_MISSION_START (MAV_RESULT {result})")
        self.mission_running = True
        self.mission_seq = first

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.transport.close()


class MavlinkVehicleLink(MavlinkCompanion):
    """The vehicle link to a vehicle process over UDP (``udpout:HOST:PORT`` or ``udpin:HOST:PORT``).

    Always MAVLink 2 (the dialect is a 2.0 build). Loopback only unless
    ``allow_any_interface``.
    """

    def __init__(self, url: str, *, sysid: int, cell_frame: CellFrame, dialect: ModuleType = flysend,
                 allow_any_interface: bool = False, **kw: Any) -> None:
        super().__init__(UdpTransport(url, allow_any_interface=allow_any_interface), sysid=sysid,
                         cell_frame=cell_frame, dialect=dialect, **kw)
        self.url = url
