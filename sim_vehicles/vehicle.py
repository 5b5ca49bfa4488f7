"""A simulated vehicle (UAV or UGV) that speaks standard MAVLink 2, sans-IO.

:class:`SimVehicle` is the autopilot of one simulated vehicle: it holds the
ground truth it senses (:class:`sim_vehicles.world.World`), answers what a
ground station or a companion computer sends (commands, parameters, the
mission microservice, MAVLink FTP, position targets, the flysend lockstep
tick) and produces the periodic telemetry. It never opens a socket or reads a
clock: every call takes ``now`` (seconds, any monotonic origin) and returns
pymavlink message objects of ``dialect``; :class:`VehicleFramer` turns bytes
into those calls and the answers back into MAVLink 2 frames.

To a ground station it is a PX4 multicopter (UAV) or PX4 rover (UGV): PX4's
heartbeat, custom modes, commands, stream rates, parameter names and bytewise
parameter encoding (docs/hil.md, "Ground stations", lists where it is not).

Motion is one cell per step: the UAV 8-connected (``World.air_move``), the UGV
4-connected (``World.ground_move``, which refuses obstacles). A step happens
on each ``FLYSEND_STEP(k)`` (lockstep) or, free-running, ``rate_hz * speedup``
times per second of passed-in time.
"""
from __future__ import annotations

import math
import struct
from collections import Counter, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from types import ModuleType
from typing import Any

from pymavlink.dialects.v20 import common as _mavcommon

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
MAV_AUTOPILOT_PX4 = 12
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_AUTO_ENABLED = 4
MAV_MODE_FLAG_GUIDED_ENABLED = 8
MAV_MODE_FLAG_STABILIZE_ENABLED = 16
MAV_MODE_FLAG_MANUAL_INPUT_ENABLED = 64
MAV_MODE_FLAG_SAFETY_ARMED = 128

MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MAV_RESULT_FAILED = 4

MAV_SEVERITY_CRITICAL = 2
MAV_SEVERITY_WARNING = 4
MAV_SEVERITY_INFO = 6

MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_DO_REPOSITION = 192
MAV_CMD_DO_SET_MISSION_CURRENT = 224
MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN = 246
MAV_CMD_MISSION_START = 300
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_GET_MESSAGE_INTERVAL = 510
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_REQUEST_PROTOCOL_VERSION = 519
MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
MAV_DO_REPOSITION_FLAGS_CHANGE_MODE = 1
MAX_ALT_M = 10000.0
"""The highest altitude above home a command may ask for (beyond: DENIED / refused; a mission item's is clamped)."""
FORCE_DISARM_MAGIC = 21196
"""param2 of MAV_CMD_COMPONENT_ARM_DISARM that forces a disarm in the air (PX4, ArduPilot)."""

# PX4's custom mode: main_mode in bits 16..23, sub_mode in bits 24..31
# (src/modules/commander/px4_custom_mode.h).
PX4_MAIN_MANUAL, PX4_MAIN_ALTCTL, PX4_MAIN_POSCTL, PX4_MAIN_AUTO = 1, 2, 3, 4
PX4_MAIN_ACRO, PX4_MAIN_OFFBOARD, PX4_MAIN_STABILIZED, PX4_MAIN_RATTITUDE = 5, 6, 7, 8
PX4_SUB_READY, PX4_SUB_TAKEOFF, PX4_SUB_LOITER, PX4_SUB_MISSION, PX4_SUB_RTL, PX4_SUB_LAND = 1, 2, 3, 4, 5, 6
PX4_MODES = {
    "MISSION": (PX4_MAIN_AUTO, PX4_SUB_MISSION),
    "LOITER": (PX4_MAIN_AUTO, PX4_SUB_LOITER),   # "Hold" in QGroundControl and MAVSDK
    "RTL": (PX4_MAIN_AUTO, PX4_SUB_RTL),
    "LAND": (PX4_MAIN_AUTO, PX4_SUB_LAND),
    "TAKEOFF": (PX4_MAIN_AUTO, PX4_SUB_TAKEOFF),
    "OFFBOARD": (PX4_MAIN_OFFBOARD, 0),
}
VEHICLE_MODES = {"uav": frozenset(PX4_MODES), "ugv": frozenset({"MISSION", "LOITER", "RTL", "OFFBOARD"})}
"""The modes each vehicle flies (PX4 rover: Mission, Hold, Return, Offboard)."""
_MANUAL_MAIN_MODES = {PX4_MAIN_MANUAL: "MANUAL", PX4_MAIN_ALTCTL: "ALTCTL", PX4_MAIN_POSCTL: "POSCTL",
                      PX4_MAIN_ACRO: "ACRO", PX4_MAIN_STABILIZED: "STABILIZED", PX4_MAIN_RATTITUDE: "RATTITUDE"}
_AUTO_SUB_MODES = {0: "MISSION", PX4_SUB_TAKEOFF: "TAKEOFF", PX4_SUB_LOITER: "LOITER", PX4_SUB_MISSION: "MISSION",
                   PX4_SUB_RTL: "RTL", PX4_SUB_LAND: "LAND"}

# Kept for readers of the old names.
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
CAP_MISSION_FLOAT = 1
CAP_MISSION_INT = 4
CAP_COMMAND_INT = 8
CAP_PARAM_ENCODE_BYTEWISE = 16
CAP_SET_POSITION_TARGET_LOCAL_NED = 128
CAP_MAVLINK2 = 8192

MAV_LANDED_STATE_ON_GROUND, MAV_LANDED_STATE_IN_AIR = 1, 2
MAV_LANDED_STATE_TAKEOFF, MAV_LANDED_STATE_LANDING = 3, 4

MSG_HEARTBEAT = 0
MSG_SYS_STATUS = 1
MSG_GPS_RAW_INT = 24
MSG_ATTITUDE = 30
MSG_LOCAL_POSITION_NED = 32
MSG_GLOBAL_POSITION_INT = 33
MSG_MISSION_CURRENT = 42
MSG_GPS_GLOBAL_ORIGIN = 49
MSG_VFR_HUD = 74
MSG_POSITION_TARGET_LOCAL_NED = 85
MSG_ALTITUDE = 141
MSG_BATTERY_STATUS = 147
MSG_AUTOPILOT_VERSION = 148
MSG_HOME_POSITION = 242
MSG_EXTENDED_SYS_STATE = 245

# Periodic telemetry on the companion link: message id -> default interval (s) of passed-in time.
DEFAULT_INTERVALS = {
    MSG_HEARTBEAT: 1.0,
    MSG_SYS_STATUS: 1.0,
    MSG_LOCAL_POSITION_NED: 0.25,
    MSG_GLOBAL_POSITION_INT: 0.25,
    MSG_MISSION_CURRENT: 1.0,
    MSG_EXTENDED_SYS_STATE: 1.0,
}
COMPANION_INTERVALS = DEFAULT_INTERVALS

