"""Ground stations against `flysend sitl uav`: a pymavlink-scripted one and MAVSDK.

Both connect to a free-running SITL (the terrain32 scenario) over loopback UDP,
upload a mission, download it back unchanged, arm, start it and see every item
reached. The scripted GCS knows only common.xml (pymavlink's stock
``dialects.v20.common``), as a third-party GCS would, and replays what
QGroundControl sends on connect.

The MAVSDK test needs the ``mavsdk`` package (4.x, the native binding, tested
with 4.1.0). It runs in a subprocess with this interpreter when ``mavsdk`` is
importable, or with the interpreter named by ``FLYSEND_GCS_PYTHON``; otherwise
it is skipped.
"""
from __future__ import annotations

import importlib.util
import json
import math
import os
import select
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavcommon

from services.runtime.config import load_config
from sim_vehicles.sitl import scenario_cell_frame

pytestmark = pytest.mark.timeout(90)

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "terrain32.yaml"
GCS_SYSID, GCS_COMPID = 255, 190


@pytest.fixture(scope="module")
def frame():
    return scenario_cell_frame(load_config(CONFIG))


def start_sitl(*extra: str) -> tuple[subprocess.Popen, int]:
    proc = subprocess.Popen([sys.executable, "-m", "services.commands.cli", "sitl", "uav", "--config", str(CONFIG),
                             "--gcs", "udpin:127.0.0.1:0", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    ready, _, _ = select.select([proc.stdout], [], [], 30)
    line = proc.stdout.readline() if ready else ""
    if "uav sysid 1 ready on udpin:127.0.0.1:" not in line:
        proc.kill()
        raise RuntimeError(f"sitl did not start: {line!r} {proc.stderr.read()}")
    return proc, int(line.rsplit(":", 1)[1])


@pytest.fixture
def sitl():
    proc, port = start_sitl("--speedup", "20")
    yield port
    proc.terminate()
    out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert "uav sysid 1 stopped" in out


class ScriptedGcs:
    """A ground station written against pymavlink's stock common.xml bindings."""

    def __init__(self, port: int, sysid: int = 1) -> None:
        self.sysid = sysid
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.addr = ("127.0.0.1", port)
        self.mav = mavcommon.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)
        self.parser = mavcommon.MAVLink(None)
        self.seen: list = []

    def send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), self.addr)
        self.mav.seq = (self.mav.seq + 1) % 256

    def recv(self, timeout: float = 5.0):
        """Messages from the vehicle until ``timeout`` of silence from it (generator)."""
        while True:
            last = time.monotonic()
            r, _, _ = select.select([self.sock], [], [], timeout)
            if not r:
                return
            data = self.sock.recv(65535)
            for m in self.parser.parse_buffer(data) or []:
                if m.get_type() == "BAD_DATA" or m.get_srcSystem() != self.sysid or m.get_srcComponent() != 1:
                    if time.monotonic() - last > timeout:
                        return
                    continue
                self.seen.append(m)
                yield m

    def wait(self, pred, timeout: float = 5.0, what: str = ""):
        deadline = time.monotonic() + timeout
        for m in self.recv(timeout):
            if pred(m):
                return m
            if time.monotonic() > deadline:
                break
        raise AssertionError(f"no {what} within {timeout} s")

    def command(self, cmd: int, *params: float) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        self.send(self.mav.command_long_encode(self.sysid, 1, cmd, 0, *p))
        ack = self.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd, what=f"ACK of {cmd}")
        assert (ack.target_system, ack.target_component) == (GCS_SYSID, GCS_COMPID)
        return ack.result

    def close(self) -> None:
        self.sock.close()


def _same(a, b) -> bool:
    return a == b or (isinstance(a, float) and math.isnan(a) and math.isnan(b))


FIELDS = ("seq", "frame", "command", "autocontinue", "param1", "param2", "param3", "param4", "x", "y", "z",
          "mission_type")


