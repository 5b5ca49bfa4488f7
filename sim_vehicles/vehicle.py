"""A simulated vehicle (UAV or UGV) that speaks standard MAVLink 2, sans-IO.

:class:`SimVehicle` is the autopilot of one simulated vehicle: it holds the
ground truth it senses (:class:`sim_vehicles.world.World`), answers what a
ground station or a companion computer sends (commands, parameters, the
mission microservice, MAVLink FTP, position targets, the flysend lockstep
tick) and produces the periodic telemetry. It never opens a socket or reads a
clock: every call takes ``now`` (seconds, any monotonic origin) and returns
pymavlink message objects of ``dialect``; :class:`VehicleFramer` turns bytes
into those calls and the answers back into MAVLink 2 frames.

Motion is one cell per step: the UAV 8-connected (``World.air_move``), the UGV
4-connected (``World.ground_move``, which refuses obstacles). A step happens
on each ``FLYSEND_STEP(k)`` (lockstep) or, free-running, ``rate_hz * speedup``
times per second of passed-in time.
"""
from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from types import ModuleType
from typing import Any

from protocol.cells import CellCodec
from protocol.codec import Codec, Decoder
from protocol.dialect import flysend
from protocol.geo import CellFrame
from protocol.ids import AUTOPILOT_COMPID, sysid_agent
from protocol.messages import Cell, SensorPatch, StepTick
from protocol.mission import (
    FRAME_GLOBAL,
    FRAME_GLOBAL_INT,
    FRAME_GLOBAL_RELATIVE_ALT,
    FRAME_GLOBAL_RELATIVE_ALT_INT,
    FRAME_LOCAL_NED,
    MISSION_TYPE_MISSION,
    MissionItem,
    MissionServer,
)
from protocol.signing import SigningConfig, timestamp_from_seconds
from sim_vehicles.world import World

# common.xml constants used below (the dialect module holds them too; named
# here so the code reads without a lookup).
MAV_TYPE_GENERIC = 0
MAV_TYPE_QUADROTOR = 2
MAV_TYPE_GROUND_ROVER = 10
MAV_AUTOPILOT_GENERIC = 0
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_AUTO_ENABLED = 4
MAV_MODE_FLAG_GUIDED_ENABLED = 8
MAV_MODE_FLAG_SAFETY_ARMED = 128

MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MAV_RESULT_FAILED = 4

MAV_SEVERITY_WARNING = 4
MAV_SEVERITY_INFO = 6

MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_DO_SET_MISSION_CURRENT = 224
MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN = 246
MAV_CMD_MISSION_START = 300
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_GET_MESSAGE_INTERVAL = 510
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520

# PX4 custom (main, sub) modes, which MAVSDK uses for any autopilot it does not know.
PX4_AUTO_MISSION = (4.0, 4.0)
PX4_AUTO_LOITER = (4.0, 3.0)

# NAV commands whose x/y is a position to go to (the rest are passed in place).
POSITIONAL_COMMANDS = frozenset({16, 17, 18, 19, 21, 22, 31, 82})

MISSION_STATE_NO_MISSION = 1
MISSION_STATE_NOT_STARTED = 2
MISSION_STATE_ACTIVE = 3
MISSION_STATE_PAUSED = 4
MISSION_STATE_COMPLETE = 5

# MAV_PROTOCOL_CAPABILITY
CAP_MISSION_INT = 4
CAP_COMMAND_INT = 8
CAP_SET_POSITION_TARGET_LOCAL_NED = 128
CAP_MAVLINK2 = 8192

MSG_HEARTBEAT = 0
MSG_SYS_STATUS = 1
MSG_LOCAL_POSITION_NED = 32
MSG_GLOBAL_POSITION_INT = 33
MSG_MISSION_CURRENT = 42
MSG_POSITION_TARGET_LOCAL_NED = 85
MSG_AUTOPILOT_VERSION = 148
MSG_EXTENDED_SYS_STATE = 245
MSG_HOME_POSITION = 242

# Periodic telemetry: message id -> default interval (s) of passed-in time.
DEFAULT_INTERVALS = {
    MSG_HEARTBEAT: 1.0,
    MSG_SYS_STATUS: 1.0,
    MSG_LOCAL_POSITION_NED: 0.25,
    MSG_GLOBAL_POSITION_INT: 0.25,
    MSG_MISSION_CURRENT: 1.0,
    MSG_EXTENDED_SYS_STATE: 1.0,
}

