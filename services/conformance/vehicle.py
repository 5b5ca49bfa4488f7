"""``flysend conformance vehicle URL``: does a MAVLink vehicle behave as the MAVLink services say?

The checker is a ground station (sysid 245, compid 190; a second one, sysid
246, plays the interrupting client) speaking pymavlink's stock common.xml. It
runs, in this order, and each check cites the section of the MAVLink developer
guide it comes from:

1. connect: a HEARTBEAT from an autopilot component;
2. AUTOPILOT_VERSION by MAV_CMD_REQUEST_MESSAGE (capabilities: COMMAND_INT,
   parameter encoding, MAVLink 2);
3. telemetry: LOCAL_POSITION_NED and GLOBAL_POSITION_INT (what the flysend
   services read), their altitudes consistent;
4. commands that must be refused (an undefined command, MISSION_START with no
   mission) and COMMAND_INT where advertised;
5. the mission microservice: clear, upload, MISSION_CURRENT, download, the
   MISSION_ACK codes for impossible items (latitude 214.7°, longitude 200°, NaN
   altitude, an undefined frame, an item never requested), an upload a second
   client interrupts, the vehicle's re-requests when the client goes silent;
6. arm, fly the three-item mission (out ``--mission-distance-m`` north and
   back), MISSION_ITEM_REACHED for every item, positions and velocities
   consistent with the motion, hold, disarm, clear;
7. parameters: list (re-requesting missing indices), read by name and index,
   set (to the value it has), the encoding advertised in AUTOPILOT_VERSION;
8. SET_MESSAGE_INTERVAL (the rate really changes; restored afterwards);
9. with a key: the vehicle signs, and refuses unsigned, wrongly signed and
   replayed frames;
10. heartbeat: rate, type, autopilot, base_mode / custom_mode / system_status
    coherence over every heartbeat seen.

Whatever happens (a failed check, an exception, Ctrl-C) the vehicle is left
held, disarmed and without a mission: :meth:`VehicleChecker.make_safe` runs in
a ``finally`` and its result is the last check, ``safety.final_state``.
"""
from __future__ import annotations

import math
import struct
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as C

from protocol.mission import (
    FRAME_GLOBAL_RELATIVE_ALT_INT,
    RESULT_TIMEOUT,
    MissionClient,
    MissionItem,
    TransferState,
)
from services.conformance.link import Connection, Transport
from services.conformance.report import Check, Report

HB = "https://mavlink.io/en/services/heartbeat.html"
CMD = "https://mavlink.io/en/services/command.html"
MIS = "https://mavlink.io/en/services/mission.html"
PAR = "https://mavlink.io/en/services/parameter.html"
MSG = "https://mavlink.io/en/messages/common.html"
REQ = "https://mavlink.io/en/mavgen_python/howto_requestmessages.html"
SIG = "https://mavlink.io/en/guide/message_signing.html"

GROUPS = ("heartbeat", "command", "mission", "param", "telemetry", "signing")
UNDEFINED_COMMAND = 65000
"""A MAV_CMD id defined in neither common.xml nor ardupilotmega.xml (a test keeps it so)."""
UNDEFINED_FRAME = 99
"""A MAV_FRAME value common.xml does not define."""
INTRUDER_SYSID = 246

VEHICLE_TYPES_EXCLUDED = {getattr(C, f"MAV_TYPE_{n}") for n in (
    "GCS", "ONBOARD_CONTROLLER", "GIMBAL", "ADSB", "CAMERA", "CHARGING_STATION", "FLARM", "SERVO", "ODID",
    "BATTERY", "LOG", "OSD", "IMU", "GPS", "WINCH", "ANTENNA_TRACKER") if hasattr(C, f"MAV_TYPE_{n}")}
"""Component types that are not a vehicle's autopilot."""
INT_PARAM_TYPES = {C.MAV_PARAM_TYPE_UINT8: "<B", C.MAV_PARAM_TYPE_INT8: "<b", C.MAV_PARAM_TYPE_UINT16: "<H",
                   C.MAV_PARAM_TYPE_INT16: "<h", C.MAV_PARAM_TYPE_UINT32: "<I", C.MAV_PARAM_TYPE_INT32: "<i"}
EARTH_M_PER_DEG = 111_319.49


def _name(enum: str, value: int) -> str:
    e = C.enums.get(enum, {})
    return e[value].name if value in e else f"{enum} {value}"


def _result(r: int | str | None) -> str:
    if r is None:
        return "no answer"
    if r == RESULT_TIMEOUT:
        return "timed out"
    return _name("MAV_RESULT", r) if isinstance(r, int) else str(r)


def _mission_result(r: int | str | None) -> str:
    if r is None or r == RESULT_TIMEOUT:
        return "no MISSION_ACK (timed out)"
    return _name("MAV_MISSION_RESULT", r) if isinstance(r, int) else str(r)


def decode_bytewise(value: float, ptype: int) -> int:
    """The integer a PARAM_VALUE float carries under the bytewise encoding (parameter.html)."""
    fmt = INT_PARAM_TYPES[ptype]
    raw = struct.pack("<f", value)
    return struct.unpack(fmt, raw[:struct.calcsize(fmt)])[0]


def looks_float_cast(value: float) -> bool:
    """A non-zero whole number below 2**24: what a C cast of an integer looks like, never a bytewise one
    (a bytewise small integer is a denormal float, a large one a huge or non-integral float)."""
    return math.isfinite(value) and value != 0 and value == int(value) and abs(value) < 2**24


@dataclass
class Options:
    """What the checker may do to the vehicle, and how long it waits."""

    arm: bool = True
    """Arm and fly the mission (off: the flight checks pass as not run, and say so)."""
    mission_distance_m: float = 3.0
    timeout_s: float = 10.0
    """Waiting for the first heartbeat."""
    flight_timeout_s: float = 40.0
    groups: tuple[str, ...] = GROUPS
    signing_key: bytes | None = None
    ack_timeout_s: float = 1.5
    """Per COMMAND_LONG attempt (command.html: resend after a timeout; 3 attempts)."""


@dataclass
class _Sent:
    command: int
    name: str
    via: str
    result: int | None
    in_progress: int = 0
    ack_target: tuple[int, int] | None = None


@dataclass
class _Sample:
    t: float
    kind: str
    msg: Any