GCS_INTERVALS = {
    MSG_HEARTBEAT: 1.0,
    MSG_SYS_STATUS: 1.0,
    MSG_EXTENDED_SYS_STATE: 1.0,
    MSG_GPS_RAW_INT: 1.0,
    MSG_GLOBAL_POSITION_INT: 1 / 5,
    MSG_LOCAL_POSITION_NED: 1.0,
    MSG_ATTITUDE: 1 / 15,
    MSG_VFR_HUD: 1 / 4,
    MSG_ALTITUDE: 1.0,
    MSG_BATTERY_STATUS: 1 / 0.5,
    MSG_HOME_POSITION: 1 / 0.5,
    MSG_GPS_GLOBAL_ORIGIN: 1.0,
    MSG_MISSION_CURRENT: 1.0,
}
"""A ground-station link's streams: PX4's defaults for a link in "normal" mode, the mode of PX4
SITL's GCS link (``Mavlink::configure_streams_to_default``, src/modules/mavlink/mavlink_main.cpp:
GLOBAL_POSITION_INT 5 Hz, ATTITUDE 15 Hz, VFR_HUD 4 Hz, BATTERY_STATUS and HOME_POSITION 0.5 Hz,
the rest 1 Hz; MISSION_CURRENT at 1 Hz as PX4's mission manager sends it). Those this vehicle has
no data for (RC_CHANNELS, ESC_*, VIBRATION, ...) are left out."""

# SET_POSITION_TARGET_LOCAL_NED type_mask bits 0..2 ignore x, y, z.
_IGNORE_POSITION = 0b111
_IGNORE_Z = 0b100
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

DIALECT_MESSAGE_IDS = frozenset(set(flysend.mavlink_map) - set(_mavcommon.mavlink_map))
"""The flysend dialect's own message ids (54000-54005): kept off ground-station links by default."""

_RESULT_NAMES = {MAV_RESULT_TEMPORARILY_REJECTED: "command_temporarily_rejected", MAV_RESULT_DENIED: "command_denied",
                 MAV_RESULT_UNSUPPORTED: "command_unsupported", MAV_RESULT_FAILED: "command_failed"}

FIRMWARE_VERSION = (0 << 24) | (1 << 16) | (0 << 8) | 255  # 0.1.0 release

MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9


@dataclass
class _Param:
    name: str
    value: float | int
    type: int  # MAV_PARAM_TYPE: INT32 (6) or REAL32 (9), PX4's two
    lo: float = -math.inf
    hi: float = math.inf
    writable: bool = True


def param_to_wire(value: float | int, ptype: int) -> float:
    """PARAM_VALUE.param_value as PX4 sends it: an INT32's four bytes in the float (bytewise encoding)."""
    if ptype == MAV_PARAM_TYPE_INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def param_from_wire(raw: float, ptype: int) -> float | int:
    """The value of a PARAM_SET.param_value for a parameter of type ``ptype`` (bytewise for INT32)."""
    if ptype == MAV_PARAM_TYPE_INT32:
        return struct.unpack("<i", struct.pack("<f", raw))[0]
    return float(raw)


def step_towards(pos: Cell, target: Cell, diagonal: bool) -> Cell:
    """The next cell from ``pos`` towards ``target``: diagonal first (UAV), or x then y (UGV)."""
    dx = (target[0] > pos[0]) - (target[0] < pos[0])
    dy = (target[1] > pos[1]) - (target[1] < pos[1])
    if diagonal:
        return pos[0] + dx, pos[1] + dy
    if dx:
        return pos[0] + dx, pos[1]
    return pos[0], pos[1] + dy


def ground_route(world: World, start: Cell, goal: Cell) -> list[Cell] | None:
    """A shortest 4-connected route over traversable cells from ``start`` to ``goal`` (both excluded
    from nothing: the route starts after ``start`` and ends at ``goal``); None if there is none."""
    if start == goal:
        return []
    if not (world.inside(goal) and world.traversable(goal)):
        return None
    prev: dict[Cell, Cell] = {start: start}
    queue = deque([start])
    while queue:
        c = queue.popleft()
        for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            n = (c[0] + dx, c[1] + dy)
            if n in prev or not world.inside(n) or not world.traversable(n):
                continue
            prev[n] = c
            if n == goal:
                route = [n]
                while prev[route[-1]] != start:
                    route.append(prev[route[-1]])
                return route[::-1]
            queue.append(n)
    return None


class Streams:
    """The periodic telemetry of one link: message id -> interval (s; < 0 = off) and when each is due.

    PX4 keeps one stream set per MAVLink instance (link); MAV_CMD_SET_MESSAGE_INTERVAL changes the
    set of the link it arrived on.
    """

    def __init__(self, defaults: dict[int, float]) -> None:
        self.defaults = dict(defaults)
        self.intervals = dict(defaults)
        self.next_due: dict[int, float] = {}

    def set(self, msgid: int, interval_us: float) -> None:
        if interval_us == 0:
            if msgid in self.defaults:
                self.intervals[msgid] = self.defaults[msgid]
            else:
                self.intervals.pop(msgid, None)
        else:
            self.intervals[msgid] = -1.0 if interval_us < 0 else interval_us / 1e6
        self.next_due.pop(msgid, None)

    def get_us(self, msgid: int, producible: bool) -> int:
        """MESSAGE_INTERVAL.interval_us: -1 off, 0 not available (a message this vehicle cannot produce)."""
        if not producible:
            return 0
        iv = self.intervals.get(msgid, -1.0)
        return -1 if iv <= 0 else round(iv * 1e6)

    def wake(self) -> float:
        """When the next message is due (inf: none is streamed)."""
        return min((self.next_due.get(i, -math.inf) for i, iv in self.intervals.items() if iv > 0),
                   default=math.inf)

    def due(self, vehicle: SimVehicle, now: float) -> list[Any]:
        out = []
        for msgid, interval in self.intervals.items():
            if interval <= 0:
                continue
            due = self.next_due.get(msgid, -math.inf)
            if now >= due:
                # On the schedule (the average rate is the interval's), never a burst after a gap.
                self.next_due[msgid] = due + interval if due + interval > now else now + interval
                m = vehicle.message(msgid, now)
                if m is not None:
                    out.append(m)
        return out