def test_scripted_gcs_connects_uploads_downloads_and_sees_every_item_reached(sitl, frame):
    gcs = ScriptedGcs(sitl)
    try:
        # QGroundControl's connect sequence.
        gcs.send(gcs.mav.heartbeat_encode(6, 8, 0, 0, 4, 3))  # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID
        hb = gcs.wait(lambda m: m.get_type() == "HEARTBEAT", what="HEARTBEAT")
        assert (hb.type, hb.autopilot, hb.get_srcComponent()) == (2, 12, 1)  # quadrotor, PX4, autopilot
        assert gcs.command(512, 148) == 0  # REQUEST_MESSAGE AUTOPILOT_VERSION
        av = gcs.wait(lambda m: m.get_type() == "AUTOPILOT_VERSION", what="AUTOPILOT_VERSION")
        assert av.capabilities & 4 and av.capabilities & 8192  # MISSION_INT, MAVLINK2
        assert gcs.command(520, 1) == 0
        assert gcs.command(512, 242) == 0  # HOME_POSITION
        home = gcs.wait(lambda m: m.get_type() == "HOME_POSITION", what="HOME_POSITION")
        # PX4: home is where the vehicle stands (and is armed); the local origin (--home) is GPS_GLOBAL_ORIGIN.
        assert frame.global_int_to_cell(home.latitude, home.longitude) == (7, 7)
        assert gcs.command(512, 49) == 0
        origin = gcs.wait(lambda m: m.get_type() == "GPS_GLOBAL_ORIGIN", what="GPS_GLOBAL_ORIGIN")
        assert (origin.latitude, origin.longitude) == (round(frame.home_lat_deg * 1e7), round(frame.home_lon_deg * 1e7))
        assert gcs.command(511, 33, 10_000) == 0  # GLOBAL_POSITION_INT at 100 Hz: every cell at 20 steps/s
        assert gcs.command(519) == 3       # REQUEST_PROTOCOL_VERSION: unsupported, but answered
        assert gcs.command(31010, 1, 2) == 3  # a user command nobody implements
        gcs.send(gcs.mav.param_request_list_encode(1, 1))
        first = gcs.wait(lambda m: m.get_type() == "PARAM_VALUE", what="PARAM_VALUE")
        names = {first.param_id}
        for _ in range(first.param_count - 1):
            names.add(gcs.wait(lambda m: m.get_type() == "PARAM_VALUE", what="PARAM_VALUE").param_id)
        assert len(names) == first.param_count and "MAV_SYS_ID" in names
        # MAVLink FTP (MAVProxy asks for @PARAM/param.pck first): a NAK, not silence.
        payload = [7, 0, 0, 4, 0, 0, 0, 0, 0, 0, 0, 0] + [0] * 239  # seq 7, OpenFileRO
        gcs.send(gcs.mav.file_transfer_protocol_encode(0, 1, 1, payload))
        ftp = gcs.wait(lambda m: m.get_type() == "FILE_TRANSFER_PROTOCOL", what="FTP reply")
        assert (ftp.payload[0], ftp.payload[3], ftp.payload[5]) == (8, 129, 4)  # seq + 1, NAK, OpenFileRO
        gcs.send(gcs.mav.mission_request_list_encode(1, 1, 0))
        assert gcs.wait(lambda m: m.get_type() == "MISSION_COUNT", what="MISSION_COUNT").count == 0

        # Upload: home-like item in frame GLOBAL (as MAVProxy's WPL line 0), a DO command, a
        # LOCAL_NED item, GLOBAL_RELATIVE_ALT_INT items with NaN yaw (as MAVSDK).
        cells = [(7, 7), (9, 8), (12, 12), (12, 15), (10, 15)]
        items = []
        lat, lon = frame.cell_to_global_int(*cells[0])
        items.append(mavcommon.MAVLink_mission_item_int_message(1, 1, 0, 0, 16, 1, 1, 0, 0, 0, 0, lat, lon, 488.0, 0))
        items.append(mavcommon.MAVLink_mission_item_int_message(1, 1, 1, 2, 178, 0, 1, 1, 5.0, -1, 0, 0, 0, 0, 0))
        north, east, _ = frame.cell_to_local_ned(*cells[1])
        items.append(mavcommon.MAVLink_mission_item_int_message(1, 1, 2, 1, 16, 0, 1, 0, 0, 0, 0,
                                                                round(north * 1e4), round(east * 1e4), -10.0, 0))
        for c in cells[2:]:
            lat, lon = frame.cell_to_global_int(*c)
            items.append(mavcommon.MAVLink_mission_item_int_message(1, 1, len(items), 6, 16, 0, 1, 0, 0, 0,
                                                                    float("nan"), lat, lon, 10.0, 0))
        gcs.send(gcs.mav.mission_count_encode(1, 1, len(items), 0))
        while True:
            m = gcs.wait(lambda m: m.get_type() in ("MISSION_REQUEST_INT", "MISSION_ACK"), what="mission request")
            if m.get_type() == "MISSION_ACK":
                assert m.type == 0, m
                break
            gcs.send(items[m.seq])

        # Download it back: unchanged, field for field.
        gcs.send(gcs.mav.mission_request_list_encode(1, 1, 0))
        n = gcs.wait(lambda m: m.get_type() == "MISSION_COUNT", what="MISSION_COUNT").count
        assert n == len(items)
        got = []
        for seq in range(n):
            gcs.send(gcs.mav.mission_request_int_encode(1, 1, seq, 0))
            got.append(gcs.wait(lambda m: m.get_type() == "MISSION_ITEM_INT" and m.seq == seq, what=f"item {seq}"))
        gcs.send(gcs.mav.mission_ack_encode(1, 1, 0, 0))
        for a, b in zip(items, got):
            assert all(_same(getattr(a, f), getattr(b, f)) for f in FIELDS), (a, b)
        assert [b.current for b in got] == [1, 0, 0, 0, 0, 0]

        assert gcs.command(300, n, n) == 2  # MISSION_START from an item it has not: denied
        # PX4's MISSION_START switches to Mission and arms (src/modules/commander/Commander.cpp).
        assert gcs.command(300, 0, n - 1) == 0
        hb = gcs.wait(lambda m: m.get_type() == "HEARTBEAT", what="HEARTBEAT")
        assert hb.base_mode & 128 and hb.custom_mode == (4 << 16) | (4 << 24)  # armed, AUTO/MISSION
        reached, cells_seen = [], []
        deadline = time.monotonic() + 20
        for m in gcs.recv(5.0):
            if m.get_type() == "MISSION_ITEM_REACHED":
                reached.append(m.seq)
            elif m.get_type() == "GLOBAL_POSITION_INT":
                c = frame.global_int_to_cell(m.lat, m.lon)
                if not cells_seen or cells_seen[-1] != c:
                    cells_seen.append(c)
            elif m.get_type() == "MISSION_CURRENT" and m.seq == n:
                assert m.mission_state == 5  # COMPLETE
                break
            assert time.monotonic() < deadline
        last = gcs.wait(lambda m: m.get_type() == "GLOBAL_POSITION_INT", what="GLOBAL_POSITION_INT")
        c = frame.global_int_to_cell(last.lat, last.lon)
        cells_seen += [c] if cells_seen[-1] != c else []
        assert reached == list(range(n))
        assert cells_seen[0] == (7, 7) and cells_seen[-1] == cells[-1]
        assert all(max(abs(a[0] - b[0]), abs(a[1] - b[1])) == 1 for a, b in zip(cells_seen, cells_seen[1:]))
        for c in cells:
            assert c in cells_seen
    finally:
        gcs.close()