# SET_POSITION_TARGET_LOCAL_NED type_mask bits 0..2 ignore x, y, z.
_IGNORE_POSITION = 0b111
MAV_FRAME_LOCAL_OFFSET_NED = 7

# MAVLink FTP opcodes (https://mavlink.io/en/services/ftp.html)
FTP_TERMINATE_SESSION = 1
FTP_RESET_SESSIONS = 2
FTP_ACK = 128
FTP_NAK = 129
FTP_ERR_FILE_NOT_FOUND = 10
FTP_ERR_UNKNOWN_COMMAND = 7
_FTP_OPEN_LIKE = frozenset({3, 4, 5, 6, 11, 12, 13, 14, 15})  # list dir, open, read, create, ...

# Messages every peer should see (the rest answer the peer that asked).
BROADCAST_TYPES = frozenset({
    "HEARTBEAT", "SYS_STATUS", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "MISSION_CURRENT",
    "MISSION_ITEM_REACHED", "FLYSEND_SENSOR_PATCH", "STATUSTEXT", "EXTENDED_SYS_STATE",
})

_RESULT_NAMES = {MAV_RESULT_TEMPORARILY_REJECTED: "command_temporarily_rejected", MAV_RESULT_DENIED: "command_denied",
                 MAV_RESULT_UNSUPPORTED: "command_unsupported", MAV_RESULT_FAILED: "command_failed"}

FIRMWARE_VERSION = (0 << 24) | (1 << 16) | (0 << 8) | 255  # 0.1.0 release


@dataclass
class _Param:
    name: str
    value: float
    type: int  # MAV_PARAM_TYPE


def step_towards(pos: Cell, target: Cell, diagonal: bool) -> Cell:
    """The next cell from ``pos`` towards ``target``: diagonal first (UAV), or x then y (UGV)."""
    dx = (target[0] > pos[0]) - (target[0] < pos[0])
    dy = (target[1] > pos[1]) - (target[1] < pos[1])
    if diagonal:
        return pos[0] + dx, pos[1] + dy
    if dx:
        return pos[0] + dx, pos[1]
    return pos[0], pos[1] + dy