class SimVehicle:
    """One simulated autopilot (compid 1 of system ``sysid``), a PX4 multicopter or rover to a GCS.

    ``handle(msg, now)`` answers one received pymavlink message, ``poll(now)``
    produces the telemetry due (and, free-running, the motion due), and
    ``step(k, now)`` is the lockstep tick. Every call returns the messages to
    send; those named in :data:`BROADCAST_TYPES` are meant for every peer.

    To a ground station it is PX4 (docs/hil.md, "Ground stations"): HEARTBEAT
    with MAV_AUTOPILOT_PX4 and PX4's custom modes, the modes of
    :data:`VEHICLE_MODES` entered by MAV_CMD_DO_SET_MODE / SET_MODE /
    NAV_TAKEOFF / NAV_LAND / NAV_RETURN_TO_LAUNCH / DO_REPOSITION /
    MISSION_START, PX4 parameter names in PX4's bytewise encoding.
    Horizontally it moves one cell per step (UAV 8-connected over anything,
    UGV 4-connected around obstacles); the UAV's altitude changes by PX4's
    vertical speeds (MPC_*) times the step's simulated second (1 / rate_hz).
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
        self.rate_hz = rate_hz
        self.steps_per_s = rate_hz * speedup
        self.altitude_m = altitude_m
        self.phi_max = phi_max
        self.refusals: Counter[str] = Counter()
        """Well-formed messages the vehicle refused, per reason (kept across a reboot)."""
        i32, f32 = MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_REAL32
        # PX4's names and defaults (https://docs.px4.io/main/en/advanced_config/parameter_reference.html);
        # parameters live in flash, so they survive a reboot. The identity is fixed by the process.
        params = [
            _Param("MAV_SYS_ID", sysid, i32, writable=False),
            _Param("MAV_COMP_ID", AUTOPILOT_COMPID, i32, writable=False),
            _Param("MAV_TYPE", MAV_TYPE_QUADROTOR if kind == "uav" else MAV_TYPE_GROUND_ROVER, i32, writable=False),
            _Param("SIM_BAT_ENABLE", 1, i32, 0, 1),
            _Param("SIM_BAT_DRAIN", 60.0, f32, 1.0, 86400.0),
            _Param("SIM_BAT_MIN_PCT", 50.0, f32, 0.0, 100.0),
            _Param("BAT1_N_CELLS", 4, i32, 1, 16),
            _Param("BAT1_V_CHARGED", 4.05, f32, 3.0, 5.0),
            _Param("BAT1_V_EMPTY", 3.6, f32, 2.5, 4.5),
            _Param("COM_DISARM_LAND", 2.0, f32, -1.0, 20.0),
        ]
        if kind == "uav":
            params += [
                _Param("MIS_TAKEOFF_ALT", 2.5, f32, 0.0, 1000.0),
                _Param("RTL_RETURN_ALT", 60.0, f32, 0.0, 1000.0),
                _Param("MPC_TKO_SPEED", 1.5, f32, 0.1, 20.0),
                _Param("MPC_Z_VEL_MAX_UP", 3.0, f32, 0.1, 20.0),
                _Param("MPC_Z_VEL_MAX_DN", 1.5, f32, 0.1, 20.0),
                _Param("MPC_LAND_SPEED", 0.7, f32, 0.1, 20.0),
                _Param("MPC_LAND_ALT2", 5.0, f32, 0.0, 100.0),
            ]
        params += [
            _Param("FLYSEND_N_SENSE", n_sense, i32, writable=False),
            _Param("FLYSEND_CELL_M", float(cell_frame.resolution_m), f32, writable=False),
        ]
        self._params = params
        self.link_streams: Streams | None = None
        """Set by a framer while it hands a message over: the streams of the link it came on."""
        self._init_state()

    def param(self, name: str) -> float | int:
        """The value of the parameter ``name``."""
        i = self._param_index(name)
        if i is None:
            raise KeyError(name)
        return self._params[i].value

    def _init_state(self) -> None:
        """The state at power-on (also after MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN)."""
        dialect, sysid, world = self.d, self.sysid, self.world
        self.pos = self.start
        self.armed = False
        self.mode = "LOITER"
        """PX4 boots a vehicle without RC input into Hold (AUTO_LOITER)."""
        self.alt = 0.0
        """UAV: metres above home (0 = on the ground)."""
        self.home: Cell = self.start
        """PX4 sets home where the vehicle is armed on the ground."""
        self.mission = MissionServer(dialect, sysid, AUTOPILOT_COMPID,
                                     accepted_frames={FRAME_GLOBAL, FRAME_GLOBAL_INT, FRAME_GLOBAL_RELATIVE_ALT,
                                                      FRAME_GLOBAL_RELATIVE_ALT_INT, FRAME_LOCAL_NED, 2},
                                     on_new_mission=self._on_new_mission)
        self.mission_finished = False
        self.mission_blocked = False
        self._mission_started = False
        self.guided_target: Cell | None = None
        """UAV: the cell of a SET_POSITION_TARGET (flown to, then held). UGV: the commanded cell."""
        self.setpoint_alt: float | None = None
        self.goto: tuple[Cell, float | None] | None = None
        """Hold mode: the cell and altitude of a DO_REPOSITION, flown to and then held."""
        self.takeoff_alt = 0.0
        self.landed_s = 0.0
        """Seconds (simulated) on the ground since a landing, armed: PX4 disarms after COM_DISARM_LAND."""
        self.vel = (0.0, 0.0, 0.0)
        """True velocity (north, east, down) in m/s over the last step."""
        self.heading = 0.0
        """Radians from north, of the last horizontal motion."""
        self.battery_used_s = 0.0
        self.charge_mah = 0.0
        self.last_step: int | None = None
        self.ticks = 0
        self.uploads = 0
        self._last_obs: list[Any] = []
        self._codec = Codec(dialect, sysid, AUTOPILOT_COMPID,
                            cell_codec=CellCodec.for_map(world.width, world.height, self.phi_max),
                            phi_max=self.phi_max)
        self._boot: float | None = None
        self._free_start: float | None = None
        self.streams = Streams(DEFAULT_INTERVALS)
        """The companion link's streams (a ground-station link has its own, see :class:`VehicleFramer`)."""

    @property
    def mission_running(self) -> bool:
        """Flying the mission now: Mission mode, armed, items left, not blocked."""
        return (self.mode == "MISSION" and self.armed and not self.mission_finished and not self.mission_blocked
                and bool(self._mission_items()))

    # -- the whole state (checkpoints) ----------------------------------------------

    def state(self) -> dict:
        """Everything a restart must keep: position, altitude, arming, mode, home, targets, the mission
        and its progress, battery, parameters, the companion link's streams, the last lockstep step."""
        m = self.mission
        return {"pos": self.pos, "armed": self.armed, "mode": self.mode, "alt": self.alt, "home": self.home,
                "mission": m.state(),
                "mission_finished": self.mission_finished, "mission_blocked": self.mission_blocked,
                "mission_started": self._mission_started, "guided_target": self.guided_target,
                "setpoint_alt": self.setpoint_alt, "goto": self.goto, "takeoff_alt": self.takeoff_alt,
                "landed_s": self.landed_s, "vel": self.vel, "heading": self.heading,
                "battery_used_s": self.battery_used_s, "charge_mah": self.charge_mah,
                "params": {p.name: p.value for p in self._params},
                "last_step": self.last_step, "ticks": self.ticks, "uploads": self.uploads,
                "intervals": dict(self.streams.intervals)}

    def restore(self, st: dict, now: float) -> None:
        """Put this (freshly built) vehicle back in the state :meth:`state` saved."""
        m = self.mission
        self.pos, self.armed = tuple(st["pos"]), st["armed"]
        self.mode, self.alt, self.home = st["mode"], st["alt"], tuple(st["home"])
        m.restore(st["mission"])
        self.mission_finished, self.mission_blocked = st["mission_finished"], st["mission_blocked"]
        self._mission_started, self.guided_target = st["mission_started"], st["guided_target"]
        self.setpoint_alt, self.goto, self.takeoff_alt = st["setpoint_alt"], st["goto"], st["takeoff_alt"]
        self.landed_s, self.vel, self.heading = st["landed_s"], tuple(st["vel"]), st["heading"]
        self.battery_used_s, self.charge_mah = st["battery_used_s"], st["charge_mah"]
        for p in self._params:
            if p.name in st["params"]:
                p.value = st["params"][p.name]
        self.last_step, self.ticks, self.uploads = st["last_step"], st["ticks"], st["uploads"]
        self.streams.intervals = dict(st["intervals"])
        self.streams.next_due.clear()
        if self.last_step is not None:
            # A repeated FLYSEND_STEP(last_step) is answered with the same observation, rebuilt.
            obs = [self.mission_current(), self.local_position(now), self.global_position(now)]
            self._last_obs = obs + self._codec.to_mavlink(self.sense(self.last_step))

    # -- small helpers ----------------------------------------------------------

    def _ms(self, now: float) -> int:
        if self._boot is None:
            self._boot = now
        return max(0, int((now - self._boot) * 1000)) & 0xFFFFFFFF

    def _us(self, now: float) -> int:
        return int(max(0.0, now - (self._boot if self._boot is not None else now)) * 1e6)

    def _text(self, severity: int, text: str) -> Any:
        return self.d.MAVLink_statustext_message(severity, text[:50].encode("ascii", "replace"))

    @property
    def _down(self) -> float:
        return -self.alt if self.kind == "uav" else 0.0

    @property
    def landed(self) -> bool:
        return self.kind == "ugv" or self.alt <= 0.0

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

    def item_alt(self, item: MissionItem) -> float | None:
        """A mission item's altitude above home (m); None if it gives none above the ground."""
        z = float(item.z)
        if not math.isfinite(z):
            return None
        if item.frame in (FRAME_GLOBAL, FRAME_GLOBAL_INT):
            rel = z - self.frame.alt_amsl(0.0)
        elif item.frame == FRAME_LOCAL_NED:
            rel = -z
        else:
            rel = z
        return min(rel, MAX_ALT_M) if rel > 0 else None

    def _clamped_cell(self, north: float, east: float) -> Cell:
        ox, oy = self.frame.origin_xy
        r = self.frame.resolution_m
        x = min(max(math.floor((east - ox) / r), 0), self.frame.width - 1)
        y = min(max(math.floor((north - oy) / r), 0), self.frame.height - 1)
        return x, y

    # -- battery ------------------------------------------------------------------

    def _battery(self) -> None:
        """PX4's simulated battery (SIM_BAT_*): drains while armed, over SIM_BAT_DRAIN simulated seconds,
        down to SIM_BAT_MIN_PCT. One step is 1 / rate_hz simulated seconds."""
        if self.armed:
            dt = 1.0 / self.rate_hz
            self.battery_used_s += dt
            self.charge_mah += self._current_a() * dt / 3.6

    def _current_a(self) -> float:
        if not self.armed:
            return 0.5
        return 10.0 if not self.landed and self.kind == "uav" else 2.0

    def battery_remaining(self) -> float:
        """0..1."""
        if not self.param("SIM_BAT_ENABLE"):
            return 1.0
        floor = self.param("SIM_BAT_MIN_PCT") / 100.0
        return max(floor, 1.0 - self.battery_used_s / self.param("SIM_BAT_DRAIN"))

    def _cell_voltage(self) -> float:
        full, empty = self.param("BAT1_V_CHARGED"), self.param("BAT1_V_EMPTY")
        return empty + (full - empty) * self.battery_remaining()

    # -- telemetry --------------------------------------------------------------

    def mode_flags(self) -> tuple[int, int]:
        """HEARTBEAT (base_mode, custom_mode) as PX4 fills them (get_mavlink_navigation_mode in
        src/modules/mavlink/streams/HEARTBEAT.hpp / mavlink_main.cpp): custom mode always enabled,
        SAFETY_ARMED when armed, AUTO|GUIDED|STABILIZE in the auto and offboard modes."""
        base = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MAV_MODE_FLAG_AUTO_ENABLED | MAV_MODE_FLAG_GUIDED_ENABLED \
            | MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.armed:
            base |= MAV_MODE_FLAG_SAFETY_ARMED
        main, sub = PX4_MODES[self.mode]
        return base, (main << 16) | (sub << 24)

    def heartbeat(self) -> Any:
        base, custom = self.mode_flags()
        mav_type = MAV_TYPE_QUADROTOR if self.kind == "uav" else MAV_TYPE_GROUND_ROVER
        state = MAV_STATE_ACTIVE if self.armed else MAV_STATE_STANDBY
        return self.d.MAVLink_heartbeat_message(mav_type, MAV_AUTOPILOT_PX4, base, custom, state, 3)

    def sys_status(self) -> Any:
        sensors = 0x1 | 0x2 | 0x20 | 0x8000  # gyro, accel, GPS, motor outputs
        mv = round(self._cell_voltage() * self.param("BAT1_N_CELLS") * 1000)
        return self.d.MAVLink_sys_status_message(sensors, sensors, sensors, 0, min(mv, 65534),
                                                 round(self._current_a() * 100),
                                                 round(self.battery_remaining() * 100), 0, 0, 0, 0, 0, 0)

    def local_position(self, now: float) -> Any:
        north, east, down = self.frame.cell_to_local_ned(*self.pos, down=self._down)
        vn, ve, vd = self.vel
        return self.d.MAVLink_local_position_ned_message(self._ms(now), north, east, down, vn, ve, vd)

    def _hdg_cdeg(self) -> int:
        return round(math.degrees(self.heading) % 360.0 * 100) % 36000

    def global_position(self, now: float) -> Any:
        lat, lon = self.frame.cell_to_global_int(*self.pos)
        alt_mm = round(self.frame.alt_amsl(self._down) * 1000)
        vn, ve, vd = (max(-32767, min(32767, round(v * 100))) for v in self.vel)
        return self.d.MAVLink_global_position_int_message(self._ms(now), lat, lon, alt_mm,
                                                          round(-self._down * 1000), vn, ve, vd, self._hdg_cdeg())

    def gps_raw_int(self, now: float) -> Any:
        lat, lon = self.frame.cell_to_global_int(*self.pos)
        alt_mm = round(self.frame.alt_amsl(self._down) * 1000)
        speed = math.hypot(self.vel[0], self.vel[1])
        cog = self._hdg_cdeg() if speed > 0 else 65535
        return self.d.MAVLink_gps_raw_int_message(self._us(now), 3, lat, lon, alt_mm, 80, 120,
                                                  min(65534, round(speed * 100)),
                                                  cog, 12, alt_mm, 500, 800, 200, 0, 0)

    def attitude(self, now: float) -> Any:
        yaw = math.atan2(math.sin(self.heading), math.cos(self.heading))
        return self.d.MAVLink_attitude_message(self._ms(now), 0.0, 0.0, yaw, 0.0, 0.0, 0.0)

    def vfr_hud(self) -> Any:
        speed = math.hypot(self.vel[0], self.vel[1])
        throttle = 0 if not self.armed else (20 if self.landed else 50)
        return self.d.MAVLink_vfr_hud_message(speed, speed, round(math.degrees(self.heading)) % 360, throttle,
                                              self.frame.alt_amsl(self._down), -self.vel[2])

    def altitude(self, now: float) -> Any:
        amsl = self.frame.alt_amsl(self._down)
        rel = -self._down
        return self.d.MAVLink_altitude_message(self._us(now), amsl, amsl, rel, rel, rel, rel)

    def battery_status(self) -> Any:
        n = int(self.param("BAT1_N_CELLS"))
        cell_mv = round(self._cell_voltage() * 1000)
        cells = [cell_mv] * min(n, 10) + [65535] * (10 - min(n, 10))
        ext = [cell_mv if i + 10 < n else 0 for i in range(4)]
        rem = self.battery_remaining()
        charge_state = 1 if rem > 0.15 else (2 if rem > 0.07 else 3)  # OK, LOW, CRITICAL
        drain = self.param("SIM_BAT_DRAIN")
        left = round((rem - self.param("SIM_BAT_MIN_PCT") / 100.0) * drain) if self.armed else 0
        return self.d.MAVLink_battery_status_message(0, 1, 1, 32767, cells, round(self._current_a() * 100),
                                                     round(self.charge_mah), -1, round(rem * 100), max(0, left),
                                                     charge_state, ext, 0, 0)

    def home_position(self, now: float) -> Any:
        lat, lon = self.frame.cell_to_global_int(*self.home)
        north, east, _ = self.frame.cell_to_local_ned(*self.home)
        return self.d.MAVLink_home_position_message(lat, lon, round(self.frame.alt_amsl(0.0) * 1000),
                                                    north, east, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                                    self._us(now))

    def gps_global_origin(self, now: float) -> Any:
        f = self.frame
        return self.d.MAVLink_gps_global_origin_message(round(f.home_lat_deg * 1e7), round(f.home_lon_deg * 1e7),
                                                        round(f.home_alt_m * 1000), self._us(now))

    def autopilot_version(self) -> Any:
        caps = CAP_MISSION_FLOAT | CAP_MISSION_INT | CAP_COMMAND_INT | CAP_PARAM_ENCODE_BYTEWISE \
            | CAP_SET_POSITION_TARGET_LOCAL_NED | CAP_MAVLINK2
        return self.d.MAVLink_autopilot_version_message(caps, FIRMWARE_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                                        0, 0, self.sysid)

    def extended_sys_state(self) -> Any:
        if self.landed:
            landed = MAV_LANDED_STATE_ON_GROUND
        elif self.mode == "TAKEOFF":
            landed = MAV_LANDED_STATE_TAKEOFF
        elif self.mode == "LAND" or (self.mode == "RTL" and self.pos == self.home):
            landed = MAV_LANDED_STATE_LANDING
        else:
            landed = MAV_LANDED_STATE_IN_AIR
        return self.d.MAVLink_extended_sys_state_message(0, landed)

    def mission_current(self) -> Any:
        items = self._mission_items()
        mission_mode = 1 if self.mode == "MISSION" else 2  # in mission mode / suspended
        if not items:
            return self.mission.mission_current(mission_mode=mission_mode)
        if self.mission_finished:
            return self.mission.mission_current(MISSION_STATE_COMPLETE, mission_mode, seq=len(items))
        state = MISSION_STATE_ACTIVE if self.mission_running else (
            MISSION_STATE_PAUSED if self._mission_started else MISSION_STATE_NOT_STARTED)
        return self.mission.mission_current(state, mission_mode)

    def position_target(self, now: float, cell: Cell) -> Any:
        north, east, down = self.frame.cell_to_local_ned(*cell, down=self._down)
        return self.d.MAVLink_position_target_local_ned_message(
            self._ms(now), FRAME_LOCAL_NED, 0b110111111000, north, east, down, 0, 0, 0, 0, 0, 0, 0, 0)

    def message(self, msgid: int, now: float) -> Any | None:
        """The message ``msgid`` now (for REQUEST_MESSAGE and the streams); None if it cannot produce it."""
        builders = {
            MSG_HEARTBEAT: self.heartbeat,
            MSG_SYS_STATUS: self.sys_status,
            MSG_GPS_RAW_INT: lambda: self.gps_raw_int(now),
            MSG_ATTITUDE: lambda: self.attitude(now),
            MSG_LOCAL_POSITION_NED: lambda: self.local_position(now),
            MSG_GLOBAL_POSITION_INT: lambda: self.global_position(now),
            MSG_MISSION_CURRENT: self.mission_current,
            MSG_GPS_GLOBAL_ORIGIN: lambda: self.gps_global_origin(now),
            MSG_VFR_HUD: self.vfr_hud,
            MSG_ALTITUDE: lambda: self.altitude(now),
            MSG_BATTERY_STATUS: self.battery_status,
            MSG_HOME_POSITION: lambda: self.home_position(now),
            MSG_AUTOPILOT_VERSION: self.autopilot_version,
            MSG_EXTENDED_SYS_STATE: self.extended_sys_state,
        }
        b = builders.get(msgid)
        return None if b is None else b()

    _message = message

    # -- entry points -----------------------------------------------------------

    def advance(self, now: float) -> tuple[list[Any], list[Any]]:
        """What passed-in time brings: (events for every link, the free-running steps' observations)."""
        self._ms(now)
        events: list[Any] = self.mission.poll(now)
        obs: list[Any] = []
        if not self.lockstep:
            if self._free_start is None:
                self._free_start = now
            due = math.floor((now - self._free_start) * self.steps_per_s)
            while self.ticks < due:
                ev, ob = self._tick_parts(self.ticks, now)
                events += ev
                obs += ob
        return events, obs

    def poll(self, now: float) -> list[Any]:
        """Telemetry due at ``now`` on the companion link, mission retries, and (free-running) the motion due."""
        events, obs = self.advance(now)
        return events + obs + self.streams.due(self, now)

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
        events, obs = self._tick_parts(k, now)
        return events + obs

    def _tick_parts(self, k: int, now: float) -> tuple[list[Any], list[Any]]:
        before, alt0 = self.pos, self.alt
        self._battery()
        out = self._motion(now)
        self.ticks += 1
        self.last_step = k
        # True velocity over the step: its displacement over its duration, 1 / (rate_hz * speedup) s
        # (free-running: of passed-in time; lockstep: of simulated time, the companion's).
        dt = 1.0 / self.steps_per_s
        r = self.frame.resolution_m
        dn, de = (self.pos[1] - before[1]) * r, (self.pos[0] - before[0]) * r
        dd = -(self.alt - alt0)
        self.vel = (dn / dt, de / dt, dd / dt)
        if dn or de:
            self.heading = math.atan2(de, dn) % (2 * math.pi)
        patch = self.sense(k)
        obs = [self.mission_current(), self.local_position(now), self.global_position(now)]
        obs += self._codec.to_mavlink(patch)
        self._last_obs = obs
        return out, obs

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

    def _move_route(self, target: Cell) -> bool:
        """One cell along a route to ``target``: the UAV straight, the UGV around obstacles. False: no route."""
        if self.kind == "uav" or target == self.pos:
            return self._move_one(target)
        route = ground_route(self.world, self.pos, target)
        if not route:
            return False
        self.pos, _ = self.world.ground_move(self.pos, route[0])
        return True

    def _climb(self, target: float, up: float | None = None) -> bool:
        """UAV: one step of vertical motion towards ``target`` m above home; True once there."""
        if self.kind != "uav":
            return True
        dt = 1.0 / self.rate_hz
        if target > self.alt:
            v = self.param("MPC_Z_VEL_MAX_UP") if up is None else up
            self.alt = min(target, self.alt + v * dt)
        elif target < self.alt:
            v = self.param("MPC_Z_VEL_MAX_DN")
            self.alt = max(target, self.alt - v * dt)
        return self.alt == target

    def _descend_to_ground(self) -> list[Any]:
        """UAV: one step of PX4's landing (MPC_Z_VEL_MAX_DN, then MPC_LAND_SPEED below MPC_LAND_ALT2)."""
        dt = 1.0 / self.rate_hz
        if self.alt > 0:
            v = self.param("MPC_Z_VEL_MAX_DN") if self.alt > self.param("MPC_LAND_ALT2") else self.param("MPC_LAND_SPEED")
            self.alt = max(0.0, self.alt - v * dt)
            if self.alt == 0:
                self.landed_s = 0.0
                return [self._text(MAV_SEVERITY_INFO, "Landing detected")]
            return []
        return self._auto_disarm()

    def _auto_disarm(self) -> list[Any]:
        """PX4 disarms COM_DISARM_LAND seconds after landing (a negative value: never)."""
        delay = self.param("COM_DISARM_LAND")
        if delay < 0:
            return []
        self.landed_s += 1.0 / self.rate_hz
        if self.landed_s >= delay:
            self.armed = False
            return [self._text(MAV_SEVERITY_INFO, "Disarmed by landing"), self.heartbeat()]
        return []

    def _flight_alt(self) -> float:
        return self.alt if not self.landed else self.altitude_m

    def _motion(self, now: float) -> list[Any]:
        out: list[Any] = []
        if not self.armed:
            return out
        mode = self.mode
        if mode == "OFFBOARD":
            if self.kind == "uav":
                self._climb(self.setpoint_alt if self.setpoint_alt is not None else self._flight_alt())
            if self.guided_target is not None:
                target = self.guided_target
                if not self._move_one(target):
                    out.append(self._text(MAV_SEVERITY_WARNING, f"blocked at cell {self._user(target)}"))
                    self.guided_target = None
                elif self.pos == target or self.kind == "ugv":
                    self.guided_target = None
            return out
        if mode == "TAKEOFF":
            if self._climb(self.takeoff_alt, self.param("MPC_TKO_SPEED")):
                self.mode = "LOITER"  # PX4: "When takeoff is complete the vehicle switches to Hold"
                out += [self._text(MAV_SEVERITY_INFO, "Takeoff complete: Hold"), self.heartbeat()]
            return out
        if mode == "LAND":
            return out + self._descend_to_ground()
        if mode == "RTL":
            return out + self._rtl()
        if mode == "LOITER":
            if self.goto is not None:
                cell, alt = self.goto
                if self.kind == "uav" and alt is not None:
                    self._climb(alt)
                if self.pos != cell and not self._move_route(cell):
                    out.append(self._text(MAV_SEVERITY_WARNING, f"reposition: no way to {self._user(cell)}"))
                    self.goto = None
                elif self.pos == cell and (self.kind == "ugv" or alt is None or self.alt == alt):
                    self.goto = None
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
            if self.kind == "uav":
                alt = self.item_alt(items[seq])
                self._climb(alt if alt is not None else self._flight_alt())
            if not self._move_one(target):
                self.mission_blocked = True
                out.append(self._text(MAV_SEVERITY_WARNING, f"mission paused: cell {self._user(target)} blocked"))
            elif self.pos == target:
                out.append(self.mission.item_reached(seq))
                seq += 1
        if seq >= len(items):
            self.mission_finished = True
            self.mission.current_seq = max(len(items) - 1, 0)
        else:
            self.mission.current_seq = seq
        return out

    def _rtl(self) -> list[Any]:
        """PX4's Return: the UAV climbs to RTL_RETURN_ALT (if lower), flies home, lands and disarms;
        the UGV drives home and stops there."""
        if self.kind == "ugv":
            if self.pos != self.home and not self._move_route(self.home):
                self.mode = "LOITER"
                return [self._text(MAV_SEVERITY_WARNING, "RTL: no route home, holding"), self.heartbeat()]
            return []
        if self.pos != self.home:
            if self.landed or self.alt < self.param("RTL_RETURN_ALT"):
                if not self._climb(max(self.alt, self.param("RTL_RETURN_ALT"))):
                    return []
            self._move_one(self.home)
            return []
        return self._descend_to_ground()

    @staticmethod
    def _user(cell: Cell) -> str:
        # Text for people uses the paper's 1-indexed cells.
        return f"({cell[0] + 1}, {cell[1] + 1})"

    def _on_new_mission(self, mission_type: int, items: list[MissionItem]) -> None:
        if mission_type == MISSION_TYPE_MISSION:
            self.uploads += bool(items)
            self.mission_finished = False
            self.mission_blocked = False
            self._mission_started = False
            if self.mode == "MISSION":
                self.mode = "LOITER"  # a new mission is started anew (MISSION_START or the mode)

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
                self.mission_blocked = False
            return out
        if kind == "FLYSEND_STEP":
            return out + self.step(msg.step, now)
        if not self._for_me(msg):
            self.refusals["other_target"] += 1
            return out
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            return out + self._command(msg, now)
        if kind == "SET_MODE":
            # PX4 turns SET_MODE into MAV_CMD_DO_SET_MODE (mavlink_receiver.cpp handle_message_set_mode)
            # and acknowledges that command.
            cm = int(msg.custom_mode)
            result, text = self._set_mode(float(msg.base_mode), float((cm >> 16) & 0xFF), float(cm >> 24))
            return out + [self._ack(msg, MAV_CMD_DO_SET_MODE, result)] + text + \
                ([self.heartbeat()] if result == MAV_RESULT_ACCEPTED else [])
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

    def _arm(self) -> None:
        if not self.armed and self.landed:
            self.home = self.pos  # PX4 sets home on arming
            self.landed_s = 0.0
        self.armed = True

    def _enter(self, mode: str) -> None:
        """Switch to ``mode`` (already checked)."""
        if mode != "LOITER":
            self.goto = None
        if mode == "MISSION":
            if self.mission_finished:
                self.mission.set_current(0)
                self.mission_finished = False
            self.mission_blocked = False
            self._mission_started = True
            self.guided_target = None
        elif mode == "TAKEOFF":
            if self.takeoff_alt <= 0:
                self.takeoff_alt = self.param("MIS_TAKEOFF_ALT")
            self.takeoff_alt = max(self.takeoff_alt, self.alt)
        elif mode == "LOITER":
            self.guided_target = None
        self.mode = mode

    def _set_mode(self, p1: float, p2: float, p3: float) -> tuple[int, list[Any]]:
        """MAV_CMD_DO_SET_MODE(base_mode, custom main mode, custom sub mode), as PX4's Commander takes it."""
        if not all(math.isfinite(p) for p in (p1, p2, p3)):
            return MAV_RESULT_DENIED, []
        base, main, sub = int(p1), int(p2), int(p3)
        name: str | None = None
        if base & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            if main == PX4_MAIN_AUTO:
                name = _AUTO_SUB_MODES.get(sub)
            elif main == PX4_MAIN_OFFBOARD:
                name = "OFFBOARD"
            elif main in _MANUAL_MAIN_MODES:
                return MAV_RESULT_TEMPORARILY_REJECTED, [self._text(
                    MAV_SEVERITY_CRITICAL, f"{_MANUAL_MAIN_MODES[main]} not possible: no manual control")]
        elif base & MAV_MODE_FLAG_AUTO_ENABLED:
            name = "MISSION"  # base mode only: AUTO = Mission
        elif base & MAV_MODE_FLAG_MANUAL_INPUT_ENABLED:
            return MAV_RESULT_TEMPORARILY_REJECTED, [self._text(MAV_SEVERITY_CRITICAL,
                                                                "manual mode not possible: no manual control")]
        if name is None:
            return MAV_RESULT_DENIED, [self._text(MAV_SEVERITY_WARNING, f"unknown mode {base}/{main}/{sub}")]
        if name == "TAKEOFF":
            self.takeoff_alt = 0.0  # the mode alone: MIS_TAKEOFF_ALT
        return self._mode_change(name)

    def _mode_change(self, name: str) -> tuple[int, list[Any]]:
        if name not in VEHICLE_MODES[self.kind]:
            return MAV_RESULT_DENIED, [self._text(MAV_SEVERITY_WARNING, f"{name}: not a {self.kind.upper()} mode")]
        if name == "MISSION" and not self._mission_items():
            return MAV_RESULT_TEMPORARILY_REJECTED, [self._text(MAV_SEVERITY_CRITICAL, "Mission: no valid mission")]
        if name == "OFFBOARD" and self.guided_target is None and self.mode != "OFFBOARD" and self.setpoint_alt is None:
            return MAV_RESULT_TEMPORARILY_REJECTED, [self._text(MAV_SEVERITY_CRITICAL, "Offboard: no setpoint")]
        self._enter(name)
        return MAV_RESULT_ACCEPTED, []

    def _xyz(self, msg: Any) -> tuple[float, float, float, int]:
        """A command's position: (lat deg, lon deg, alt, frame); NaN where not given."""
        if msg.get_type() == "COMMAND_INT":
            def deg(v: int) -> float:
                return math.nan if v in (0x7FFFFFFF, 0) else v / 1e7
            return deg(msg.x), deg(msg.y), float(msg.z), int(msg.frame)
        return float(msg.param5), float(msg.param6), float(msg.param7), FRAME_GLOBAL

    def _rel_alt(self, alt: float, frame: int) -> float | None:
        if not math.isfinite(alt):
            return None
        return alt - self.frame.alt_amsl(0.0) if frame in (FRAME_GLOBAL, FRAME_GLOBAL_INT) else alt

    def _command(self, msg: Any, now: float) -> list[Any]:
        cmd = msg.command
        p = [msg.param1, msg.param2, msg.param3, msg.param4]
        ack = lambda r: [self._ack(msg, cmd, r)]  # noqa: E731
        hb = lambda: [self.heartbeat()]  # noqa: E731
        if cmd == MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] not in (0.0, 1.0):  # NaN or junk must not disarm a flying vehicle
                return ack(MAV_RESULT_DENIED)
            if p[0] == 1.0:
                self._arm()
                return ack(MAV_RESULT_ACCEPTED) + hb()
            if self.armed and not self.landed and p[1] != FORCE_DISARM_MAGIC:
                # PX4: "Disarming denied: not landed" unless forced (param2 21196).
                return ack(MAV_RESULT_TEMPORARILY_REJECTED) + [self._text(MAV_SEVERITY_CRITICAL,
                                                                          "Disarming denied: not landed")]
            self.armed = False
            self.alt = 0.0
            self.guided_target = None
            return ack(MAV_RESULT_ACCEPTED) + hb()
        if cmd == MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            if p[0] != 1:
                return ack(MAV_RESULT_UNSUPPORTED)
            # A reboot of the (simulated) autopilot: back to the power-on state at the start cell.
            self._init_state()
            return ack(MAV_RESULT_ACCEPTED)
        if cmd == MAV_CMD_MISSION_START:
            return self._mission_start(msg, p[0], ack)
        if cmd == MAV_CMD_DO_SET_MODE:
            result, text = self._set_mode(p[0], p[1], p[2])
            return ack(result) + text + (hb() if result == MAV_RESULT_ACCEPTED else [])
        if cmd == MAV_CMD_NAV_TAKEOFF:
            if self.kind != "uav":
                return ack(MAV_RESULT_UNSUPPORTED)
            _, _, alt, frame = self._xyz(msg)
            rel = self._rel_alt(alt, frame)
            if rel is not None and not rel <= MAX_ALT_M:
                return ack(MAV_RESULT_DENIED) + [self._text(MAV_SEVERITY_WARNING, "takeoff: altitude too high")]
            self.takeoff_alt = rel if rel is not None and rel > 0 else self.param("MIS_TAKEOFF_ALT")
            result, text = self._mode_change("TAKEOFF")
            return ack(result) + text + hb()
        if cmd == MAV_CMD_NAV_LAND:
            if self.kind != "uav":
                return ack(MAV_RESULT_UNSUPPORTED)
            result, text = self._mode_change("LAND")
            return ack(result) + text + hb()
        if cmd == MAV_CMD_NAV_RETURN_TO_LAUNCH:
            result, text = self._mode_change("RTL")
            return ack(result) + text + hb()
        if cmd == MAV_CMD_DO_REPOSITION:
            return self._reposition(msg, p, ack)
        if cmd == MAV_CMD_DO_SET_MISSION_CURRENT:
            seq = int(p[0]) if math.isfinite(p[0]) else -1
            if not self.mission.set_current(seq):
                return ack(MAV_RESULT_DENIED) + [self._text(MAV_SEVERITY_WARNING, f"no mission item {seq}")]
            self.mission_finished = False
            self.mission_blocked = False
            return ack(MAV_RESULT_ACCEPTED) + [self.mission_current()]
        if cmd == MAV_CMD_REQUEST_MESSAGE:
            m = self.message(int(p[0]), now) if math.isfinite(p[0]) and 0 <= p[0] <= 0xFFFFFF else None
            return ack(MAV_RESULT_DENIED) if m is None else ack(MAV_RESULT_ACCEPTED) + [m]
        if cmd == MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return ack(MAV_RESULT_ACCEPTED) + [self.autopilot_version()]
        # MESSAGE_INTERVAL's field ranges (the comparisons are also False for NaN).
        if cmd in (MAV_CMD_SET_MESSAGE_INTERVAL, MAV_CMD_GET_MESSAGE_INTERVAL) and not 0 <= p[0] <= 0xFFFF:
            return ack(MAV_RESULT_DENIED)
        if cmd == MAV_CMD_SET_MESSAGE_INTERVAL and not -1 <= p[1] <= 0x7FFFFFFF:
            return ack(MAV_RESULT_DENIED)
        streams = self.link_streams if self.link_streams is not None else self.streams
        if cmd == MAV_CMD_SET_MESSAGE_INTERVAL:
            msgid, interval_us = int(p[0]), p[1]
            if self.message(msgid, now) is None:
                return ack(MAV_RESULT_DENIED)
            streams.set(msgid, interval_us)
            return ack(MAV_RESULT_ACCEPTED)
        if cmd == MAV_CMD_GET_MESSAGE_INTERVAL:
            msgid = int(p[0])
            us = streams.get_us(msgid, self.message(msgid, now) is not None)
            return ack(MAV_RESULT_ACCEPTED) + [self.d.MAVLink_message_interval_message(msgid, us)]
        return ack(MAV_RESULT_UNSUPPORTED)

    def _reposition(self, msg: Any, p: list[float], ack) -> list[Any]:
        """MAV_CMD_DO_REPOSITION: go to (lat, lon, alt) and hold there (PX4: in Hold mode)."""
        if not self.armed:
            return ack(MAV_RESULT_TEMPORARILY_REJECTED) + [self._text(MAV_SEVERITY_WARNING, "reposition: arm first")]
        change_mode = math.isfinite(p[1]) and int(p[1]) & MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
        if not change_mode and self.mode != "LOITER":
            return ack(MAV_RESULT_TEMPORARILY_REJECTED) + [self._text(MAV_SEVERITY_WARNING,
                                                                      "reposition: only in Hold")]
        lat, lon, alt, frame = self._xyz(msg)
        cell = self.pos
        if math.isfinite(lat) and math.isfinite(lon):
            if not (-90 <= lat <= 90 and -180 <= lon <= 180):
                return ack(MAV_RESULT_DENIED)
            try:
                cell = self.frame.global_to_cell(lat, lon)
            except ValueError:
                return ack(MAV_RESULT_DENIED) + [self._text(MAV_SEVERITY_WARNING, "reposition: off the map")]
        if self.kind == "ugv" and ground_route(self.world, self.pos, cell) is None:
            return ack(MAV_RESULT_DENIED) + [self._text(MAV_SEVERITY_WARNING,
                                                        f"reposition: no route to {self._user(cell)}")]
        rel = self._rel_alt(alt, frame) if self.kind == "uav" else None
        if rel is not None and not 0 <= rel <= MAX_ALT_M:
            return ack(MAV_RESULT_DENIED) + [self._text(MAV_SEVERITY_WARNING, "reposition: altitude out of range")]
        if rel is None and self.kind == "uav":
            rel = self._flight_alt()
        self._enter("LOITER")
        self.goto = (cell, rel)
        return ack(MAV_RESULT_ACCEPTED) + [self.heartbeat()]

    def _mission_start(self, msg: Any, first_p: float, ack) -> list[Any]:
        """MAV_CMD_MISSION_START as PX4 takes it (Commander::handle_command): with a valid mission and a
        valid first item (-1 = the current one), switch to Mission and arm; else DENIED."""
        items = self._mission_items()
        if not items:
            return ack(MAV_RESULT_DENIED) + [self._text(MAV_SEVERITY_CRITICAL, "Mission start denied: no mission")]
        if not (math.isfinite(first_p) and -1 <= first_p < len(items)):
            return ack(MAV_RESULT_DENIED) + [self._text(MAV_SEVERITY_WARNING, "mission start: no such item")]
        first = int(first_p)
        self._enter("MISSION")
        if first >= 0:
            self.mission.set_current(first)
        self._arm()
        return ack(MAV_RESULT_ACCEPTED) + [self.mission_current(), self.heartbeat()]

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
        # The companion's setpoints: Offboard mode (PX4 wants a setpoint stream first; here one setpoint
        # is held until another mode is chosen, since a lockstep companion sends one per step).
        z = float(msg.z)
        if math.isfinite(z) and not msg.type_mask & _IGNORE_Z and not -MAX_ALT_M <= z <= MAX_ALT_M:
            return [self._text(MAV_SEVERITY_WARNING, f"refused target altitude {-z:.0f} m"),
                    self.position_target(now, self.pos)]
        # z is the altitude to hold (local NED: 0 = the ground); ignored (type_mask) or NaN: keep it.
        self.setpoint_alt = max(0.0, -z) if (math.isfinite(z) and not msg.type_mask & _IGNORE_Z) else None
        self._enter("OFFBOARD")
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
        return self.d.MAVLink_param_value_message(p.name.encode("ascii"), param_to_wire(p.value, p.type), p.type,
                                                  len(self._params), i)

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
        """PARAM_SET: the new value in PX4's encoding, answered with PARAM_VALUE; a read-only parameter
        or a value out of range is answered with the value kept (the protocol's refusal)."""
        i = self._param_index(msg.param_id)
        if i is None:
            return []
        p = self._params[i]
        v = param_from_wire(float(msg.param_value), p.type)
        if p.writable and (isinstance(v, int) or math.isfinite(v)) and p.lo <= v <= p.hi:
            p.value = v
        else:
            self.refusals["param_set"] += 1
        return [self._param_value(i)]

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
    """Bytes in, frames out for one :class:`SimVehicle` on one link (MAVLink 2, compid 1).

    ``feed(data, now)`` parses one datagram and returns ``(frame, broadcast)``
    pairs; ``poll(now)`` the frames of the telemetry due (all broadcast).

    A companion link (the default) carries the flysend dialect and the
    companion's streams (:data:`DEFAULT_INTERVALS`, kept by the vehicle). A
    ground-station link (``gcs=True``) has its own streams, PX4's defaults
    (:data:`GCS_INTERVALS`, changed by SET_MESSAGE_INTERVAL on that link), and
    sends none of the dialect's own messages unless ``dialect_out``.

    Every received byte goes through a :class:`protocol.codec.Decoder` first:
    malformed frames, MAVLink 1, unknown ids, hostile field values of the
    flysend messages and (with ``signing_key``) unsigned, wrongly signed and
    replayed frames are dropped before the vehicle sees them, counted in
    :attr:`rejections`. With a key everything sent is signed too. Signing
    timestamps follow the passed-in ``now``: ``now + signing_offset_s``
    seconds since the MAVLink signing epoch (2015-01-01 UTC), so a process
    whose ``now`` is ``time.monotonic()`` passes
    ``protocol.mavlink_link.monotonic_signing_offset()``.
    """

    def __init__(self, vehicle: SimVehicle, *, signing_key: bytes | None = None, signing_link_id: int = 0,
                 signing_offset_s: float = 0.0,
                 on_reject: Callable[[str, bytes], None] | None = None,
                 gcs: bool = False, dialect_out: bool | None = None) -> None:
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
        self.gcs = gcs
        self.dialect_out = (not gcs) if dialect_out is None else dialect_out
        self._gcs_streams = Streams(GCS_INTERVALS) if gcs else None
        self.ignored = 0
        """Accepted flysend values the vehicle has no use for (path requests, map cells, ...)."""

    @property
    def streams(self) -> Streams:
        """This link's periodic telemetry."""
        return self._gcs_streams if self._gcs_streams is not None else self.vehicle.streams

    @property
    def rejections(self) -> Counter[str]:
        """Frames dropped before the vehicle, per reason (``protocol.codec.REJECTION_REASONS``)."""
        return self.decoder.rejections

    def counters(self) -> dict[str, Any]:
        """What the link did: frames accepted, rejected per reason, refused by the vehicle per reason."""
        return {"accepted": self.decoder.accepted, "rejected": dict(sorted(self.rejections.items())),
                "refused": dict(sorted(self.vehicle.refusals.items())), "ignored": self.ignored}

    def carries(self, msg: Any) -> bool:
        """Whether this link sends ``msg`` (a ground-station link: no dialect messages unless asked)."""
        return self.dialect_out or msg.get_msgId() not in DIALECT_MESSAGE_IDS

    def pack(self, msg: Any) -> bytes:
        return self._out.encode_mavlink(msg)

    def frames(self, msgs: Iterable[Any]) -> list[bytes]:
        """The frames of the messages this link carries."""
        return [self.pack(m) for m in msgs if self.carries(m)]

    def _frames(self, msgs: Iterable[Any]) -> list[tuple[bytes, bool]]:
        return [(self.pack(m), m.get_type() in BROADCAST_TYPES) for m in msgs if self.carries(m)]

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

    def handle(self, data: bytes, now: float) -> list[Any]:
        """The vehicle's answers (messages) to one datagram received on this link."""
        out: list[Any] = []
        for m in self.parse(data, now):
            self.vehicle.link_streams = self._gcs_streams
            try:
                out += self.vehicle.handle(m, now)
            finally:
                self.vehicle.link_streams = None
        return out

    def feed(self, data: bytes, now: float) -> list[tuple[bytes, bool]]:
        return self._frames(self.handle(data, now))

    def telemetry(self, now: float) -> list[bytes]:
        """The frames of this link's streams due at ``now``."""
        self._now = now
        return self.frames(self.streams.due(self.vehicle, now))

    def poll(self, now: float) -> list[bytes]:
        """A link alone: the vehicle's motion due and this link's telemetry."""
        self._now = now
        events, obs = self.vehicle.advance(now)
        return self.frames(events + ([] if self.gcs else obs)) + self.telemetry(now)