def test_scripted_gcs_ugv_refuses_and_says_so(frame):
    proc = subprocess.Popen([sys.executable, "-m", "services.commands.cli", "sitl", "ugv", "--seeker", "1", "--config",
                             str(CONFIG), "--link", "udpin:127.0.0.1:0", "--lockstep"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        line = proc.stdout.readline()
        assert line.startswith("ugv sysid 2 ready on udpin:127.0.0.1:"), line + proc.stderr.read()
        gcs = ScriptedGcs(int(line.rsplit(":", 1)[1]), sysid=2)
        gcs.send(gcs.mav.heartbeat_encode(6, 8, 0, 0, 4, 3))
        hb = gcs.wait(lambda m: m.get_type() == "HEARTBEAT", what="HEARTBEAT")
        assert hb.type == 10  # MAV_TYPE_GROUND_ROVER
        sc = load_config(CONFIG)
        x, y = sc.team.seekers[0][0]
        north, east, _ = frame.cell_to_local_ned(x + 1, y + 1)
        gcs.send(gcs.mav.set_position_target_local_ned_encode(0, 2, 1, 1, 0b110111111000, north, east, 0,
                                                              0, 0, 0, 0, 0, 0, 0, 0))
        txt = gcs.wait(lambda m: m.get_type() == "STATUSTEXT", what="STATUSTEXT")
        assert txt.severity == 4 and f"({x + 2}, {y + 2})" in txt.text and "neighbour" in txt.text
        gcs.close()
    finally:
        proc.send_signal(signal.SIGINT)  # Ctrl-C: a clean stop too
        out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0 and "ugv sysid 2 stopped" in out, err


# -- MAVSDK ----------------------------------------------------------------------------

MAVSDK_SCRIPT = r"""
import json, sys, threading
from mavsdk import Mavsdk, Configuration, ComponentType
from mavsdk.plugins.mission_raw import MissionRaw, MissionItem
from mavsdk.plugins.action import Action
url, spec = sys.argv[1], json.loads(sys.argv[2])
m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
out = {"connection": int(m.add_any_connection(url))}
system = m.first_autopilot(15.0)
out["connected"] = system is not None
if system is not None:
    mr, act = MissionRaw(system), Action(system)
    items = [MissionItem(i, 6, 16, int(i == 0), 1, 0.0, 0.0, 0.0, float("nan"), x, y, 10.0, 0)
             for i, (x, y) in enumerate(spec)]
    out["upload"] = mr.upload_mission(items).name
    out["download"] = [[d.seq, d.frame, d.command, d.current, d.autocontinue, d.param1, d.param2, d.param3,
                        repr(d.param4), d.x, d.y, d.z, d.mission_type] for d in mr.download_mission()]
    progress, done = [], threading.Event()
    def on_progress(p, ud):
        progress.append([p.current, p.total])
        if p.total and p.current == p.total:
            done.set()
    mr.subscribe_mission_progress(on_progress)
    out["arm"] = act.arm().name
    out["start"] = mr.start_mission().name
    out["finished"] = done.wait(30)
    out["progress"] = progress
print("RESULT " + json.dumps(out), flush=True)
m.destroy()
"""


def _mavsdk_python() -> str | None:
    if importlib.util.find_spec("mavsdk") is not None:
        return sys.executable
    return os.environ.get("FLYSEND_GCS_PYTHON") or None


@pytest.mark.skipif(_mavsdk_python() is None,
                    reason="MAVSDK-Python (pip package 'mavsdk' 4.x) is not installed; "
                           "or set FLYSEND_GCS_PYTHON to an interpreter that has it")
def test_mavsdk_uploads_downloads_and_completes_the_mission(sitl, frame):
    cells = [(7, 7), (8, 9), (11, 11), (11, 14), (6, 14)]
    spec = [list(frame.cell_to_global_int(*c)) for c in cells]
    run = subprocess.run([_mavsdk_python(), "-c", MAVSDK_SCRIPT, f"udpout://127.0.0.1:{sitl}", json.dumps(spec)],
                         capture_output=True, text=True, timeout=75)
    lines = [ln for ln in run.stdout.splitlines() if ln.startswith("RESULT ")]
    assert lines, run.stdout + run.stderr
    out = json.loads(lines[-1][len("RESULT "):])
    assert out["connected"], out
    assert out["upload"].endswith("SUCCESS") and out["arm"].endswith("SUCCESS") and out["start"].endswith("SUCCESS")
    want = [[i, 6, 16, int(i == 0), 1, 0.0, 0.0, 0.0, "nan", x, y, 10.0, 0] for i, (x, y) in enumerate(spec)]
    assert out["download"] == want
    assert out["finished"], out["progress"]
    assert out["progress"][-1] == [len(cells), len(cells)]
    currents = [c for c, _ in out["progress"]]
    assert currents == sorted(currents)


# -- the command line -------------------------------------------------------------------


@pytest.mark.parametrize("argv,message", [
    (["uav", "--link", "udpin:0.0.0.0:14550"], "0.0.0.0 is not a loopback address"),
    (["uav", "--link", "udpin:10.1.2.3:14550", "--allow-any-interface", "--link", "tcp:1:2"],
     "expected udpin:HOST:PORT or udpout:HOST:PORT"),
    (["uav", "--link", "udpout:127.0.0.1:0"], "port 0 is out of range"),
    (["ugv", "--link", "udpin:127.0.0.1:0"], "--seeker: required for a ugv (1..3)"),
    (["ugv", "--seeker", "4", "--link", "udpin:127.0.0.1:0"], "--seeker: 4 is not a seeker"),
    (["uav", "--seeker", "1", "--link", "udpin:127.0.0.1:0"], "--seeker: only for a ugv"),
    (["uav", "--home", "91,0", "--link", "udpin:127.0.0.1:0"], "home_lat_deg"),
    (["uav", "--home", "north", "--link", "udpin:127.0.0.1:0"], "--home: expected LAT,LON[,ALT]"),
])
def test_sitl_user_errors_are_one_line(argv, message, capsys):
    from services.commands.cmd_sitl import main

    assert main([*argv, "--config", str(CONFIG)]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and err.startswith("flysend: error:")


@pytest.mark.parametrize("trial", [None, 0, 5])
def test_sitl_start_cells_come_from_the_team(trial):
    import argparse

    from services.commands.cli import OneLineParser
    from services.runtime.config import trial_team
    from services.commands.cmd_sitl import build_vehicle, register

    parser = OneLineParser(prog="flysend")
    register(parser.add_subparsers(dest="command"))
    sc = load_config(CONFIG)
    team = sc.team if trial is None else trial_team(sc, trial)
    extra = [] if trial is None else ["--trial", str(trial)]
    for kind, seeker, start, n in [("uav", None, team.supporter, sc.params.n_h),
                                   ("ugv", 2, team.seekers[1][0], sc.params.n_s)]:
        argv = ["sitl", kind, "--config", str(CONFIG), "--link", "udpin:127.0.0.1:0", *extra]
        args: argparse.Namespace = parser.parse_args(argv + ([] if seeker is None else ["--seeker", str(seeker)]))
        v = build_vehicle(args)
        assert (v.kind, v.pos, v.n_sense) == (kind, tuple(start), n)
        assert (v.sysid, v.agent) == ((1, 0) if kind == "uav" else (3, 2))