class SimVehicle:
    """One simulated autopilot (compid 1 of system ``sysid``).

    ``handle(msg, now)`` answers one received pymavlink message, ``poll(now)``
    produces the telemetry due (and, free-running, the motion due), and
    ``step(k, now)`` is the lockstep tick. Every call returns the messages to
    send; those named in :data:`BROADCAST_TYPES` are meant for every peer.
    """

    def __init__(self, kind: str, sysid: int, world: World, start: Cell, n_sense: int,
                 cell_frame: CellFrame, dialect: ModuleType = flysend, *,
                 agent: int | None = None, lockstep: bool = True, rate_hz: float = 1.0,
                 speedup: float = 1.0, altitude_m: float = 10.0, phi_max: int = 100) -> None:
        if kind not in ("uav", "ugv"):
            raise ValueError(f"vehicle kind must be 'uav' or 'ugv', got {kind!r}")
        if (cell_frame.width, cell_frame.height) != (world.width, world.height):
            raise ValueError(f"cell frame {cell_frame.width}x{cell_frame.height} does not match the "
                             f"{world.width}x{world.height} world")
        if not world.inside(start):
            raise ValueError(f"start cell {start} is off the {world.width}x{world.height} map")
        if kind == "ugv" and not world.traversable(start):
            raise ValueError(f"UGV start cell {start} is an obstacle")
        if not (rate_hz > 0 and speedup > 0):
            raise ValueError("rate_hz and speedup must be > 0")
        self.kind = kind
        self.sysid = sysid
        self.world = world
        self.start: Cell = (int(start[0]), int(start[1]))
        self.pos: Cell = self.start
        self.n_sense = n_sense
        self.frame = cell_frame
        self.d = dialect
        self.agent = sysid_agent(sysid) if agent is None else agent
        self.lockstep = lockstep
        self.steps_per_s = rate_hz * speedup
        self.altitude_m = altitude_m
        self.phi_max = phi_max
        # Read-only parameters: enough for a GCS's parameter download to finish.
        self.refusals: Counter[str] = Counter()
        """Well-formed messages the vehicle refused, per reason (kept across a reboot)."""
        self._params = [
            _Param("SYSID_THISMAV", float(sysid), 6),      # MAV_PARAM_TYPE_INT32
            _Param("FLYSEND_N_SENSE", float(n_sense), 6),
            _Param("FLYSEND_CELL_M", float(cell_frame.resolution_m), 9),  # REAL32
        ]
        self._init_state()

    def _init_state(self) -> None:
        """The state at power-on (also after MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN)."""
        dialect, sysid, world = self.d, self.sysid, self.world
        self.pos = self.start
        self.armed = False
        self.mission = MissionServer(dialect, sysid, AUTOPILOT_COMPID,
                                     accepted_frames={FRAME_GLOBAL, FRAME_GLOBAL_INT, FRAME_GLOBAL_RELATIVE_ALT,
                                                      FRAME_GLOBAL_RELATIVE_ALT_INT, FRAME_LOCAL_NED, 2},
                                     on_new_mission=self._on_new_mission)
        self.mission_running = False
        self.mission_finished = False
        self._mission_started = False
        self.guided_target: Cell | None = None
        """UAV: the cell of a SET_POSITION_TARGET (flown to, then held). UGV: the commanded cell."""
        self.last_step: int | None = None
        self.ticks = 0
        self.uploads = 0
        self._last_obs: list[Any] = []
        self._codec = Codec(dialect, sysid, AUTOPILOT_COMPID,
                            cell_codec=CellCodec.for_map(world.width, world.height, self.phi_max),
                            phi_max=self.phi_max)
        self._boot: float | None = None
        self._free_start: float | None = None
        self._intervals = dict(DEFAULT_INTERVALS)
        self._next_due: dict[int, float] = {}

    # -- small helpers ----------------------------------------------------------

    def _ms(self, now: float) -> int:
        if self._boot is None:
            self._boot = now
        return max(0, int((now - self._boot) * 1000)) & 0xFFFFFFFF

    def _text(self, severity: int, text: str) -> Any:
        return self.d.MAVLink_statustext_message(severity, text[:50].encode("ascii", "replace"))

    @property
    def _down(self) -> float:
        return -self.altitude_m if (self.kind == "uav" and self.armed) else 0.0

    def _mission_items(self) -> list[MissionItem]:
        return self.mission.items(MISSION_TYPE_MISSION)

    def item_cell(self, item: MissionItem) -> Cell | None:
        """The cell that contains a mission item's position (clamped onto the map); None if it has none."""
        if item.command not in POSITIONAL_COMMANDS:
            return None
        if item.frame in (FRAME_GLOBAL, FRAME_GLOBAL_INT, FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_RELATIVE_ALT_INT):
            if item.x == 0 and item.y == 0:
                return None  # 0, 0: "here" (as for a takeoff without a position)
            north, east = self.frame.global_to_local_ned(item.x / 1e7, item.y / 1e7)
        elif item.frame == FRAME_LOCAL_NED:
            north, east = item.x / 1e4, item.y / 1e4
        else:
            return None
        return self._clamped_cell(north, east)

    def _clamped_cell(self, north: float, east: float) -> Cell:
        ox, oy = self.frame.origin_xy
        r = self.frame.resolution_m
        x = min(max(math.floor((east - ox) / r), 0), self.frame.width - 1)
        y = min(max(math.floor((north - oy) / r), 0), self.frame.height - 1)
        return x, y

    # -- telemetry --------------------------------------------------------------

    def heartbeat(self) -> Any:
        base = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= MAV_MODE_FLAG_SAFETY_ARMED
        if self.mission_running:
            base |= MAV_MODE_FLAG_AUTO_ENABLED
        elif self.guided_target is not None or self.lockstep:
            base |= MAV_MODE_FLAG_GUIDED_ENABLED
        mav_type = MAV_TYPE_QUADROTOR if self.kind == "uav" else MAV_TYPE_GROUND_ROVER
        state = MAV_STATE_ACTIVE if self.armed else MAV_STATE_STANDBY
        main, sub = PX4_AUTO_MISSION if self.mission_running else PX4_AUTO_LOITER
        custom = (int(main) << 16) | (int(sub) << 24)
        return self.d.MAVLink_heartbeat_message(mav_type, MAV_AUTOPILOT_GENERIC, base, custom, state, 3)

    def sys_status(self) -> Any:
        sensors = 0x1 | 0x2 | 0x20 | 0x8000  # gyro, accel, GPS, motor outputs
        return self.d.MAVLink_sys_status_message(sensors, sensors, sensors, 0, 12600, -1, -1, 0, 0, 0, 0, 0, 0)

    def local_position(self, now: float) -> Any:
        north, east, down = self.frame.cell_to_local_ned(*self.pos, down=self._down)
        return self.d.MAVLink_local_position_ned_message(self._ms(now), north, east, down, 0.0, 0.0, 0.0)

    def global_position(self, now: float) -> Any:
        lat, lon = self.frame.cell_to_global_int(*self.pos)
        alt_mm = round(self.frame.alt_amsl(self._down) * 1000)
        return self.d.MAVLink_global_position_int_message(self._ms(now), lat, lon, alt_mm,
                                                          round(-self._down * 1000), 0, 0, 0, 65535)

    def home_position(self, now: float) -> Any:
        lat, lon = round(self.frame.home_lat_deg * 1e7), round(self.frame.home_lon_deg * 1e7)
        return self.d.MAVLink_home_position_message(lat, lon, round(self.frame.home_alt_m * 1000),
                                                    0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                                    int(max(0.0, now - (self._boot or now)) * 1e6))

    def autopilot_version(self) -> Any:
        caps = CAP_MISSION_INT | CAP_COMMAND_INT | CAP_SET_POSITION_TARGET_LOCAL_NED | CAP_MAVLINK2
        return self.d.MAVLink_autopilot_version_message(caps, FIRMWARE_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                                        0, 0, self.sysid)

    def extended_sys_state(self) -> Any:
        landed = 2 if (self.kind == "uav" and self.armed) else 1  # IN_AIR / ON_GROUND
        return self.d.MAVLink_extended_sys_state_message(0, landed)

    def mission_current(self) -> Any:
        items = self._mission_items()
        if not items:
            return self.mission.mission_current()
        if self.mission_finished:
            return self.mission.mission_current(MISSION_STATE_COMPLETE, seq=len(items))
        state = MISSION_STATE_ACTIVE if self.mission_running else (
            MISSION_STATE_PAUSED if self._mission_started else MISSION_STATE_NOT_STARTED)
        return self.mission.mission_current(state)

    def position_target(self, now: float, cell: Cell) -> Any:
        north, east, down = self.frame.cell_to_local_ned(*cell, down=self._down)
        return self.d.MAVLink_position_target_local_ned_message(
            self._ms(now), FRAME_LOCAL_NED, 0b110111111000, north, east, down, 0, 0, 0, 0, 0, 0, 0, 0)

    def _message(self, msgid: int, now: float) -> Any | None:
        builders = {
            MSG_HEARTBEAT: self.heartbeat,
            MSG_SYS_STATUS: self.sys_status,
            MSG_LOCAL_POSITION_NED: lambda: self.local_position(now),
            MSG_GLOBAL_POSITION_INT: lambda: self.global_position(now),
            MSG_MISSION_CURRENT: self.mission_current,
            MSG_HOME_POSITION: lambda: self.home_position(now),
            MSG_AUTOPILOT_VERSION: self.autopilot_version,
            MSG_EXTENDED_SYS_STATE: self.extended_sys_state,
        }
        b = builders.get(msgid)
        return None if b is None else b()

    # -- entry points -----------------------------------------------------------

    def poll(self, now: float) -> list[Any]:
        """Telemetry due at ``now``, mission retries, and (free-running) the motion due."""
        self._ms(now)
        out: list[Any] = self.mission.poll(now)
        if not self.lockstep:
            if self._free_start is None:
                self._free_start = now
            due = math.floor((now - self._free_start) * self.steps_per_s)
            while self.ticks < due:
                out += self._tick(self.ticks, now)
        for msgid, interval in self._intervals.items():
            if interval <= 0:
                continue
            if now >= self._next_due.get(msgid, -math.inf):
                self._next_due[msgid] = now + interval
                out.append(self._message(msgid, now))
        return out

    def step(self, k: int, now: float) -> list[Any]:
        """The lockstep tick ``k``: apply the pending motion, sense, report.

        A repeated ``k`` (a companion's retry) re-sends the same report without
        moving; an older ``k`` is ignored.
        """
        if self.last_step is not None and k <= self.last_step:
            if k < self.last_step:
                self.refusals["old_step"] += 1
                return []
            return list(self._last_obs)
        return self._tick(k, now)

    def _tick(self, k: int, now: float) -> list[Any]:
        out = self._motion(now)
        self.ticks += 1
        self.last_step = k
        patch = self.sense(k)
        obs = [self.mission_current(), self.local_position(now), self.global_position(now)]
        obs += self._codec.to_mavlink(patch)
        self._last_obs = obs
        return out + obs

    def sense(self, k: int) -> SensorPatch:
        """The n x n window around the vehicle's cell (ground truth)."""
        return self.world.sense(self.agent, k, self.pos, self.n_sense)

    # -- motion -----------------------------------------------------------------

    def _move_one(self, target: Cell) -> bool:
        """One cell towards ``target``; False if the world refuses it (UGV: obstacle)."""
        if target == self.pos:
            return True
        nxt = step_towards(self.pos, target, diagonal=self.kind == "uav")
        new, ok = (self.world.air_move if self.kind == "uav" else self.world.ground_move)(self.pos, nxt)
        self.pos = new
        return ok

    def _motion(self, now: float) -> list[Any]:
        out: list[Any] = []
        if self.guided_target is not None:
            target = self.guided_target
            if not self._move_one(target):
                out.append(self._text(MAV_SEVERITY_WARNING, f"blocked at cell {self._user(target)}"))
                self.guided_target = None
            elif self.pos == target or self.kind == "ugv":
                self.guided_target = None
            return out
        if not self.mission_running:
            return out
        items = self._mission_items()
        seq = self.mission.current_seq
        # Items without a position are passed in place.
        while seq < len(items) and self.item_cell(items[seq]) is None:
            out.append(self.mission.item_reached(seq))
            seq += 1
        if seq < len(items):
            target = self.item_cell(items[seq])
            assert target is not None
            if not self._move_one(target):
                self.mission_running = False
                out.append(self._text(MAV_SEVERITY_WARNING, f"mission paused: cell {self._user(target)} blocked"))
            elif self.pos == target:
                out.append(self.mission.item_reached(seq))
                seq += 1
        if seq >= len(items):
            self.mission_running = False
            self.mission_finished = True
            self.mission.current_seq = max(len(items) - 1, 0)
        else:
            self.mission.current_seq = seq
        return out

    @staticmethod
    def _user(cell: Cell) -> str:
        # Text for people uses the paper's 1-indexed cells.
        return f"({cell[0] + 1}, {cell[1] + 1})"

    def _on_new_mission(self, mission_type: int, items: list[MissionItem]) -> None:
        if mission_type == MISSION_TYPE_MISSION:
            self.uploads += bool(items)
            self.mission_running = False
            self.mission_finished = False
            self._mission_started = False

    # -- incoming ---------------------------------------------------------------

    def _for_me(self, msg: Any) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.sysid) and tc in (0, AUTOPILOT_COMPID)

    def handle(self, msg: Any, now: float) -> list[Any]:
        """Answer one received message."""
        self._ms(now)
        kind = msg.get_type()
        if msg.get_srcSystem() == self.sysid and msg.get_srcComponent() == AUTOPILOT_COMPID:
            return []  # our own frames echoed back
        out = self.mission.handle(msg, now)
        if kind.startswith("MISSION_"):
            if kind == "MISSION_SET_CURRENT" and self._for_me(msg):
                self.mission_finished = False
            return out
        if kind == "FLYSEND_STEP":
            return out + self.step(msg.step, now)
        if not self._for_me(msg):
            self.refusals["other_target"] += 1
            return out
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            return out + self._command(msg, now)
        if kind == "SET_POSITION_TARGET_LOCAL_NED":
            return out + self._position_target(msg, now)
        if kind == "PARAM_REQUEST_LIST":
            return out + [self._param_value(i) for i in range(len(self._params))]
        if kind == "PARAM_REQUEST_READ":
            return out + self._param_read(msg)
        if kind == "PARAM_SET":
            return out + self._param_set(msg)
        if kind == "FILE_TRANSFER_PROTOCOL":
            return out + self._ftp(msg)
        if kind == "TIMESYNC" and msg.tc1 == 0:
            return out + [self.d.MAVLink_timesync_message(int(now * 1e9), msg.ts1)]
        return out

    def _ack(self, msg: Any, command: int, result: int) -> Any:
        if result != MAV_RESULT_ACCEPTED:
            self.refusals[_RESULT_NAMES.get(result, "command_refused")] += 1
        return self.d.MAVLink_command_ack_message(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())

    def _command(self, msg: Any, now: float) -> list[Any]:
        cmd = msg.command
        p = [msg.param1, msg.param2, msg.param3, msg.param4]
        ack = lambda r: [self._ack(msg, cmd, r)]  # noqa: E731
        if cmd == MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] not in (0.0, 1.0):  # NaN or junk must not disarm a flying vehicle
                return ack(MAV_RESULT_DENIED)
            arm = p[0] == 1.0
            if not arm:
                self.mission_running = False
                self.guided_target = None
            self.armed = arm
            return ack(MAV_RESULT_ACCEPTED) + [self.heartbeat()]
        if cmd == MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            if p[0] != 1:
                return ack(MAV_RESULT_UNSUPPORTED)
            # A reboot of the (simulated) autopilot: back to the power-on state at the start cell.
            self._init_state()
            return ack(MAV_RESULT_ACCEPTED)
        if cmd == MAV_CMD_MISSION_START:
            return self._mission_start(msg, int(p[0]) if math.isfinite(p[0]) else 0, ack)
        if cmd == MAV_CMD_DO_SET_MODE:
            # Base mode AUTO, or PX4's custom AUTO/MISSION (what MAVSDK sends to a
            # generic autopilot), = fly the mission; any other mode = hold.
            base = int(p[0]) if math.isfinite(p[0]) else 0
            px4_mission = bool(base & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) and (p[1], p[2]) == PX4_AUTO_MISSION
            if base & MAV_MODE_FLAG_AUTO_ENABLED or px4_mission:
                return self._mission_start(msg, 0 if self.mission_finished else self.mission.current_seq, ack)
            self.mission_running = False
            return ack(MAV_RESULT_ACCEPTED)
        if cmd == MAV_CMD_DO_SET_MISSION_CURRENT:
            seq = int(p[0]) if math.isfinite(p[0]) else -1
            if not self.mission.set_current(seq):
                return ack(MAV_RESULT_DENIED) + [self._text(MAV_SEVERITY_WARNING, f"no mission item {seq}")]
            self.mission_finished = False
            return ack(MAV_RESULT_ACCEPTED) + [self.mission_current()]
        if cmd == MAV_CMD_REQUEST_MESSAGE:
            m = self._message(int(p[0]), now) if math.isfinite(p[0]) else None
            return ack(MAV_RESULT_DENIED) if m is None else ack(MAV_RESULT_ACCEPTED) + [m]
        if cmd == MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return ack(MAV_RESULT_ACCEPTED) + [self.autopilot_version()]
        # MESSAGE_INTERVAL's field ranges (the comparisons are also False for NaN).
        if cmd in (MAV_CMD_SET_MESSAGE_INTERVAL, MAV_CMD_GET_MESSAGE_INTERVAL) and not 0 <= p[0] <= 0xFFFF:
            return ack(MAV_RESULT_DENIED)
        if cmd == MAV_CMD_SET_MESSAGE_INTERVAL and not -1 <= p[1] <= 0x7FFFFFFF:
            return ack(MAV_RESULT_DENIED)
        if cmd == MAV_CMD_SET_MESSAGE_INTERVAL:
            msgid, interval_us = int(p[0]), p[1]
            if self._message(msgid, now) is None or msgid in (MSG_HOME_POSITION, MSG_AUTOPILOT_VERSION):
                return ack(MAV_RESULT_DENIED)
            if interval_us == 0:
                self._intervals[msgid] = DEFAULT_INTERVALS.get(msgid, 0.0)
            else:
                self._intervals[msgid] = -1.0 if interval_us < 0 else interval_us / 1e6
            self._next_due.pop(msgid, None)
            return ack(MAV_RESULT_ACCEPTED)
        if cmd == MAV_CMD_GET_MESSAGE_INTERVAL:
            msgid = int(p[0])
            iv = self._intervals.get(msgid, 0.0)
            us = -1 if iv < 0 else (0 if iv == 0 else round(iv * 1e6))
            return ack(MAV_RESULT_ACCEPTED) + [self.d.MAVLink_message_interval_message(msgid, us)]
        return ack(MAV_RESULT_UNSUPPORTED)

    def _mission_start(self, msg: Any, first: int, ack) -> list[Any]:
        items = self._mission_items()
        if not items:
            return ack(MAV_RESULT_DENIED) + [self._text(MAV_SEVERITY_WARNING, "mission start: no mission")]
        if not self.armed:
            return ack(MAV_RESULT_TEMPORARILY_REJECTED) + [self._text(MAV_SEVERITY_WARNING, "mission start: arm first")]
        if not 0 <= first < len(items):
            first = 0
        self.mission.set_current(first)
        self.mission_running = True
        self._mission_started = True
        self.mission_finished = False
        self.guided_target = None
        return ack(MAV_RESULT_ACCEPTED) + [self.mission_current()]

    def _position_target(self, msg: Any, now: float) -> list[Any]:
        out = self._position_target_answer(msg, now)
        if out[0].get_type() == "STATUSTEXT":
            self.refusals["position_target"] += 1
        return out

    def _position_target_answer(self, msg: Any, now: float) -> list[Any]:
        if msg.type_mask & _IGNORE_POSITION or msg.coordinate_frame not in (FRAME_LOCAL_NED, MAV_FRAME_LOCAL_OFFSET_NED):
            return [self._text(MAV_SEVERITY_WARNING, "position target: need a LOCAL_NED position")]
        north, east = float(msg.x), float(msg.y)
        if msg.coordinate_frame == MAV_FRAME_LOCAL_OFFSET_NED:
            n0, e0, _ = self.frame.cell_to_local_ned(*self.pos)
            north, east = north + n0, east + e0
        try:
            target = self.frame.local_ned_to_cell(north, east)
        except ValueError:
            return [self._text(MAV_SEVERITY_WARNING, f"refused target off the map (N {north:.1f}, E {east:.1f})"),
                    self.position_target(now, self.pos)]
        refusal = self.check_move(target)
        if refusal is not None:
            self.guided_target = None
            return [self._text(MAV_SEVERITY_WARNING, refusal), self.position_target(now, self.pos)]
        self.mission_running = False
        self.guided_target = None if target == self.pos else target
        return [self.position_target(now, target)]

    def check_move(self, target: Cell) -> str | None:
        """Why this vehicle refuses a commanded move to ``target`` now (None: accepted).

        The UAV flies to any cell of the map; the UGV moves one 4-connected
        cell per step and never into an obstacle. A "move" to its own cell is
        a hold, which both accept.
        """
        if self.kind == "uav" or target == self.pos:
            return None
        c = self._user(target)
        if abs(target[0] - self.pos[0]) + abs(target[1] - self.pos[1]) != 1:
            return f"refused move to cell {c}: not a neighbour"
        if not self.world.traversable(target):
            return f"refused move to cell {c}: obstacle"
        return None

    # -- parameters, FTP ----------------------------------------------------------

    def _param_value(self, i: int) -> Any:
        p = self._params[i]
        return self.d.MAVLink_param_value_message(p.name.encode("ascii"), p.value, p.type, len(self._params), i)

    def _param_index(self, name: Any) -> int | None:
        name = name.decode("ascii", "replace") if isinstance(name, bytes) else str(name)
        name = name.rstrip("\0")
        for i, p in enumerate(self._params):
            if p.name == name:
                return i
        return None

    def _param_read(self, msg: Any) -> list[Any]:
        i = msg.param_index if msg.param_index >= 0 else self._param_index(msg.param_id)
        if i is None or not 0 <= i < len(self._params):
            return []
        return [self._param_value(i)]

    def _param_set(self, msg: Any) -> list[Any]:
        # Read-only parameters: answer with the value kept (the protocol's "rejected" reply).
        i = self._param_index(msg.param_id)
        return [] if i is None else [self._param_value(i)]

    def _ftp(self, msg: Any) -> list[Any]:
        payload = list(msg.payload)
        seq = payload[0] | (payload[1] << 8)
        session, opcode = payload[2], payload[3]
        if opcode in (FTP_TERMINATE_SESSION, FTP_RESET_SESSIONS):
            reply, data = FTP_ACK, []
        else:
            reply = FTP_NAK
            data = [FTP_ERR_FILE_NOT_FOUND if opcode in _FTP_OPEN_LIKE else FTP_ERR_UNKNOWN_COMMAND]
        nseq = (seq + 1) & 0xFFFF
        out = [nseq & 0xFF, nseq >> 8, session, reply, len(data), opcode, 0, 0, 0, 0, 0, 0] + data
        out += [0] * (251 - len(out))
        return [self.d.MAVLink_file_transfer_protocol_message(0, msg.get_srcSystem(), msg.get_srcComponent(), out)]


