"""`flysend sitl uav|ugv` is a PX4 multicopter / rover to ground-station software nobody here wrote.

pymavlink (mavutil and its helpers: ``set_mode``, ``arducopter_arm``,
``mavparm``), MAVProxy (driven on its stdin) and MAVSDK (4.1, the native
binding) are pointed at a SITL's ``--gcs`` link as a PX4 user points them at
PX4 SITL. Where a behaviour copies PX4 the test names PX4's documentation or
source:

* modes and custom_mode: src/modules/commander/px4_custom_mode.h;
  https://docs.px4.io/main/en/flight_modes_mc/ (Hold, Return, Land, Takeoff, Mission)
  and https://docs.px4.io/main/en/flight_modes_rover/
* HEARTBEAT base_mode: src/modules/mavlink/streams/HEARTBEAT.hpp
* commands and acks: src/modules/commander/Commander.cpp (handle_command)
* streams and rates: src/modules/mavlink/mavlink_main.cpp (configure_streams_to_default, MAVLINK_MODE_NORMAL)
* parameters: https://mavlink.io/en/services/parameter.html#parameter-encoding (PX4: bytewise)
"""
from __future__ import annotations

import json
import math
import os
import re
import select
import shlex
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from pymavlink import mavparm, mavutil
from pymavlink.dialects.v20 import common as mavcommon

from protocol.dialect import flysend
from services.runtime.config import load_config
from sim_vehicles.sitl import scenario_cell_frame

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "terrain32.yaml"
BIN = Path(sys.executable).parent
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
PX4 = mavcommon.MAV_AUTOPILOT_PX4
ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED = 0, 1, 2, 3


@pytest.fixture(scope="module")
def scenario():
    sc = load_config(CONFIG)
    return sc, scenario_cell_frame(sc)


def flysend_argv(cmdline: str) -> list[str]:
    """A README command line (``flysend ...``) as an argv: the installed ``flysend`` script."""
    argv = shlex.split(cmdline)
    assert argv[0] == "flysend"
    script = BIN / "flysend"
    head = [str(script)] if script.exists() else [sys.executable, "-m", "services.commands.cli"]
    return head + argv[1:]


class Sitl:
    """A ``flysend sitl`` process; ``ports`` are its links' local ports, in the order given."""

    def __init__(self, kind: str, *args: str, argv: list[str] | None = None) -> None:
        if argv is None:
            argv = [sys.executable, "-m", "services.commands.cli", "sitl", kind, "--config", str(CONFIG), *args]
        self.kind = kind
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                                     env=ENV)
        ready, _, _ = select.select([self.proc.stdout], [], [], 30)
        self.line = self.proc.stdout.readline() if ready else ""
        if " ready on " not in self.line:
            self.proc.kill()
            raise RuntimeError(f"sitl did not start: {self.line!r} {self.proc.stderr.read()}")
        self.ports = [int(u.rsplit(":", 1)[1]) for u in self.line.split(" ready on ", 1)[1].split()]

    def stop(self) -> str:
        self.proc.send_signal(signal.SIGINT)
        out, err = self.proc.communicate(timeout=10)
        assert self.proc.returncode == 0, err
        assert f"{self.kind} sysid" in out and out.rstrip().endswith("stopped"), out
        return out


@pytest.fixture
def sitls():
    started: list[Sitl] = []

    def start(kind: str, *args: str) -> Sitl:
        s = Sitl(kind, *args)
        started.append(s)
        return s

    yield start
    for s in started:
        if s.proc.poll() is None:
            s.stop()