@dataclass
class VehicleChecker:
    conn: Connection
    opts: Options
    report: Report
    target: tuple[int, int] = (0, 0)
    caps: int | None = None
    sent: list[_Sent] = field(default_factory=list)
    armed_by_us: bool = False
    mission_by_us: bool = False
    intervals_changed: set[int] = field(default_factory=set)
    mission_ok: bool = True
    flight: tuple[float, float] | None = None
    """(start, end) monotonic times of the mission flight."""

    # -- helpers -----------------------------------------------------------------

    def want(self, group: str) -> bool:
        return group in self.opts.groups

    def add(self, name: str, passed: bool, detail: str, spec: str, required: bool = True, t0: float | None = None) -> Check:
        secs = 0.0 if t0 is None else time.monotonic() - t0
        return self.report.add(Check(name, bool(passed), detail, spec, required, round(secs, 3)))

    def from_target(self, m: Any) -> bool:
        return (m.get_srcSystem(), m.get_srcComponent()) == self.target

    def msgs(self, kind: str, since: float = -1.0) -> list[tuple[float, Any]]:
        return [(t, m) for t, m in self.conn.history if t >= since and m.get_type() == kind and self.from_target(m)]

    def last(self, kind: str, since: float = -1.0) -> Any | None:
        got = self.msgs(kind, since)
        return got[-1][1] if got else None

    def wait_msg(self, kind: str, timeout_s: float, since: float | None = None,
                 pred: Callable[[Any], bool] = lambda m: True) -> Any | None:
        since = time.monotonic() if since is None else since
        found: list[Any] = []

        def done() -> bool:
            for t, m in self.msgs(kind, since):
                if pred(m):
                    found.append(m)
                    return True
            return False

        self.conn.pump(timeout_s, done)
        return found[0] if found else None

    def armed(self) -> bool | None:
        hb = self.last("HEARTBEAT")
        return None if hb is None else bool(hb.base_mode & C.MAV_MODE_FLAG_SAFETY_ARMED)

    def command(self, cmd: int, params: Iterable[float] = (), *, name: str = "", via: str = "long",
                attempts: int = 3, final_timeout_s: float = 10.0) -> int | None:
        """Send ``cmd`` until its COMMAND_ACK (3 attempts); wait out IN_PROGRESS; returns MAV_RESULT or None."""
        p = (list(params) + [0.0] * 7)[:7]
        rec = _Sent(cmd, name or _name("MAV_CMD", cmd), via, None)
        self.sent.append(rec)
        for attempt in range(attempts):
            start = time.monotonic()
            if via == "int":
                self.conn.send(C.MAVLink_command_int_message(
                    *self.target, C.MAV_FRAME_GLOBAL, cmd, 0, 0, *p[:4], int(p[4]), int(p[5]), float(p[6])))
            else:
                self.conn.send(C.MAVLink_command_long_message(*self.target, cmd, attempt, *p))
            ack = self.wait_msg("COMMAND_ACK", self.opts.ack_timeout_s, start, lambda m: m.command == cmd)
            if ack is None:
                continue
            while ack.result == C.MAV_RESULT_IN_PROGRESS:
                rec.in_progress += 1
                t = time.monotonic()
                ack = self.wait_msg("COMMAND_ACK", final_timeout_s, t, lambda m: m.command == cmd)
                if ack is None:
                    rec.result = C.MAV_RESULT_IN_PROGRESS
                    return None
            rec.result = ack.result
            rec.ack_target = (getattr(ack, "target_system", 0), getattr(ack, "target_component", 0))
            return ack.result
        return None

    def mission_op(self, start: Callable[[MissionClient, float], list[Any]], *, client: MissionClient | None = None,
                   timeout_s: float = 15.0) -> MissionClient:
        """Run one mission-protocol operation with our client (the guide's timeouts and retries)."""
        mc = client or MissionClient(C, self.conn.sysid, self.conn.compid, *self.target)
        listener = lambda m, now: [self.conn.send(r) for r in mc.handle(m, now)]  # noqa: E731
        self.conn.listeners.append(listener)
        try:
            for m in start(mc, time.monotonic()):
                self.conn.send(m)
            self.conn.pump(timeout_s, lambda: mc.state is not TransferState.IN_PROGRESS,
                           tick=lambda now: [self.conn.send(r) for r in mc.poll(now)])
            if mc.state is TransferState.IN_PROGRESS:
                for m in mc.cancel(time.monotonic()):
                    self.conn.send(m)
        finally:
            self.conn.listeners.remove(listener)
        return mc

    # -- the run -----------------------------------------------------------------

    def run(self) -> Report:
        t0 = time.monotonic()
        hb = self.connect()
        if hb is None:
            self.add("heartbeat.connect", False, f"no HEARTBEAT from an autopilot within {self.opts.timeout_s:g} s "
                     f"({len(self.conn.history)} messages, {self.conn.bad} unparsable frames)", HB, t0=t0)
            return self.report
        self.add("heartbeat.connect", True, f"HEARTBEAT from sysid {self.target[0]} compid {self.target[1]} "
                 f"({_name('MAV_TYPE', hb.type)}, {_name('MAV_AUTOPILOT', hb.autopilot)})", HB, t0=t0)
        try:
            self.autopilot_version()
            if self.want("telemetry"):
                self.position_messages()
            if self.want("command"):
                self.commands()
            if self.want("mission"):
                self.mission_checks()
            if self.want("mission") or self.want("telemetry") or self.want("command"):
                self.flight_checks()
            if self.want("param"):
                self.param_checks()
            if self.want("telemetry"):
                self.interval_checks()
            if self.want("signing"):
                self.signing_checks()
        finally:
            self.make_safe()
        if self.want("heartbeat"):
            self.heartbeat_checks(t0)
        if self.want("command"):
            self.command_summary()
        return self.report

    def connect(self) -> Any | None:
        def autopilot_hb() -> bool:
            for _, m in self.conn.history:
                if m.get_type() == "HEARTBEAT" and m.autopilot != C.MAV_AUTOPILOT_INVALID \
                        and m.type not in (C.MAV_TYPE_GCS, C.MAV_TYPE_ONBOARD_CONTROLLER):
                    self.target = (m.get_srcSystem(), m.get_srcComponent())
                    return True
            return False

        self.conn.heartbeat()
        self.conn.pump(self.opts.timeout_s, autopilot_hb)
        return self.last("HEARTBEAT") if self.target != (0, 0) else None

    def autopilot_version(self) -> None:
        t0 = time.monotonic()
        r = self.command(C.MAV_CMD_REQUEST_MESSAGE, [C.MAVLINK_MSG_ID_AUTOPILOT_VERSION], name="REQUEST_MESSAGE")
        av = self.wait_msg("AUTOPILOT_VERSION", 2.0, t0) if r == C.MAV_RESULT_ACCEPTED else None
        if av is not None:
            self.caps = av.capabilities
        if self.want("telemetry"):
            ok = r == C.MAV_RESULT_ACCEPTED and av is not None
            why = (f"ACK {_result(r)}, AUTOPILOT_VERSION {'received' if av is not None else 'never sent'}"
                   + (f", capabilities 0x{av.capabilities:x}" if av is not None else ""))
            self.add("telemetry.request_message", ok, why + " (an ACCEPTED request must be followed by the message)",
                     f"{REQ}; {MSG}#MAV_CMD_REQUEST_MESSAGE", t0=t0)

    # -- telemetry ----------------------------------------------------------------

    def position_messages(self) -> None:
        t0 = time.monotonic()
        got = self.conn.pump(3.0, lambda: self.last("LOCAL_POSITION_NED") is not None
                             and self.last("GLOBAL_POSITION_INT") is not None)
        missing = [k for k in ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT") if self.last(k) is None]
        self.add("telemetry.position_messages", got,
                 "LOCAL_POSITION_NED and GLOBAL_POSITION_INT streamed" if got else f"never received: {', '.join(missing)}"
                 " (the flysend services navigate by LOCAL_POSITION_NED)", f"{MSG}#LOCAL_POSITION_NED", t0=t0)

    # -- commands -----------------------------------------------------------------

    def commands(self) -> None:
        t0 = time.monotonic()
        r = self.command(UNDEFINED_COMMAND, name=f"undefined command {UNDEFINED_COMMAND}")
        self.add("command.unsupported", r == C.MAV_RESULT_UNSUPPORTED,
                 f"command {UNDEFINED_COMMAND} (defined nowhere) answered {_result(r)}; expected MAV_RESULT_UNSUPPORTED",
                 f"{CMD} (Command Protocol: MAV_RESULT_UNSUPPORTED for an unknown command)", t0=t0)
        self.refused_not_accepted()
        if self.caps is not None and self.caps & C.MAV_PROTOCOL_CAPABILITY_COMMAND_INT:
            t0 = time.monotonic()
            r = self.command(C.MAV_CMD_REQUEST_MESSAGE, [C.MAVLINK_MSG_ID_AUTOPILOT_VERSION], via="int",
                             name="REQUEST_MESSAGE (COMMAND_INT)")
            av = self.wait_msg("AUTOPILOT_VERSION", 2.0, t0) if r == C.MAV_RESULT_ACCEPTED else None
            self.add("command.command_int", r == C.MAV_RESULT_ACCEPTED and av is not None,
                     f"MAV_PROTOCOL_CAPABILITY_COMMAND_INT advertised; REQUEST_MESSAGE by COMMAND_INT: ACK {_result(r)}"
                     f", AUTOPILOT_VERSION {'received' if av is not None else 'not received'}",
                     f"{CMD} (COMMAND_INT and COMMAND_LONG)", t0=t0)
        else:
            self.add("command.command_int", True, "COMMAND_INT not advertised in AUTOPILOT_VERSION: not required",
                     f"{CMD} (COMMAND_INT and COMMAND_LONG)")

    def refused_not_accepted(self) -> None:
        """MISSION_START with no mission (cleared first) cannot be carried out: it must not claim ACCEPTED."""
        t0 = time.monotonic()
        self.mission_by_us = True
        cl = self.mission_op(lambda mc, now: mc.start_clear(now), timeout_s=10.0)
        if cl.result != C.MAV_MISSION_ACCEPTED:
            self.add("command.refused_not_accepted", True, f"not run: the mission could not be cleared first "
                     f"({_mission_result(cl.result)})", CMD)
            return
        r = self.command(C.MAV_CMD_MISSION_START, [0, 0], name="MISSION_START (no mission)")
        self.add("command.refused_not_accepted", r not in (None, C.MAV_RESULT_ACCEPTED),
                 f"MISSION_START with no mission on the vehicle answered {_result(r)}: "
                 + ("a command that cannot be carried out must not claim ACCEPTED" if r == C.MAV_RESULT_ACCEPTED
                    else "refused, as it must be"), f"{CMD} (MAV_RESULT: ACCEPTED means executed)", t0=t0)

    def command_summary(self) -> None:
        missing = [s for s in self.sent if s.result is None]
        wrong_target = [s for s in self.sent if s.ack_target not in (None, (0, 0), (self.conn.sysid, self.conn.compid))]
        detail = (f"{len(self.sent) - len(missing)} of {len(self.sent)} commands acknowledged"
                  + (f"; no COMMAND_ACK for {', '.join(s.name for s in missing)}" if missing else "")
                  + (f"; ACK addressed to {wrong_target[0].ack_target}, not us" if wrong_target else ""))
        self.add("command.ack_every_command", not missing and not wrong_target, detail,
                 f"{CMD} (every COMMAND_LONG/COMMAND_INT is answered by COMMAND_ACK)")
        ip = [s for s in self.sent if s.in_progress]
        unfinished = [s for s in ip if s.result in (None, C.MAV_RESULT_IN_PROGRESS)]
        self.add("command.in_progress", not unfinished,
                 "MAV_RESULT_IN_PROGRESS not used" if not ip else
                 f"IN_PROGRESS for {', '.join(s.name for s in ip)}; "
                 + ("every one ended with a final ACK" if not unfinished else
                    f"no final ACK for {', '.join(s.name for s in unfinished)}"),
                 f"{CMD} (Long running commands: IN_PROGRESS then a final result)")

    # -- mission --------------------------------------------------------------------

    def plan(self) -> list[MissionItem]:
        """Out ``mission_distance_m`` north of where the vehicle is, and back (acceptance radius 1 m)."""
        g = self.last("GLOBAL_POSITION_INT") or self.wait_msg("GLOBAL_POSITION_INT", 3.0, -1.0)
        lat, lon = (g.lat, g.lon) if g is not None else (0, 0)
        d = round(self.opts.mission_distance_m / EARTH_M_PER_DEG * 1e7)
        return [MissionItem.waypoint(i, la, lon, 10.0, acceptance_radius_m=1.0, yaw_deg=0.0)
                for i, la in enumerate((lat, lat + d, lat))]

    def upload(self, items: list[MissionItem]) -> MissionClient:
        self.mission_by_us = True
        return self.mission_op(lambda mc, now: mc.start_upload(items, now))

    def mission_supported(self) -> bool:
        """MISSION_REQUEST_LIST (3 attempts, 1.5 s each): does the vehicle speak the mission protocol at all?"""
        t0 = time.monotonic()
        got = None
        for _ in range(3):
            since = time.monotonic()
            self.conn.send(C.MAVLink_mission_request_list_message(*self.target, 0))
            got = self.wait_msg("MISSION_COUNT", 1.5, since)
            if got is not None:
                break
        if got is not None and got.count:
            self.conn.send(C.MAVLink_mission_ack_message(*self.target, C.MAV_MISSION_OPERATION_CANCELLED, 0))
        self.mission_ok = got is not None
        self.add("mission.supported", self.mission_ok,
                 f"MISSION_REQUEST_LIST answered by MISSION_COUNT {got.count}" if got is not None else
                 "no MISSION_COUNT for MISSION_REQUEST_LIST after 3 attempts: the vehicle does not answer the mission "
                 "protocol (the rest of the mission checks are not run)", f"{MIS} (Download a Mission from the Vehicle)",
                 t0=t0)
        return self.mission_ok

    def mission_checks(self) -> None:
        if not self.mission_supported():
            return
        t0 = time.monotonic()
        cl = self.mission_op(lambda mc, now: mc.start_clear(now))
        self.add("mission.clear", cl.result == C.MAV_MISSION_ACCEPTED,
                 f"MISSION_CLEAR_ALL answered {_mission_result(cl.result)}", f"{MIS} (Clear Missions)", t0=t0)
        t0 = time.monotonic()
        items = self.plan()
        up = self.upload(items)
        self.add("mission.upload", up.result == C.MAV_MISSION_ACCEPTED,
                 f"3-item upload: {_mission_result(up.result)} ({up.detail})", f"{MIS} (Upload a Mission to the Vehicle)",
                 t0=t0)
        t0 = time.monotonic()
        cur = self.wait_msg("MISSION_CURRENT", 3.0, t0, lambda m: getattr(m, "total", 0) == len(items))
        last = self.last("MISSION_CURRENT")
        self.add("mission.current", cur is not None,
                 f"MISSION_CURRENT seq {cur.seq} total {cur.total} state {cur.mission_state}" if cur is not None else
                 ("no MISSION_CURRENT at all" if last is None else
                  f"MISSION_CURRENT total is {getattr(last, 'total', '?')} after a {len(items)}-item upload "
                  "(the services read total and mission_state)"), f"{MIS} (Monitor Mission Progress); {MSG}#MISSION_CURRENT",
                 t0=t0)
        t0 = time.monotonic()
        dl = self.mission_op(lambda mc, now: mc.start_download(now))
        same = dl.result == C.MAV_MISSION_ACCEPTED and [(i.seq, i.frame, i.command, i.x, i.y, i.z) for i in dl.items] \
            == [(i.seq, i.frame, i.command, i.x, i.y, i.z) for i in items]
        self.add("mission.download", same,
                 f"download: {_mission_result(dl.result)}, {len(dl.items)} items"
                 + (", equal to the upload" if same else ", differing from the upload" if dl.items else ""),
                 f"{MIS} (Download a Mission from the Vehicle)", t0=t0)
        self.invalid_items(items)
        self.second_client(items)
        self.silent_client()

    def invalid_items(self, good: list[MissionItem]) -> None:
        from dataclasses import replace

        base = good[0]
        cases = [
            ("mission.invalid_latitude", replace(base, seq=1, x=2147000000), [C.MAV_MISSION_INVALID_PARAM5_X],
             "latitude 214.7 deg"),
            ("mission.invalid_longitude", replace(base, seq=1, y=2000000000), [C.MAV_MISSION_INVALID_PARAM6_Y],
             "longitude 200 deg"),
            ("mission.invalid_altitude", replace(base, seq=1, z=math.nan), [C.MAV_MISSION_INVALID_PARAM7],
             "NaN altitude"),
            ("mission.unsupported_frame", replace(base, seq=1, frame=UNDEFINED_FRAME), [C.MAV_MISSION_UNSUPPORTED_FRAME],
             f"undefined frame {UNDEFINED_FRAME}"),
        ]
        for name, bad, want, what in cases:
            t0 = time.monotonic()
            r = self.upload_raw([base, bad])
            self.add(name, r in want, f"2-item upload whose item 1 has {what}: {_mission_result(r)}; expected "
                     f"{' or '.join(_mission_result(w) for w in want)}", f"{MIS} (MISSION_ACK / MAV_MISSION_RESULT)", t0=t0)
        t0 = time.monotonic()
        r, asked = self.upload_out_of_sequence(good)
        ok = r == C.MAV_MISSION_INVALID_SEQUENCE or (asked == [0, 0] and r != C.MAV_MISSION_ACCEPTED)
        self.add("mission.invalid_sequence", ok,
                 f"sent item 2 when item {0} was requested: "
                 + (f"{_mission_result(r)}" if r is not None else f"requests {asked}, no MISSION_ACK")
                 + "; expected MAV_MISSION_INVALID_SEQUENCE (or a re-request of item 0, nothing accepted)",
                 f"{MIS} (Upload a Mission: MAV_MISSION_INVALID_SEQUENCE)", t0=t0)
        t0 = time.monotonic()
        dl = self.mission_op(lambda mc, now: mc.start_download(now))
        kept = dl.result == C.MAV_MISSION_ACCEPTED and [(i.x, i.y, i.z) for i in dl.items] == [(i.x, i.y, i.z) for i in good]
        self.add("mission.refused_upload_keeps_mission", kept,
                 "after the refused uploads the vehicle still holds the 3-item mission" if kept else
                 f"after the refused uploads: {_mission_result(dl.result)}, {len(dl.items)} items",
                 f"{MIS} (Upload a Mission: the vehicle keeps its mission when an upload fails)", required=False, t0=t0)

    def _raw_upload_session(self, count: int, answer: Callable[[int, Any], bool], timeout_s: float = 4.0,
                            mav: Any | None = None, sysid: int | None = None,
                            until: Callable[[list[int]], bool] | None = None) -> tuple[int | None, list[int]]:
        """MISSION_COUNT, then ``answer(seq, request)`` for each MISSION_REQUEST(_INT); returns (ack type, asked)."""
        sysid = self.conn.sysid if sysid is None else sysid
        asked: list[int] = []
        result: list[int] = []

        def on(m: Any, now: float) -> None:
            if not self.from_target(m) or getattr(m, "target_system", sysid) != sysid:
                return
            if m.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
                asked.append(m.seq)
                answer(m.seq, m)
            elif m.get_type() == "MISSION_ACK" and not result:
                result.append(m.type)

        self.conn.listeners.append(on)
        try:
            self.conn.send(C.MAVLink_mission_count_message(*self.target, count, 0), mav)
            self.conn.pump(timeout_s, lambda: bool(result) or (until is not None and until(asked)))
        finally:
            self.conn.listeners.remove(on)
        return (result[0] if result else None), asked

    def upload_raw(self, items: list[MissionItem]) -> int | None:
        self.mission_by_us = True

        def answer(seq: int, m: Any) -> bool:
            if 0 <= seq < len(items):
                self.conn.send(items[seq].to_msg(C, *self.target))
            return True

        return self._raw_upload_session(len(items), answer)[0]

    def upload_out_of_sequence(self, items: list[MissionItem]) -> tuple[int | None, list[int]]:
        self.mission_by_us = True
        sent = []

        def answer(seq: int, m: Any) -> bool:
            if not sent:
                sent.append(seq)
                from dataclasses import replace
                self.conn.send(replace(items[2], seq=2).to_msg(C, *self.target))
            return True

        r, asked = self._raw_upload_session(len(items), answer, timeout_s=2.0, until=lambda a: len(a) >= 2)
        if r is None:  # leave the vehicle's transfer by cancelling it
            self.conn.send(C.MAVLink_mission_ack_message(*self.target, C.MAV_MISSION_OPERATION_CANCELLED, 0))
        return r, asked[:2]

    def second_client(self, items: list[MissionItem]) -> None:
        """Client A uploads; as the vehicle asks A for item 0, client B (sysid 246) sends MISSION_COUNT."""
        t0 = time.monotonic()
        intruder = Connection.packer(INTRUDER_SYSID, self.conn.compid, self.opts.signing_key, link_id=2)
        denied: list[int] = []
        interrupted: list[bool] = []
        mc = MissionClient(C, self.conn.sysid, self.conn.compid, *self.target)

        def on(m: Any, now: float) -> None:
            if not self.from_target(m):
                return
            kind = m.get_type()
            if kind == "MISSION_ACK" and getattr(m, "target_system", 0) == INTRUDER_SYSID:
                denied.append(m.type)
            if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and m.seq == 0 and not interrupted \
                    and getattr(m, "target_system", 0) == self.conn.sysid:
                interrupted.append(True)
                self.conn.send(C.MAVLink_mission_count_message(*self.target, 1, 0), intruder)
            for r in mc.handle(m, now):
                self.conn.send(r)

        self.conn.listeners.append(on)
        self.mission_by_us = True
        try:
            for m in mc.start_upload(items, time.monotonic()):
                self.conn.send(m)
            self.conn.pump(15.0, lambda: mc.state is not TransferState.IN_PROGRESS,
                           tick=lambda now: [self.conn.send(r) for r in mc.poll(now)])
            self.conn.pump(1.0, lambda: bool(denied))
        finally:
            self.conn.listeners.remove(on)
        first_ok = mc.result == C.MAV_MISSION_ACCEPTED
        intr = denied[0] if denied else None
        self.add("mission.second_client_denied", first_ok and intr == C.MAV_MISSION_DENIED,
                 f"a MISSION_COUNT from sysid {INTRUDER_SYSID} mid-upload got {_mission_result(intr)}; "
                 f"the first client's upload ended {_mission_result(mc.result)} (expected DENIED and ACCEPTED)",
                 f"{MIS} (Upload a Mission: a vehicle busy with one client denies another, MAV_MISSION_DENIED)", t0=t0)

    def silent_client(self) -> None:
        """MISSION_COUNT then silence: the vehicle re-requests, then gives up, and serves the next client."""
        t0 = time.monotonic()
        r, asked = self._raw_upload_session(2, lambda seq, m: True, timeout_s=8.0)
        retried = asked.count(0) >= 2
        t1 = time.monotonic()
        # Free again: an empty upload (= clear) from the same client is accepted.
        r2 = None
        while time.monotonic() - t1 < 10.0 and r2 != C.MAV_MISSION_ACCEPTED:
            r2, _ = self._raw_upload_session(0, lambda seq, m: True, timeout_s=1.0)
        self.add("mission.retries_and_timeout", retried and r2 == C.MAV_MISSION_ACCEPTED,
                 f"silent client: item 0 requested {asked.count(0)} times, "
                 + (f"then {_mission_result(r)}" if r is not None else "no final MISSION_ACK")
                 + f"; next upload {_mission_result(r2)} {time.monotonic() - t1:.1f} s later",
                 f"{MIS} (Timeouts and Retries)", t0=t0)

    # -- flight ---------------------------------------------------------------------

    def flight_checks(self) -> None:
        if not self.opts.arm:
            for name, group in (("command.arm", "command"), ("mission.item_reached", "mission")):
                if self.want(group):
                    self.add(name, True, "not run (--no-arm)", CMD if group == "command" else MIS)
            return
        if not self.mission_ok:
            return
        items = self.plan()
        t0 = time.monotonic()
        up = self.upload(items)
        if up.result != C.MAV_MISSION_ACCEPTED:
            if self.want("mission"):
                self.add("mission.item_reached", False, f"could not upload the flight: {_mission_result(up.result)}", MIS)
            return
        r = self.command(C.MAV_CMD_COMPONENT_ARM_DISARM, [1], name="ARM")
        self.armed_by_us = True
        t_ack = time.monotonic()
        seen = self.conn.pump(2.0, lambda: self.armed() is True)
        if self.want("command"):
            honest = (r == C.MAV_RESULT_ACCEPTED) == seen
            self.add("command.arm", honest,
                     f"ARM answered {_result(r)}; HEARTBEAT {'shows' if seen else 'does not show'} "
                     f"MAV_MODE_FLAG_SAFETY_ARMED {time.monotonic() - t_ack:.1f} s later"
                     + ("" if honest else " — the ACK does not match what happened"),
                     f"{CMD} (MAV_RESULT_ACCEPTED: executed); {HB} (base_mode)", t0=t0)
        if not seen:
            return
        if self.want("telemetry"):
            # Positions at 10 Hz during the flight, as a ground station asks (restored afterwards).
            for msgid in (C.MAVLINK_MSG_ID_LOCAL_POSITION_NED, C.MAVLINK_MSG_ID_GLOBAL_POSITION_INT):
                self.intervals_changed.add(msgid)
                self.command(C.MAV_CMD_SET_MESSAGE_INTERVAL, [msgid, 100_000], name="SET_MESSAGE_INTERVAL 10 Hz")
        t0 = time.monotonic()
        start = time.monotonic()
        r = self.command(C.MAV_CMD_MISSION_START, [0, 0], name="MISSION_START")
        reached: list[int] = []
        done = lambda: sorted(set(reached)) == list(range(len(items)))  # noqa: E731
        on = lambda m, now: reached.append(m.seq) if self.from_target(m) and m.get_type() == "MISSION_ITEM_REACHED" else None  # noqa: E731,E501
        self.conn.listeners.append(on)
        try:
            self.conn.pump(self.opts.flight_timeout_s, done)
            self.conn.pump(1.0)  # telemetry after the last item
        finally:
            self.conn.listeners.remove(on)
        self.flight = (start, time.monotonic())
        cur = self.last("MISSION_CURRENT")
        if self.want("mission"):
            self.add("mission.item_reached", r == C.MAV_RESULT_ACCEPTED and done(),
                     f"MISSION_START {_result(r)}; MISSION_ITEM_REACHED for {sorted(set(reached))} of "
                     f"{list(range(len(items)))} in {self.flight[1] - self.flight[0]:.1f} s"
                     + (f"; MISSION_CURRENT seq {cur.seq} state {getattr(cur, 'mission_state', '?')}" if cur else ""),
                     f"{MIS} (Monitor Mission Progress: MISSION_ITEM_REACHED)", t0=t0)
        if self.want("telemetry"):
            self.motion_checks()
            self.restore_intervals()
        t0 = time.monotonic()
        self.hold()
        self.land_if_flying()
        r = self.command(C.MAV_CMD_COMPONENT_ARM_DISARM, [0], name="DISARM")
        t_ack = time.monotonic()
        off = self.conn.pump(2.0, lambda: self.armed() is False)
        if self.want("command"):
            self.add("command.disarm", (r == C.MAV_RESULT_ACCEPTED) == off,
                     f"DISARM answered {_result(r)}; HEARTBEAT {'shows' if off else 'does not show'} disarmed "
                     f"{time.monotonic() - t_ack:.1f} s later", f"{CMD}; {HB} (base_mode)", t0=t0)

    def hold(self) -> None:
        """Stop the mission: MAV_CMD_DO_PAUSE_CONTINUE(0) (hold position); on PX4 also its AUTO_LOITER mode."""
        self.command(C.MAV_CMD_DO_PAUSE_CONTINUE, [0], name="DO_PAUSE_CONTINUE (hold)", attempts=2)
        hb = self.last("HEARTBEAT")
        if hb is not None and hb.autopilot == C.MAV_AUTOPILOT_PX4:
            self.command(C.MAV_CMD_DO_SET_MODE, [C.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3],
                         name="DO_SET_MODE AUTO_LOITER (hold)", attempts=2)

    def flying(self) -> bool:
        """In the air: EXTENDED_SYS_STATE says so, or (without it) more than 1 m above home."""
        ess = self.last("EXTENDED_SYS_STATE")
        if ess is not None and ess.landed_state != C.MAV_LANDED_STATE_UNDEFINED:
            return ess.landed_state != C.MAV_LANDED_STATE_ON_GROUND
        g = self.last("GLOBAL_POSITION_INT")
        return g is not None and g.relative_alt > 1000

    def land_if_flying(self, timeout_s: float = 40.0) -> None:
        """MAV_CMD_NAV_LAND where it is, and wait until it is on the ground (or disarmed): a vehicle is
        never disarmed in the air."""
        if self.armed() is not True or not self.flying():
            return
        nan = math.nan
        r = self.command(C.MAV_CMD_NAV_LAND, [0, 0, 0, nan, nan, nan, nan], name="NAV_LAND (cleanup)", attempts=2)
        if r == C.MAV_RESULT_ACCEPTED:  # (refused: the vehicle cannot land on command; disarm is tried as is)
            self.conn.pump(timeout_s, lambda: self.armed() is False or not self.flying())

    def motion_checks(self) -> None:
        """Positions against each other and velocities against motion, over the mission flight.

        Samples are paired by ``time_boot_ms`` (the same clock in both messages, within 150 ms); the
        local and the global displacement from the first pair must agree, and so must relative_alt
        and -z; the reported velocity, integrated between consecutive samples, must account for the
        motion: the position minus the integrated velocity since the start stays within 1.5 m (or a
        quarter of the path; a vehicle that moves cell by cell is off by up to a cell in between).
        """
        assert self.flight is not None
        a, b = self.flight
        g = [m for t, m in self.msgs("GLOBAL_POSITION_INT", a) if t <= b]
        loc = [m for t, m in self.msgs("LOCAL_POSITION_NED", a) if t <= b]
        pairs = []
        for lm in loc:
            gm = min(g, key=lambda m: abs(m.time_boot_ms - lm.time_boot_ms), default=None)
            if gm is not None and abs(gm.time_boot_ms - lm.time_boot_ms) <= 150:
                pairs.append((lm, gm))
        spec = f"{MSG}#GLOBAL_POSITION_INT; {MSG}#LOCAL_POSITION_NED"
        if len(pairs) < 3:
            self.add("telemetry.global_local_consistent", False,
                     f"too few positions to compare during the {b - a:.1f} s flight ({len(loc)} LOCAL_POSITION_NED, "
                     f"{len(g)} GLOBAL_POSITION_INT, {len(pairs)} within 150 ms of each other)", spec)
        else:
            l0, g0 = pairs[0]
            coslat = math.cos(math.radians(g0.lat / 1e7))
            worst = worst_alt = 0.0
            for lm, gm in pairs:
                dn_g = (gm.lat - g0.lat) / 1e7 * EARTH_M_PER_DEG
                de_g = (gm.lon - g0.lon) / 1e7 * EARTH_M_PER_DEG * coslat
                slack = math.hypot(lm.vx, lm.vy) * abs(gm.time_boot_ms - lm.time_boot_ms) / 1000.0
                worst = max(worst, math.hypot(dn_g - (lm.x - l0.x), de_g - (lm.y - l0.y)) - slack)
                worst_alt = max(worst_alt, abs(gm.relative_alt / 1000.0 + lm.z)
                                - abs(lm.vz) * abs(gm.time_boot_ms - lm.time_boot_ms) / 1000.0)
            far = max(abs(lm.x - l0.x) for lm, _ in pairs)
            self.add("telemetry.global_local_consistent", worst <= 1.5 and worst_alt <= 1.5,
                     f"{len(pairs)} position pairs over {far:.1f} m of flight: horizontal disagreement up to "
                     f"{max(worst, 0):.2f} m, relative_alt vs -z up to {max(worst_alt, 0):.2f} m (1.5 m allowed)", spec)
        # Velocities: displacement between consecutive samples against the trapezoid of the velocity.
        def fit(samples, pos, vel) -> tuple[float, float]:
            """(path length, the largest gap between the position and the integrated velocity since the start)."""
            path = err = 0.0
            gap = [0.0, 0.0]
            for m1, m2 in zip(samples, samples[1:]):
                dt = (m2.time_boot_ms - m1.time_boot_ms) / 1000.0
                if dt <= 0:
                    continue
                d = [p2 - p1 for p1, p2 in zip(pos(m1), pos(m2))]
                v = [(u1 + u2) / 2 * dt for u1, u2 in zip(vel(m1), vel(m2))]
                path += math.hypot(*d)
                gap = [g0 + x - y for g0, x, y in zip(gap, d, v)]
                err = max(err, math.hypot(*gap))
            return path, err

        lp, le = fit(loc, lambda m: (m.x, m.y), lambda m: (m.vx, m.vy))
        gp, ge = fit(g, lambda m: (m.lat / 1e7 * EARTH_M_PER_DEG,
                                   m.lon / 1e7 * EARTH_M_PER_DEG * math.cos(math.radians(m.lat / 1e7))),
                     lambda m: (m.vx / 100.0, m.vy / 100.0))
        moved = max(lp, gp) >= 1.0
        ok = moved and le <= max(1.5, 0.25 * lp) and ge <= max(1.5, 0.25 * gp)
        self.add("telemetry.velocity_matches_motion", ok,
                 (f"LOCAL_POSITION_NED: {lp:.1f} m travelled, velocity integral off by {le:.1f} m; "
                  f"GLOBAL_POSITION_INT: {gp:.1f} m, off by {ge:.1f} m (the position minus the integrated velocity, at worst; allowed: 1.5 m or a quarter of the path)") if moved else
                 f"the vehicle moved only {max(lp, gp):.1f} m during the flight: velocities cannot be checked",
                 f"{MSG}#LOCAL_POSITION_NED (vx, vy); {MSG}#GLOBAL_POSITION_INT (vx, vy)")

    # -- parameters -----------------------------------------------------------------

    def param_checks(self) -> None:
        t0 = time.monotonic()
        since = time.monotonic()
        self.conn.send(C.MAVLink_param_request_list_message(*self.target))
        values: dict[int, Any] = {}
        count: list[int] = []

        def complete() -> bool:
            for _, m in self.msgs("PARAM_VALUE", since):
                values.setdefault(m.param_index, m)
                count.append(m.param_count)
            del count[:-1]
            return bool(count) and len(values) >= count[0]

        self.conn.pump(3.0, complete)
        # The guide: re-request missing parameters by index.
        for _ in range(3):
            if complete() or not count:
                break
            for i in range(count[0]):
                if i not in values:
                    self.conn.send(C.MAVLink_param_request_read_message(*self.target, b"", i))
            self.conn.pump(1.5, complete)
        n = count[0] if count else 0
        counts = {m.param_count for m in values.values()}
        ok = n > 0 and complete() and counts == {n} and set(values) == set(range(n))
        self.add("param.list", ok, f"PARAM_REQUEST_LIST: {len(values)} of {n} parameters, param_count {sorted(counts)}",
                 f"{PAR} (Read All Parameters)", t0=t0)
        if not values:
            return
        first = values[min(values)]
        name = first.param_id if isinstance(first.param_id, str) else first.param_id.decode("ascii", "replace")
        name = name.rstrip("\0")
        t0 = time.monotonic()
        got = self.param_read(name.encode("ascii"), -1)
        got_i = self.param_read(b"", first.param_index)
        ok = got is not None and got_i is not None and _pid(got) == name and _pid(got_i) == name \
            and _same(got.param_value, first.param_value)
        self.add("param.read", ok, f"PARAM_REQUEST_READ {name!r} by name: {_pv(got)}; by index {first.param_index}: "
                 f"{_pv(got_i)}", f"{PAR} (Read Single Parameter)", t0=t0)
        t0 = time.monotonic()
        since = time.monotonic()
        echo = None
        for _ in range(3):
            self.conn.send(C.MAVLink_param_set_message(*self.target, name.encode("ascii"), first.param_value,
                                                       first.param_type))
            echo = self.wait_msg("PARAM_VALUE", 1.0, since, lambda m: _pid(m) == name)
            if echo is not None:
                break
        self.add("param.set", echo is not None and _same(echo.param_value, first.param_value),
                 f"PARAM_SET {name!r} to its own value: answered by {_pv(echo)}", f"{PAR} (Write Parameters)", t0=t0)
        self.param_encoding(values)

    def param_read(self, name: bytes, index: int) -> Any | None:
        since = time.monotonic()
        for _ in range(3):
            self.conn.send(C.MAVLink_param_request_read_message(*self.target, name, index))
            m = self.wait_msg("PARAM_VALUE", 1.0, since,
                              lambda m: (_pid(m) == name.decode() if index < 0 else m.param_index == index))
            if m is not None:
                return m
        return None

    def param_encoding(self, values: dict[int, Any]) -> None:
        caps = self.caps or 0
        bytewise = bool(caps & C.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)
        ccast = bool(caps & C.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST)
        ints = [m for m in values.values() if m.param_type in INT_PARAM_TYPES]
        spec = f"{PAR} (Parameter Encoding); {MSG}#MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE"
        if bytewise and ccast:
            self.add("param.encoding", False, "AUTOPILOT_VERSION claims both bytewise and C-cast encoding", spec)
            return
        hb_sys = self.target[0]
        problems = []
        for m in ints:
            v = float(m.param_value)
            if bytewise and looks_float_cast(v):
                problems.append(f"{_pid(m)}={v:g} is a C-cast integer")
            if not bytewise and not (math.isfinite(v) and v == int(v)):
                problems.append(f"{_pid(m)}={v!r} is not an integer (bytewise-encoded?)")
            if _pid(m) in ("SYSID_THISMAV", "MAV_SYS_ID"):
                decoded = decode_bytewise(v, m.param_type) if bytewise else v
                if decoded != hb_sys:
                    problems.append(f"{_pid(m)} decodes to {decoded} but the HEARTBEAT comes from sysid {hb_sys}")
        claim = "bytewise" if bytewise else "C-cast" if ccast else "none (C-cast assumed)"
        self.add("param.encoding", not problems,
                 f"advertised encoding: {claim}; {len(ints)} integer parameters"
                 + (f"; {'; '.join(problems[:3])}" if problems else ", all encoded accordingly"), spec)
        if self.caps is not None:
            self.add("param.encoding_advertised", bytewise or ccast,
                     f"AUTOPILOT_VERSION capabilities 0x{caps:x}: "
                     + (claim if bytewise or ccast else "neither PARAM_ENCODE_BYTEWISE nor PARAM_ENCODE_C_CAST set"),
                     spec, required=False)

    # -- message intervals ------------------------------------------------------------

    def interval_checks(self) -> None:
        t0 = time.monotonic()
        # SYS_STATUS: a periodic message no event triggers (positions may also follow each motion step).
        msgid, kind = C.MAVLINK_MSG_ID_SYS_STATUS, "SYS_STATUS"
        r = self.command(C.MAV_CMD_SET_MESSAGE_INTERVAL, [msgid, 200_000], name="SET_MESSAGE_INTERVAL 5 Hz")
        self.intervals_changed.add(msgid)
        self.conn.pump(0.5)
        since = time.monotonic()
        self.conn.pump(2.0)
        n = len(self.msgs(kind, since))
        rate = n / 2.0
        ok = r == C.MAV_RESULT_ACCEPTED and 3.0 <= rate <= 7.5 if r == C.MAV_RESULT_ACCEPTED else r is not None
        self.add("telemetry.set_message_interval", ok,
                 f"SET_MESSAGE_INTERVAL {kind} 200000 us: {_result(r)}; then {rate:.1f} Hz measured (5 expected)",
                 f"{MSG}#MAV_CMD_SET_MESSAGE_INTERVAL; {REQ}", t0=t0)
        self.restore_intervals()

    def restore_intervals(self) -> None:
        for msgid in sorted(self.intervals_changed):
            self.command(C.MAV_CMD_SET_MESSAGE_INTERVAL, [msgid, 0], name="SET_MESSAGE_INTERVAL default", attempts=2)
        self.intervals_changed.clear()

    # -- signing ----------------------------------------------------------------------

    def signing_checks(self) -> None:
        key = self.opts.signing_key
        if key is None:
            self.add("signing.not_tested", True, "no --signing-key-file: signing not checked", SIG, required=False)
            return
        t0 = time.monotonic()
        signed = [m for _, m in self.conn.history if self.from_target(m) and getattr(m, "_signed", False)]
        total = sum(1 for _, m in self.conn.history if self.from_target(m))
        self.add("signing.vehicle_signs", total > 0 and len(signed) == total and self.conn.unsigned_in == 0,
                 f"{len(signed)} of {total} frames from the vehicle signed with the key ({self.conn.unsigned_in} unsigned)",
                 f"{SIG} (a system with signing enabled signs every message)", t0=t0)
        probe = [C.MAV_CMD_REQUEST_MESSAGE, C.MAVLINK_MSG_ID_AUTOPILOT_VERSION]

        def answered(buf: bytes) -> int | None:
            since = time.monotonic()
            self.conn.send_raw(buf)
            ack = self.wait_msg("COMMAND_ACK", 1.5, since, lambda m: m.command == probe[0])
            return None if ack is None else ack.result

        def frame(mav: Any) -> bytes:
            return C.MAVLink_command_long_message(*self.target, probe[0], 0, probe[1], 0, 0, 0, 0, 0, 0).pack(mav)

        # Baseline: a correctly signed probe is answered.
        t0 = time.monotonic()
        good = frame(self.conn.mav)
        base = answered(good)
        self.add("signing.signed_accepted", base is not None, f"a signed REQUEST_MESSAGE: {_result(base)}", SIG, t0=t0)
        cases = [
            ("signing.unsigned_refused", "an unsigned", frame(Connection.packer(self.conn.sysid, self.conn.compid, None))),
            ("signing.wrong_key_refused", "a wrongly signed",
             frame(Connection.packer(self.conn.sysid, self.conn.compid, bytes(reversed(key)), link_id=3))),
            ("signing.replay_refused", "a replayed (already accepted)", good),
        ]
        for name, what, buf in cases:
            t0 = time.monotonic()
            r = answered(buf)
            self.add(name, r is None, f"{what} COMMAND_LONG: " + ("ignored, as it must be" if r is None else
                     f"answered {_result(r)} — the vehicle accepted it"),
                     f"{SIG} (Accepting Signed Packets)", t0=t0)

    # -- heartbeat ----------------------------------------------------------------------

    def heartbeat_checks(self, t0: float) -> None:
        hbs = self.msgs("HEARTBEAT")
        times = [t for t, _ in hbs]
        gaps = [b - a for a, b in zip(times, times[1:])]
        span = times[-1] - times[0] if len(times) > 1 else 0.0
        rate = (len(times) - 1) / span if span > 0 else 0.0
        worst = max(gaps) if gaps else math.inf
        self.add("heartbeat.rate", len(times) >= 2 and worst < 3.0 and rate >= 0.5,
                 f"{len(times)} heartbeats over {span:.1f} s ({rate:.2f} Hz), longest gap {worst:.2f} s "
                 "(1 Hz recommended; a system is lost after ~3 missed)", f"{HB} (Heartbeat rate and timeouts)")
        types = {m.type for _, m in hbs}
        aps = {m.autopilot for _, m in hbs}
        self.add("heartbeat.type", len(types) == 1 and not (types & VEHICLE_TYPES_EXCLUDED)
                 and all(t in C.enums["MAV_TYPE"] for t in types),
                 f"type {', '.join(_name('MAV_TYPE', t) for t in sorted(types))}"
                 + (" changes between heartbeats" if len(types) > 1 else ""), f"{HB}; {MSG}#MAV_TYPE")
        self.add("heartbeat.autopilot", len(aps) == 1 and C.MAV_AUTOPILOT_INVALID not in aps
                 and all(a in C.enums["MAV_AUTOPILOT"] for a in aps),
                 f"autopilot {', '.join(_name('MAV_AUTOPILOT', a) for a in sorted(aps))}", f"{HB}; {MSG}#MAV_AUTOPILOT")
        bad_mode = [m for _, m in hbs if m.custom_mode and not m.base_mode & C.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED]
        bad_px4 = [m for _, m in hbs if m.autopilot == C.MAV_AUTOPILOT_PX4 and m.base_mode & 1
                   and not 1 <= (m.custom_mode >> 16) & 0xFF <= 8]
        self.add("heartbeat.mode_coherent", not bad_mode and not bad_px4,
                 "custom_mode always with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED" + (
                     f"; {len(bad_mode)} heartbeats carry custom_mode 0x{bad_mode[0].custom_mode:x} without the flag"
                     if bad_mode else "") + (
                     f"; PX4 main mode {(bad_px4[0].custom_mode >> 16) & 0xFF} is not a PX4 mode" if bad_px4 else ""),
                 f"{HB}; {MSG}#MAV_MODE_FLAG")
        incoherent = [m for _, m in hbs if (m.base_mode & C.MAV_MODE_FLAG_SAFETY_ARMED)
                      != 0 and m.system_status not in (C.MAV_STATE_ACTIVE, C.MAV_STATE_CRITICAL, C.MAV_STATE_EMERGENCY)
                      or (not m.base_mode & C.MAV_MODE_FLAG_SAFETY_ARMED and m.system_status == C.MAV_STATE_ACTIVE)]
        states = sorted({m.system_status for _, m in hbs})
        self.add("heartbeat.system_status", not incoherent and all(s in C.enums["MAV_STATE"] for s in states),
                 f"system_status seen: {', '.join(_name('MAV_STATE', s) for s in states)}"
                 + (f"; {len(incoherent)} heartbeats disagree with the armed flag (ACTIVE = motors engaged)"
                    if incoherent else "; consistent with the armed flag"), f"{HB}; {MSG}#MAV_STATE")
        versions = sorted({m.mavlink_version for _, m in hbs})
        self.add("heartbeat.mavlink_version", versions == [3], f"mavlink_version {versions}",
                 f"{HB}; {MSG}#HEARTBEAT")

    # -- leaving it safe ------------------------------------------------------------------

    def make_safe(self) -> None:
        """Hold, clear the mission we uploaded, disarm, restore message rates; the last check says how it ended."""
        t0 = time.monotonic()
        notes = []
        try:
            if self.intervals_changed:
                self.restore_intervals()
            if self.armed_by_us or self.armed():
                self.hold()
                self.land_if_flying()
                for force in (0, 21196):  # 21196: MAV_CMD_COMPONENT_ARM_DISARM's "force" magic
                    if self.armed() is False or (force and self.flying()):
                        break  # never force a vehicle in the air
                    self.command(C.MAV_CMD_COMPONENT_ARM_DISARM, [0, force], name="DISARM (cleanup)", attempts=2)
                    self.conn.pump(2.0, lambda: self.armed() is False)
            mission_left = None
            if self.mission_by_us and self.mission_ok:
                cl = self.mission_op(lambda mc, now: mc.start_clear(now), timeout_s=8.0)
                notes.append(f"mission clear {_mission_result(cl.result)}")
                t1 = time.monotonic()
                self.conn.pump(2.0, lambda: (m := self.last("MISSION_CURRENT", t1)) is not None
                               and getattr(m, "total", 0) in (0, 65535))
                cur = self.last("MISSION_CURRENT", t1)
                mission_left = None if cur is None else getattr(cur, "total", 0) not in (0, 65535)
            else:
                self.conn.pump(1.2)
        except Exception as exc:  # noqa: BLE001 - the verdict below says what state we left
            notes.append(f"cleanup error: {exc}")
            mission_left = None
        self.conn.pump(1.2, lambda: self.armed() is False)
        armed = self.armed()
        ok = armed is False and mission_left is not True
        self.add("safety.final_state", ok,
                 f"left {'ARMED' if armed else 'disarmed' if armed is False else 'in an unknown arming state'}, "
                 + ("with a mission loaded" if mission_left else "no mission loaded" if mission_left is False else
                    "mission untouched" if not self.mission_by_us else "mission state unknown")
                 + (f" ({'; '.join(notes)})" if notes else ""),
                 f"{CMD} (MAV_CMD_COMPONENT_ARM_DISARM); {MIS} (Clear Missions)", t0=t0)


def _pid(m: Any) -> str:
    pid = m.param_id
    return (pid if isinstance(pid, str) else pid.decode("ascii", "replace")).rstrip("\0")


def _pv(m: Any | None) -> str:
    return "no PARAM_VALUE" if m is None else f"PARAM_VALUE {_pid(m)}={m.param_value!r} (index {m.param_index})"


def _same(a: float, b: float) -> bool:
    return a == b or (math.isnan(a) and math.isnan(b))


def check_vehicle(url: str, opts: Options, *, allow_any_interface: bool = False) -> Report:
    """Run every check of ``opts.groups`` against the vehicle at ``url``; the vehicle is left safe."""
    report = Report("conformance vehicle", url)
    conn = Connection(Transport(url, allow_any_interface=allow_any_interface), key=opts.signing_key)
    try:
        VehicleChecker(conn, opts, report).run()
    finally:
        conn.close()
    return report