class VehicleFramer:
    """Bytes in, frames out for one :class:`SimVehicle` (MAVLink 2, compid 1).

    ``feed(data, now)`` parses one datagram and returns ``(frame, broadcast)``
    pairs; ``poll(now)`` the frames of the telemetry due (all broadcast).

    Every received byte goes through a :class:`protocol.codec.Decoder` first:
    malformed frames, MAVLink 1, unknown ids, hostile field values of the
    flysend messages and (with ``signing_key``) unsigned, wrongly signed and
    replayed frames are dropped before the vehicle sees them, counted in
    :attr:`rejections`. With a key everything sent is signed too. Signing
    timestamps follow the passed-in ``now``: ``now + signing_offset_s``
    seconds since the MAVLink signing epoch (2015-01-01 UTC), so a process
    whose ``now`` is ``time.monotonic()`` passes
    ``protocol.mavlink_link.signing_offset(time.time(), time.monotonic())``.
    """

    def __init__(self, vehicle: SimVehicle, *, signing_key: bytes | None = None, signing_link_id: int = 0,
                 signing_offset_s: float = 0.0,
                 on_reject: Callable[[str, bytes], None] | None = None) -> None:
        self.vehicle = vehicle
        d = vehicle.d
        self._now = 0.0
        self.signing = None if signing_key is None else SigningConfig(
            bytes(signing_key), signing_link_id,
            lambda: timestamp_from_seconds(max(0.0, self._now + signing_offset_s)))
        cc = CellCodec.for_map(vehicle.world.width, vehicle.world.height, vehicle.phi_max)
        self._out = Codec(d, vehicle.sysid, AUTOPILOT_COMPID, cell_codec=cc, signing=self.signing,
                          phi_max=vehicle.phi_max)
        self.decoder = Decoder(d, cell_codec=cc, map_size=(vehicle.world.width, vehicle.world.height),
                               signing=self.signing, phi_max=vehicle.phi_max, on_reject=on_reject)
        self.ignored = 0
        """Accepted flysend values the vehicle has no use for (path requests, map cells, ...)."""

    @property
    def rejections(self) -> Counter[str]:
        """Frames dropped before the vehicle, per reason (``protocol.codec.REJECTION_REASONS``)."""
        return self.decoder.rejections

    def counters(self) -> dict[str, Any]:
        """What the link did: frames accepted, rejected per reason, refused by the vehicle per reason."""
        return {"accepted": self.decoder.accepted, "rejected": dict(sorted(self.rejections.items())),
                "refused": dict(sorted(self.vehicle.refusals.items())), "ignored": self.ignored}

    def pack(self, msg: Any) -> bytes:
        return self._out.encode_mavlink(msg)

    def _frames(self, msgs: Iterable[Any]) -> list[tuple[bytes, bool]]:
        return [(self.pack(m), m.get_type() in BROADCAST_TYPES) for m in msgs]

    def parse(self, data: bytes, now: float | None = None) -> list[Any]:
        """The messages for the vehicle in one datagram (FLYSEND_STEP as :class:`StepTick`)."""
        if now is not None:
            self._now = now
        d = self.vehicle.d
        out = []
        for v in self.decoder.feed(data):
            if isinstance(v, StepTick):
                # The decoder hands the tick over as a value; the vehicle takes the message.
                out.append(d.MAVLink_flysend_step_message(v.step, int(v.state)))
            elif isinstance(v, d.MAVLink_message):
                out.append(v)
            else:
                self.ignored += 1
        return out

    def feed(self, data: bytes, now: float) -> list[tuple[bytes, bool]]:
        out: list[tuple[bytes, bool]] = []
        for m in self.parse(data, now):
            out += self._frames(self.vehicle.handle(m, now))
        return out

    def poll(self, now: float) -> list[bytes]:
        self._now = now
        return [f for f, _ in self._frames(self.vehicle.poll(now))]