def connect(port: int, sysid: int = 1):
    """pymavlink's mavutil, as a GCS script uses it (``udpout:`` to the SITL's ``udpin:`` GCS link)."""
    m = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
    m.mav.heartbeat_send(mavcommon.MAV_TYPE_GCS, mavcommon.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    hb = m.wait_heartbeat(timeout=10)
    assert hb is not None and hb.get_srcSystem() == sysid
    m.target_system, m.target_component = sysid, 1
    return m


def recv(m, pred, what: str, timeout: float = 20.0):
    deadline = time.monotonic() + timeout
    while (left := deadline - time.monotonic()) > 0:
        msg = m.recv_match(blocking=True, timeout=left)
        if msg is not None and msg.get_srcSystem() == m.target_system and pred(msg):
            return msg
    raise AssertionError(f"no {what} within {timeout} s")


def ack(m, command: int) -> int:
    return recv(m, lambda x: x.get_type() == "COMMAND_ACK" and x.command == command, f"ACK of {command}").result


def long(m, command: int, *params: float) -> int:
    p = list(params) + [0.0] * (7 - len(params))
    m.mav.command_long_send(m.target_system, 1, command, 0, *p)
    return ack(m, command)


def mode_is(m, name: str, timeout: float = 20.0):
    """The next HEARTBEAT whose mode pymavlink names ``name``."""
    return recv(m, lambda x: x.get_type() == "HEARTBEAT" and mavutil.mode_string_v10(x) == name,
                f"mode {name}", timeout)


# -- the README ------------------------------------------------------------------------


def readme_sitl_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    section = text.split("## Multi-process runs and ground stations", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```sh\n(.*?)```", section, re.S)
    return [ln.strip() for b in blocks for ln in b.splitlines() if ln.strip().startswith("flysend sitl")]


def test_the_readme_ground_station_commands_work_as_written(scenario):
    """The README's commands, verbatim: a GCS listening on 127.0.0.1:14550 (QGroundControl's and
    MAVProxy's port) sees a PX4 quadrotor in Hold, and pymavlink names the mode."""
    sc, frame = scenario
    cmds = readme_sitl_commands()
    assert any(c.endswith("--gcs udpout:127.0.0.1:14550") for c in cmds), cmds
    assert any("--speedup 5" in c for c in cmds), cmds
    for cmd in cmds:
        gcs = mavutil.mavlink_connection("udpin:127.0.0.1:14550", source_system=255, source_component=190)
        try:
            sitl = Sitl("uav", argv=flysend_argv(cmd))
            assert sitl.line.strip() == "uav sysid 1 ready on udpout:127.0.0.1:14550"
            hb = gcs.wait_heartbeat(timeout=10)
            assert (hb.type, hb.autopilot, gcs.flightmode) == (mavcommon.MAV_TYPE_QUADROTOR, PX4, "LOITER")
            pos = recv(gcs, lambda x: x.get_type() == "GLOBAL_POSITION_INT", "GLOBAL_POSITION_INT")
            assert frame.global_int_to_cell(pos.lat, pos.lon) == tuple(sc.team.supporter)
            sitl.stop()
        finally:
            gcs.close()


def test_a_standalone_sitl_needs_a_link_of_some_kind(capsys):
    from services.commands.cmd_sitl import main

    assert main(["uav", "--config", str(CONFIG)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("flysend: error:") and "--gcs" in err and err.count("\n") == 1


# -- identity, modes, commands (pymavlink) -------------------------------------------------


def test_pymavlink_sees_a_px4_quadrotor_and_flies_it_through_its_modes(sitls, scenario):
    """PX4 boots without RC into Hold (AUTO_LOITER); Takeoff climbs to MIS_TAKEOFF_ALT and switches to
    Hold; DO_REPOSITION flies to the position in Hold; Return climbs to RTL_RETURN_ALT, flies home,
    lands and disarms (COM_DISARM_LAND). Refused: manual modes without manual control
    (TEMPORARILY_REJECTED), a mode PX4 has not (DENIED), Mission without a mission
    (TEMPORARILY_REJECTED), disarming in the air (TEMPORARILY_REJECTED, unless forced with 21196).
    https://docs.px4.io/main/en/flight_modes_mc/, Commander.cpp."""
    sc, frame = scenario
    start = tuple(sc.team.supporter)
    sitl = sitls("uav", "--gcs", "udpin:127.0.0.1:0", "--speedup", "20")
    m = connect(sitl.ports[0])
    hb = mode_is(m, "LOITER")
    assert (hb.type, hb.autopilot) == (mavcommon.MAV_TYPE_QUADROTOR, PX4)
    assert hb.base_mode == 1 | 4 | 8 | 16  # CUSTOM_MODE, AUTO, GUIDED, STABILIZE; not SAFETY_ARMED
    assert hb.custom_mode == (4 << 16) | (3 << 24) and hb.system_status == mavcommon.MAV_STATE_STANDBY
    assert m.flightmode == "LOITER" and "LOITER" in m.mode_mapping()

    m.set_mode("MISSION")  # pymavlink's set_mode_px4: MAV_CMD_DO_SET_MODE(px4_map["MISSION"])
    assert ack(m, mavcommon.MAV_CMD_DO_SET_MODE) == TEMPORARILY_REJECTED  # no mission
    m.set_mode("POSCTL")
    assert ack(m, mavcommon.MAV_CMD_DO_SET_MODE) == TEMPORARILY_REJECTED  # no manual control input
    assert long(m, mavcommon.MAV_CMD_DO_SET_MODE, 1, 9, 0) == DENIED  # no PX4 main mode 9
    assert long(m, 31010, 1) == UNSUPPORTED

    m.arducopter_arm()
    assert ack(m, mavcommon.MAV_CMD_COMPONENT_ARM_DISARM) == ACCEPTED
    m.motors_armed_wait()
    hb = recv(m, lambda x: x.get_type() == "HEARTBEAT", "HEARTBEAT")
    assert hb.base_mode & 128 and hb.system_status == mavcommon.MAV_STATE_ACTIVE
    home = recv(m, lambda x: x.get_type() == "HOME_POSITION", "HOME_POSITION", 5)
    assert frame.global_int_to_cell(home.latitude, home.longitude) == start  # set where it was armed

    m.set_mode("TAKEOFF")
    assert ack(m, mavcommon.MAV_CMD_DO_SET_MODE) == ACCEPTED
    mode_is(m, "LOITER")  # takeoff complete: Hold
    pos = recv(m, lambda x: x.get_type() == "GLOBAL_POSITION_INT", "GLOBAL_POSITION_INT")
    assert pos.relative_alt == 2500  # MIS_TAKEOFF_ALT
    assert long(m, mavcommon.MAV_CMD_COMPONENT_ARM_DISARM, 0) == TEMPORARILY_REJECTED  # in the air

    # DO_REPOSITION as COMMAND_INT (as QGroundControl's "Go to location" and MAVSDK's goto_location).
    goal = (start[0] + 20, start[1] + 20)
    assert long(m, mavcommon.MAV_CMD_SET_MESSAGE_INTERVAL, mavcommon.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                100_000) == ACCEPTED
    lat, lon = frame.cell_to_global_int(*goal)
    m.mav.command_int_send(1, 1, mavcommon.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavcommon.MAV_CMD_DO_REPOSITION, 0, 0,
                           -1, mavcommon.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0, math.nan, lat, lon, 12.0)
    assert ack(m, mavcommon.MAV_CMD_DO_REPOSITION) == ACCEPTED
    # True velocities: one diagonal cell per step, 20 steps a second.
    v = frame.resolution_m * 20
    moving = recv(m, lambda x: x.get_type() == "GLOBAL_POSITION_INT" and (x.vx or x.vy), "a moving GLOBAL_POSITION_INT")
    assert (moving.vx, moving.vy) == (round(v * 100), round(v * 100)) and moving.hdg == 4500  # north-east
    lp = recv(m, lambda x: x.get_type() == "LOCAL_POSITION_NED" and (x.vx or x.vy), "a moving LOCAL_POSITION_NED")
    assert (lp.vx, lp.vy) == (pytest.approx(v), pytest.approx(v))
    att = recv(m, lambda x: x.get_type() == "ATTITUDE", "ATTITUDE")
    assert att.yaw == pytest.approx(math.pi / 4)  # heading from the motion
    hud = recv(m, lambda x: x.get_type() == "VFR_HUD" and x.groundspeed > 0, "VFR_HUD moving")
    assert hud.groundspeed == pytest.approx(v * math.sqrt(2), rel=1e-3) and hud.heading == 45
    at = recv(m, lambda x: x.get_type() == "GLOBAL_POSITION_INT" and frame.global_int_to_cell(x.lat, x.lon) == goal
              and x.relative_alt == 12000 and (x.vx, x.vy, x.vz) == (0, 0, 0), "arrival at the reposition target")
    assert at.hdg == 4500 and m.flightmode == "LOITER"

    # Return, as SET_MODE (pymavlink's set_mode_send with PX4's custom_mode): acknowledged like DO_SET_MODE.
    m.mav.set_mode_send(1, 1 | 4 | 8 | 16 | 128, (4 << 16) | (5 << 24))
    assert ack(m, mavcommon.MAV_CMD_DO_SET_MODE) == ACCEPTED
    climb = recv(m, lambda x: x.get_type() == "GLOBAL_POSITION_INT" and x.vz < 0, "climbing to RTL_RETURN_ALT")
    assert -round(3.0 * 20 * 100) <= climb.vz  # MPC_Z_VEL_MAX_UP per simulated second, 20 of them a second
    assert frame.global_int_to_cell(climb.lat, climb.lon) == goal  # climbs first, then flies home
    recv(m, lambda x: x.get_type() == "HEARTBEAT" and not x.base_mode & 128, "disarmed after landing", 30)
    pos = recv(m, lambda x: x.get_type() == "GLOBAL_POSITION_INT", "GLOBAL_POSITION_INT")
    assert frame.global_int_to_cell(pos.lat, pos.lon) == start and pos.relative_alt == 0
    es = recv(m, lambda x: x.get_type() == "EXTENDED_SYS_STATE", "EXTENDED_SYS_STATE")
    assert es.landed_state == mavcommon.MAV_LANDED_STATE_ON_GROUND
    assert mavutil.mode_string_v10(recv(m, lambda x: x.get_type() == "HEARTBEAT", "HEARTBEAT")) == "RTL"

    # NAV_TAKEOFF to an altitude (param7 AMSL), then NAV_LAND.
    m.arducopter_arm()
    assert ack(m, mavcommon.MAV_CMD_COMPONENT_ARM_DISARM) == ACCEPTED
    assert long(m, mavcommon.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                frame.alt_amsl(0.0) + 6.0) == ACCEPTED
    mode_is(m, "TAKEOFF", 5)
    mode_is(m, "LOITER")
    assert recv(m, lambda x: x.get_type() == "ALTITUDE", "ALTITUDE").altitude_relative == pytest.approx(6.0)
    assert long(m, mavcommon.MAV_CMD_SET_MESSAGE_INTERVAL, mavcommon.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
                50_000) == ACCEPTED
    assert long(m, mavcommon.MAV_CMD_NAV_LAND) == ACCEPTED
    recv(m, lambda x: x.get_type() == "EXTENDED_SYS_STATE" and x.landed_state == mavcommon.MAV_LANDED_STATE_LANDING,
         "landing")
    recv(m, lambda x: x.get_type() == "HEARTBEAT" and not x.base_mode & 128, "disarmed after landing", 30)
    assert m.flightmode == "LAND"
    m.close()


def test_pymavlink_drives_a_px4_rover_through_hold_reposition_and_return(sitls, scenario):
    """A PX4 rover: MAV_TYPE_GROUND_ROVER, Hold/Mission/Return/Offboard; no Takeoff or Land (DENIED as
    a mode, UNSUPPORTED as a command); Return drives home and stops there, armed
    (https://docs.px4.io/main/en/flight_modes_rover/)."""
    sc, frame = scenario
    start = tuple(sc.team.seekers[0][0])
    sitl = sitls("ugv", "--seeker", "1", "--gcs", "udpin:127.0.0.1:0", "--speedup", "20")
    m = connect(sitl.ports[0], sysid=2)
    hb = mode_is(m, "LOITER")
    assert (hb.type, hb.autopilot) == (mavcommon.MAV_TYPE_GROUND_ROVER, PX4)
    m.set_mode("TAKEOFF")
    assert ack(m, mavcommon.MAV_CMD_DO_SET_MODE) == DENIED
    assert long(m, mavcommon.MAV_CMD_NAV_TAKEOFF) == UNSUPPORTED
    assert long(m, mavcommon.MAV_CMD_NAV_LAND) == UNSUPPORTED
    from sim_vehicles.vehicle import ground_route
    from sim_vehicles.world import World

    world = World(sc.occ, phi_obs=sc.params.phi_obs)
    # A free cell whose shortest route is longer than the straight one (an obstacle in between).
    goal = next(c for c in ((x, y) for y in range(sc.height) for x in range(sc.width))
                if world.traversable(c) and (r := ground_route(world, start, c)) is not None
                and len(r) > abs(c[0] - start[0]) + abs(c[1] - start[1]) and 3 <= len(r) <= 25)
    lat, lon = frame.cell_to_global_int(*goal)
    m.mav.command_int_send(2, 1, mavcommon.MAV_FRAME_GLOBAL_INT, mavcommon.MAV_CMD_DO_REPOSITION, 0, 0,
                           -1, 1, 0, math.nan, lat, lon, math.nan)
    assert ack(m, mavcommon.MAV_CMD_DO_REPOSITION) == TEMPORARILY_REJECTED  # disarmed
    assert long(m, mavcommon.MAV_CMD_SET_MESSAGE_INTERVAL, mavcommon.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                10_000) == ACCEPTED
    m.arducopter_arm()
    assert ack(m, mavcommon.MAV_CMD_COMPONENT_ARM_DISARM) == ACCEPTED
    m.mav.command_int_send(2, 1, mavcommon.MAV_FRAME_GLOBAL_INT, mavcommon.MAV_CMD_DO_REPOSITION, 0, 0,
                           -1, 1, 0, math.nan, lat, lon, math.nan)
    assert ack(m, mavcommon.MAV_CMD_DO_REPOSITION) == ACCEPTED
    trail = [start]  # every cell: GLOBAL_POSITION_INT at 100 Hz, 20 steps a second
    while trail[-1] != goal:
        p = recv(m, lambda x: x.get_type() == "GLOBAL_POSITION_INT", "GLOBAL_POSITION_INT")
        c = frame.global_int_to_cell(p.lat, p.lon)
        if c != trail[-1]:
            assert abs(c[0] - trail[-1][0]) + abs(c[1] - trail[-1][1]) == 1 and world.traversable(c)
            trail.append(c)
    assert long(m, mavcommon.MAV_CMD_NAV_RETURN_TO_LAUNCH) == ACCEPTED
    mode_is(m, "RTL")
    recv(m, lambda x: x.get_type() == "GLOBAL_POSITION_INT" and frame.global_int_to_cell(x.lat, x.lon) == start,
         "back home")
    hb = recv(m, lambda x: x.get_type() == "HEARTBEAT", "HEARTBEAT")
    assert hb.base_mode & 128 and mavutil.mode_string_v10(hb) == "RTL"  # a rover stops, armed
    m.close()


# -- telemetry ----------------------------------------------------------------------------

PX4_NORMAL_RATES_HZ = {"HEARTBEAT": 1, "SYS_STATUS": 1, "EXTENDED_SYS_STATE": 1, "GPS_RAW_INT": 1,
                       "GLOBAL_POSITION_INT": 5, "LOCAL_POSITION_NED": 1, "ATTITUDE": 15, "VFR_HUD": 4,
                       "ALTITUDE": 1, "BATTERY_STATUS": 0.5, "HOME_POSITION": 0.5, "MISSION_CURRENT": 1}


def test_gcs_link_streams_px4s_default_set_at_its_rates_and_honours_requests(sitls):
    """PX4's default streams of a normal-mode link (PX4 SITL's GCS link) at their default rates;
    SET_MESSAGE_INTERVAL changes that link's rate, REQUEST_MESSAGE sends any message it can produce,
    both DENIED for one it cannot (mavlink_main.cpp, mavlink_receiver.cpp)."""
    sitl = sitls("uav", "--gcs", "udpin:127.0.0.1:0", "--gcs", "udpin:127.0.0.1:0")
    m = connect(sitl.ports[0])
    window = 6.0
    counts: dict[str, int] = {}
    ids = set()
    first = None
    end = time.monotonic() + window + 1.0
    while time.monotonic() < end:
        msg = m.recv_match(blocking=True, timeout=end - time.monotonic())
        if msg is None or msg.get_srcSystem() != 1:
            continue
        ids.add(msg.get_msgId())
        first = first if first is not None else time.monotonic()
        if first is not None and time.monotonic() - first <= window:
            counts[msg.get_type()] = counts.get(msg.get_type(), 0) + 1
    for name, hz in PX4_NORMAL_RATES_HZ.items():
        assert abs(counts.get(name, 0) - hz * window) <= max(1.5, 0.25 * hz * window), (name, counts)
    assert not ids & set(range(54000, 54006))  # the flysend dialect stays off a GCS link

    assert long(m, mavcommon.MAV_CMD_SET_MESSAGE_INTERVAL, mavcommon.MAVLINK_MSG_ID_GPS_RAW_INT, 100_000) == ACCEPTED
    m.mav.command_long_send(1, 1, mavcommon.MAV_CMD_GET_MESSAGE_INTERVAL, 0, 24, 0, 0, 0, 0, 0, 0)
    assert recv(m, lambda x: x.get_type() == "MESSAGE_INTERVAL" and x.message_id == 24, "MESSAGE_INTERVAL").interval_us \
        == 100_000
    t0 = recv(m, lambda x: x.get_type() == "GPS_RAW_INT", "GPS_RAW_INT")._timestamp
    n = 0
    while (t := recv(m, lambda x: x.get_type() == "GPS_RAW_INT", "GPS_RAW_INT")._timestamp) - t0 < 2.0:
        n += 1
    assert 15 <= n <= 25  # 10 Hz
    # The other GCS link keeps PX4's 1 Hz (streams are per link).
    other = connect(sitl.ports[1])
    m2 = [recv(other, lambda x: x.get_type() == "GPS_RAW_INT", "GPS_RAW_INT")._timestamp for _ in range(3)]
    assert m2[-1] - m2[0] > 1.5
    other.close()

    for msgid in (0, 1, 24, 30, 32, 33, 42, 49, 74, 141, 147, 148, 242, 245):
        assert long(m, mavcommon.MAV_CMD_REQUEST_MESSAGE, msgid) == ACCEPTED, msgid
        recv(m, lambda x, i=msgid: x.get_msgId() == i, f"message {msgid}")
        assert long(m, mavcommon.MAV_CMD_SET_MESSAGE_INTERVAL, msgid, 500_000) == ACCEPTED
    assert long(m, mavcommon.MAV_CMD_REQUEST_MESSAGE, 4242) == DENIED
    assert long(m, mavcommon.MAV_CMD_SET_MESSAGE_INTERVAL, 4242, 100_000) == DENIED
    m.mav.command_long_send(1, 1, mavcommon.MAV_CMD_GET_MESSAGE_INTERVAL, 0, 4242, 0, 0, 0, 0, 0, 0)
    assert recv(m, lambda x: x.get_type() == "MESSAGE_INTERVAL", "MESSAGE_INTERVAL").interval_us == 0  # not available
    assert long(m, mavcommon.MAV_CMD_REQUEST_PROTOCOL_VERSION) == UNSUPPORTED  # MAVLink 2 only, not negotiated
    m.close()


def test_the_simulated_battery_drains_while_armed(sitls):
    """PX4's simulated battery drains while armed over SIM_BAT_DRAIN seconds down to SIM_BAT_MIN_PCT
    (https://docs.px4.io/main/en/advanced_config/parameter_reference.html#SIM_BAT_DRAIN)."""
    sitl = sitls("uav", "--gcs", "udpin:127.0.0.1:0", "--speedup", "20")
    m = connect(sitl.ports[0])

    def battery():
        m.mav.command_long_send(1, 1, mavcommon.MAV_CMD_REQUEST_MESSAGE, 0, 147, 0, 0, 0, 0, 0, 0)
        return recv(m, lambda x: x.get_type() == "BATTERY_STATUS", "BATTERY_STATUS")

    full = battery()
    assert full.battery_remaining == 100 and full.voltages[:4] == [4050] * 4 and full.voltages[4] == 65535
    m.arducopter_arm()
    m.motors_armed_wait()
    for _ in range(3):
        recv(m, lambda x: x.get_type() == "HEARTBEAT", "HEARTBEAT")
    later = battery()
    assert 50 <= later.battery_remaining < 100 and later.voltages[0] < 4050 and later.current_consumed > 0
    sys_status = recv(m, lambda x: x.get_type() == "SYS_STATUS", "SYS_STATUS")
    assert sys_status.battery_remaining <= later.battery_remaining and sys_status.voltage_battery < 4 * 4050
    m.close()


def test_the_dialect_stays_on_the_companion_link_unless_asked(sitls):
    """FLYSEND_SENSOR_PATCH (54002) goes to the companion (--link), never to a --gcs link, unless
    --gcs-dialect; every stock tool would show it as UNKNOWN_54002."""
    for extra, gcs_gets_it in (((), False), (("--gcs-dialect",), True)):
        sitl = sitls("uav", "--lockstep", "--link", "udpin:127.0.0.1:0", "--gcs", "udpin:127.0.0.1:0", *extra)
        socks, mavs = [], []
        for port in sitl.ports:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            s.connect(("127.0.0.1", port))
            socks.append(s)
            mavs.append(flysend.MAVLink(None, srcSystem=255, srcComponent=190))
        companion = flysend.MAVLink(None, srcSystem=1, srcComponent=191)
        socks[1].send(mavs[1].heartbeat_encode(6, 8, 0, 0, 0).pack(mavs[1]))
        seen: list[set[int]] = [set(), set()]
        for k in range(3):
            socks[0].send(companion.flysend_step_encode(k, 0).pack(companion))
            deadline = time.monotonic() + 5
            while 54002 not in seen[0] or (gcs_gets_it and 54002 not in seen[1]) or time.monotonic() < deadline - 4:
                ready, _, _ = select.select(socks, [], [], max(0.0, deadline - time.monotonic()))
                if not ready:
                    break
                for s in ready:
                    i = socks.index(s)
                    for msg in mavs[i].parse_buffer(s.recv(65535)) or []:
                        seen[i].add(msg.get_msgId())
        assert 54002 in seen[0] and 32 in seen[0]
        assert (54002 in seen[1]) == gcs_gets_it and 32 in seen[1] and 0 in seen[1]
        for s in socks:
            s.close()
        sitl.stop()


# -- parameters -------------------------------------------------------------------------


def test_pymavlink_reads_and_sets_px4_parameters_bytewise(sitls):
    """PX4 names (MAV_SYS_ID, MAV_TYPE, MIS_TAKEOFF_ALT, ...) and PX4's bytewise encoding of integers,
    advertised as MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE in AUTOPILOT_VERSION
    (https://mavlink.io/en/services/parameter.html#parameter-encoding); pymavlink's mavparm sets them."""
    sitl = sitls("uav", "--gcs", "udpin:127.0.0.1:0")
    m = connect(sitl.ports[0])
    m.mav.command_long_send(1, 1, mavcommon.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
    av = recv(m, lambda x: x.get_type() == "AUTOPILOT_VERSION", "AUTOPILOT_VERSION")
    assert av.capabilities & mavcommon.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert not av.capabilities & mavcommon.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    assert av.capabilities & mavcommon.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    m.param_fetch_all()
    first = recv(m, lambda x: x.get_type() == "PARAM_VALUE", "PARAM_VALUE")
    params = {first.param_id: first}
    while len(params) < first.param_count:
        p = recv(m, lambda x: x.get_type() == "PARAM_VALUE", "PARAM_VALUE")
        params[p.param_id] = p

    def value(p):
        if p.param_type == mavcommon.MAV_PARAM_TYPE_INT32:
            return struct.unpack("<i", struct.pack("<f", p.param_value))[0]
        return p.param_value

    assert {k: value(p) for k, p in params.items() if k in ("MAV_SYS_ID", "MAV_TYPE", "SIM_BAT_ENABLE")} == \
        {"MAV_SYS_ID": 1, "MAV_TYPE": 2, "SIM_BAT_ENABLE": 1}
    assert params["MIS_TAKEOFF_ALT"].param_type == mavcommon.MAV_PARAM_TYPE_REAL32
    assert value(params["MIS_TAKEOFF_ALT"]) == pytest.approx(2.5)

    d = mavparm.MAVParmDict()
    assert d.mavset(m, "SIM_BAT_ENABLE", 0, parm_type=mavcommon.MAV_PARAM_TYPE_INT32)
    assert d.mavset(m, "MIS_TAKEOFF_ALT", 4.0)
    for name, want in (("SIM_BAT_ENABLE", 0), ("MIS_TAKEOFF_ALT", 4.0), ("MAV_SYS_ID", 1)):
        m.param_fetch_one(name)
        assert value(recv(m, lambda x, n=name: x.get_type() == "PARAM_VALUE" and x.param_id == n, name)) == want
    # A read-only parameter keeps its value (the parameter protocol's refusal: the value kept).
    m.param_set_send("MAV_SYS_ID", struct.unpack("<f", struct.pack("<i", 7))[0], mavcommon.MAV_PARAM_TYPE_INT32)
    assert value(recv(m, lambda x: x.get_type() == "PARAM_VALUE" and x.param_id == "MAV_SYS_ID", "MAV_SYS_ID")) == 1
    m.close()


# -- MAVProxy -----------------------------------------------------------------------------


class MavProxy:
    """MAVProxy (``mavproxy.py``) with its console on a pipe: commands in, text out."""

    def __init__(self, port: int, cwd: Path) -> None:
        self.proc = subprocess.Popen([str(BIN / "mavproxy.py"), f"--master=udpout:127.0.0.1:{port}",
                                      "--source-system=255", "--nodtr"],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     cwd=cwd, env=ENV)
        self.text = ""
        self.cond = threading.Condition()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        while chunk := os.read(self.proc.stdout.fileno(), 4096):
            with self.cond:
                self.text += chunk.decode("utf-8", "replace")
                self.cond.notify_all()

    def expect(self, pattern: str, timeout: float = 20.0, since: int = 0) -> re.Match:
        with self.cond:
            found: list[re.Match] = []

            def hit() -> bool:
                mt = re.compile(pattern).search(self.text, since)
                if mt:
                    found.append(mt)
                return bool(mt)

            if not self.cond.wait_for(hit, timeout):
                raise AssertionError(f"MAVProxy never printed {pattern!r}:\n{self.text[-3000:]}")
            return found[0]

    def do(self, command: str, pattern: str, timeout: float = 20.0) -> re.Match:
        with self.cond:
            since = len(self.text)
        self.proc.stdin.write((command + "\n").encode())
        self.proc.stdin.flush()
        return self.expect(pattern, timeout, since)

    def until(self, command: str, pattern: str, timeout: float = 20.0) -> re.Match:
        """``command`` again every 2 s (its answer is asynchronous) until MAVProxy prints ``pattern``."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                return self.do(command, pattern, min(2.0, max(0.1, deadline - time.monotonic())))
            except AssertionError:
                if time.monotonic() >= deadline:
                    raise

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:  # its console thread may ignore SIGTERM
            self.proc.kill()
            self.proc.wait(timeout=5)


def test_mavproxy_names_the_mode_reads_and_sets_parameters_and_commands_the_modes(sitls, tmp_path):
    """MAVProxy against a PX4: it names PX4's mode from the heartbeat, downloads the parameters and
    decodes PX4's bytewise integers (its param module does so for MAV_AUTOPILOT_PX4), sets them, and
    commands the modes with MAV_CMD_DO_SET_MODE(1, main, sub) — what pymavlink's set_mode_px4 sends
    (MAVProxy 1.8.75's own ``mode NAME`` hands pymavlink's px4_map tuple to set_mode and fails before
    sending anything, for PX4 too)."""
    sitl = sitls("uav", "--gcs", "udpin:127.0.0.1:0", "--speedup", "20")
    mp = MavProxy(sitl.ports[0], tmp_path)
    try:
        mp.expect(r"online system 1")
        mp.expect(r"Mode LOITER")
        mp.expect(r"Received (\d+) parameters")
        mp.do("param show MAV_SYS_ID", r"MAV_SYS_ID\s+1\b")
        mp.do("param show MAV_TYPE", r"MAV_TYPE\s+2\b")
        mp.do("param set SIM_BAT_ENABLE 0", r"LOITER>")
        mp.until("param show SIM_BAT_ENABLE", r"SIM_BAT_ENABLE\s+0\b")
        mp.do("param set MIS_TAKEOFF_ALT 3.5", r"LOITER>")
        mp.until("param show MIS_TAKEOFF_ALT", r"MIS_TAKEOFF_ALT\s+3\.5")
        mp.do("long DO_SET_MODE 1 3 0", r"DO_SET_MODE: TEMPORARILY_REJECTED")  # POSCTL: no manual control
        mp.do("arm throttle", r"COMPONENT_ARM_DISARM: ACCEPTED")
        since = len(mp.text)
        mp.do("long DO_SET_MODE 1 4 2", r"DO_SET_MODE: ACCEPTED")
        mp.expect(r"Mode TAKEOFF", since=since)
        mp.expect(r"Takeoff complete", since=since)
        mp.expect(r"Mode LOITER", since=mp.expect(r"Mode TAKEOFF", since=since).end())
        since = len(mp.text)
        mp.do("long DO_SET_MODE 1 4 5", r"DO_SET_MODE: ACCEPTED")
        mp.expect(r"Mode RTL", since=since)
        mp.expect(r"Disarmed by landing", timeout=30, since=since)
        mp.expect(r"DISARMED", timeout=30, since=since)
    finally:
        mp.close()


# -- MAVSDK ---------------------------------------------------------------------------------

def test_mavsdk_reads_px4_parameters_and_flies_takeoff_goto_return_and_land(sitls, scenario):
    """MAVSDK (4.1, native) treats the vehicle as PX4: integer parameters read bytewise
    (get_param_int('MAV_SYS_ID') == 1), set and read back; action.takeoff/goto_location/
    return_to_launch/land/hold and telemetry.flight_mode as against PX4 SITL."""
    sc, frame = scenario
    x, y = sc.team.supporter
    goal = frame.cell_to_global(x + 12, y + 9)
    sitl = sitls("uav", "--gcs", "udpin:127.0.0.1:0", "--speedup", "10")
    run = subprocess.run([sys.executable, str(Path(__file__).parent / "mavsdk_px4_flight.py"),
                          f"udpout://127.0.0.1:{sitl.ports[0]}", json.dumps({"goal": goal})],
                         capture_output=True, text=True, timeout=110)
    lines = [ln for ln in run.stdout.splitlines() if ln.startswith("RESULT ")]
    assert lines, run.stdout + run.stderr
    out = json.loads(lines[-1][len("RESULT "):])
    assert out["connected"] and all(ok for _, ok in out["waits"]), out
    assert (out["MAV_SYS_ID"], out["MAV_TYPE"]) == (1, 2)
    assert out["set_MAV_SYS_ID"].startswith("ERROR")  # read-only here: refused, not ignored
    assert out["SIM_BAT_ENABLE"] == ["SUCCESS", 0, "SUCCESS", 1]
    assert out["takeoff_alt"] == ["SUCCESS", 5.0, 5.0] and out["rtl_alt"] == ["SUCCESS", 20.0]
    assert out["mode0"] == "HOLD" and out["bat0"] == 100.0
    assert frame.global_to_cell(*out["home"][:2]) == (x, y)
    assert (out["arm"], out["takeoff"], out["goto"], out["rtl"]) == ("SUCCESS",) * 4
    assert out["after_takeoff"] == ["HOLD", 5.0]
    mode, lat, lon, alt, max_speed, moving = out["after_goto"]
    assert mode == "HOLD" and frame.global_to_cell(lat, lon) == (x + 12, y + 9) and alt == pytest.approx(8.0)
    # True velocities: one cell per step, 10 steps a second, diagonal first (north-east), then east.
    v = frame.resolution_m * 10
    assert max_speed == pytest.approx(v * math.sqrt(2), rel=1e-3) and moving[0] >= 0 and moving[1] > 0
    assert out["disarm_in_air"].startswith("ERROR")  # PX4 refuses to disarm in the air
    mode, lat, lon, alt, armed = out["after_rtl"]
    assert mode == "RETURN_TO_LAUNCH" and frame.global_to_cell(lat, lon) == (x, y) and alt == 0.0 and not armed
    assert out["hold_on_ground"] == "SUCCESS" and out["land"] == "SUCCESS" and out["after_land"] == ["LAND", 0.0]
    modes = out["modes"]
    assert modes[:4] == ["HOLD", "TAKEOFF", "HOLD", "RETURN_TO_LAUNCH"] and modes[-1] == "LAND"
