"""`flysend conformance vehicle` against `flysend sitl uav|ugv` and against vehicles that each break one rule.

The SITLs run as real processes on loopback UDP (``--link udpin:127.0.0.1:0``: the port they print), the
checker as the real command line; the broken vehicles are the SITL with one patch each
(tests/conformance_fixtures/broken_vehicle.py). A run that passes must pass by the MAVLink guide, not
by today's SITL: :data:`KNOWN_SITL_GAPS` lists the checks the SITL fails, and why (none now).
"""
from __future__ import annotations

import json
import math
import os
import select
import struct
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega, common

from services.conformance import vehicle as CV
from services.conformance.link import Connection, Transport
from services.conformance.report import Report

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "terrain32.yaml"
FIXTURE = ROOT / "tests" / "conformance_fixtures" / "broken_vehicle.py"
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}

KNOWN_SITL_GAPS: set[str] = set()
"""Checks the SITL fails today, each with its reason. Empty since the PX4-faithful SITL (hil-gcs) was
merged: it reports true velocities (before, zero velocities failed telemetry.velocity_matches_motion)."""


def start_vehicle(kind: str = "uav", *extra: str, breaks: str | None = None) -> tuple[subprocess.Popen, int]:
    head = [sys.executable, str(FIXTURE), breaks] if breaks else [sys.executable, "-m", "services.commands.cli", "sitl"]
    seeker = ["--seeker", "1"] if kind == "ugv" else []
    proc = subprocess.Popen([*head, kind, *seeker, "--config", str(CONFIG), "--link", "udpin:127.0.0.1:0",
                             "--speedup", "5", *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=ROOT, env=ENV)
    ready, _, _ = select.select([proc.stdout], [], [], 30)
    line = proc.stdout.readline() if ready else ""
    if "ready on udpin:127.0.0.1:" not in line:
        proc.kill()
        raise RuntimeError(f"vehicle did not start: {line!r} {proc.stderr.read()}")
    return proc, int(line.split()[-1].rsplit(":", 1)[1])


def stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    proc.communicate(timeout=10)


def conformance(tmp_path: Path, port: int, *extra: str) -> tuple[int, dict, ET.Element, str]:
    j, x = tmp_path / "c.json", tmp_path / "c.xml"
    res = subprocess.run([sys.executable, "-m", "services.commands.cli", "conformance", "vehicle",
                          f"udpout:127.0.0.1:{port}", "--json", str(j), "--junit", str(x), *extra],
                         capture_output=True, text=True, cwd=ROOT, env=ENV, timeout=110)
    assert res.stderr == "", res.stderr
    return res.returncode, json.loads(j.read_text()), ET.parse(x).getroot(), res.stdout


def failed(report: dict) -> set[str]:
    return {c["name"] for c in report["checks"] if not c["passed"] and c.get("required", True)}


def check_outputs(rc: int, report: dict, junit: ET.Element, table: str) -> None:
    assert set(report) >= {"passed", "checks"} and isinstance(report["passed"], bool)
    for c in report["checks"]:
        assert set(c) >= {"name", "passed", "detail"}
        assert c["spec"].startswith("https://mavlink.io/en/"), c
    assert rc == (0 if report["passed"] else 1)
    assert report["passed"] == (not failed(report))
    cases = junit.findall("./testsuite/testcase")
    assert [c.get("name") for c in cases] == [c["name"] for c in report["checks"]]
    assert {c.get("name") for c in cases if c.find("failure") is not None} == failed(report)
    for c in report["checks"]:
        assert c["name"] in table
    assert table.rstrip().endswith("warnings)")


def test_sitl_uav_conforms(tmp_path):
    proc, port = start_vehicle("uav")
    try:
        rc, report, junit, table = conformance(tmp_path, port)
    finally:
        stop(proc)
    check_outputs(rc, report, junit, table)
    assert failed(report) == KNOWN_SITL_GAPS, table
    names = {c["name"] for c in report["checks"]}
    for group in ("heartbeat", "command", "mission", "param", "telemetry"):
        assert any(n.startswith(group + ".") for n in names), group
    assert {"mission.invalid_latitude", "mission.invalid_altitude", "mission.invalid_sequence",
            "mission.second_client_denied", "mission.item_reached", "param.encoding", "safety.final_state"} <= names


def test_sitl_ugv_conforms_with_signing(tmp_path):
    key = tmp_path / "key.hex"
    key.write_text(os.urandom(32).hex() + "\n")
    proc, port = start_vehicle("ugv", "--signing-key-file", str(key))
    try:
        rc, report, junit, table = conformance(tmp_path, port, "--signing-key-file", str(key))
    finally:
        stop(proc)
    check_outputs(rc, report, junit, table)
    assert failed(report) == KNOWN_SITL_GAPS, table
    signing = {c["name"]: c["passed"] for c in report["checks"] if c["name"].startswith("signing.")}
    assert signing == {"signing.vehicle_signs": True, "signing.signed_accepted": True,
                       "signing.unsigned_refused": True, "signing.wrong_key_refused": True,
                       "signing.replay_refused": True}


BROKEN = [
    # (break, --only groups, the checks that must fail, and only those)
    ("no_mission", "mission", {"mission.supported"}),
    ("accept_all", "command", {"command.unsupported", "command.refused_not_accepted"}),
    ("arm_ignored", "command", {"command.arm"}),
    ("float_cast_bytewise", "param", {"param.encoding"}),
    ("impossible_items_accepted", "mission",
     {"mission.invalid_latitude", "mission.invalid_longitude", "mission.invalid_altitude"}),
    ("unsigned_accepted", "signing", {"signing.unsigned_refused", "signing.wrong_key_refused", "signing.replay_refused"}),
]


@pytest.mark.parametrize("breaks,groups,expected", BROKEN, ids=[b[0] for b in BROKEN])
def test_a_vehicle_breaking_one_rule_fails_that_check(tmp_path, breaks, groups, expected):
    extra: list[str] = []
    if groups == "signing":
        key = tmp_path / "key.hex"
        key.write_text(os.urandom(32).hex())
        extra = ["--signing-key-file", str(key)]
    proc, port = start_vehicle("uav", *extra, breaks=breaks)
    try:
        rc, report, junit, table = conformance(tmp_path, port, "--only", groups, *extra)
    finally:
        stop(proc)
    check_outputs(rc, report, junit, table)
    assert rc == 1
    assert failed(report) == expected, table
    assert next(c for c in report["checks"] if c["name"] == "safety.final_state")["passed"]


def test_never_leaves_the_vehicle_armed_or_in_a_mission(monkeypatch):
    """Interrupted mid-flight (armed, mission running), the checker still holds, disarms and clears."""
    proc, port = start_vehicle("uav", "--speedup", "1")
    try:
        def interrupted(self):
            assert self.armed() is True and self.mission_by_us
            raise KeyboardInterrupt

        monkeypatch.setattr(CV.VehicleChecker, "motion_checks", interrupted)
        report = Report("conformance vehicle", "test")
        conn = Connection(Transport(f"udpout:127.0.0.1:{port}"))
        checker = CV.VehicleChecker(conn, CV.Options(groups=("telemetry",), flight_timeout_s=0.5), report)
        with pytest.raises(KeyboardInterrupt):
            checker.run()
        conn.close()
        assert report.get("safety.final_state").passed, report.table()
        # A second, independent ground station sees a disarmed vehicle with no mission.
        gcs = Connection(Transport(f"udpout:127.0.0.1:{port}"), sysid=250)
        try:
            gcs.heartbeat()
            t = time.monotonic()
            assert gcs.pump(5.0, lambda: any(m.get_type() == "HEARTBEAT" for s, m in gcs.history if s > t + 0.01))
            hb = [m for s, m in gcs.history if m.get_type() == "HEARTBEAT"][-1]
            assert not hb.base_mode & common.MAV_MODE_FLAG_SAFETY_ARMED
            gcs.send(common.MAVLink_mission_request_list_message(1, 1, 0))
            assert gcs.pump(3.0, lambda: any(m.get_type() == "MISSION_COUNT" for _, m in gcs.history))
            assert [m for _, m in gcs.history if m.get_type() == "MISSION_COUNT"][-1].count == 0
        finally:
            gcs.close()
    finally:
        stop(proc)


@pytest.mark.parametrize("args,needle", [
    (["udpin:10.1.2.3:14550"], "10.1.2.3 is not a loopback address"),
    (["serial:/dev/ttyS0:57600"], "expected udpin:HOST:PORT"),
    (["udpin:127.0.0.1:14550", "--only", "mission,bogus"], "--only: unknown group bogus"),
    (["udpin:127.0.0.1:14550", "--json", "/"], "is a directory"),
    (["udpin:127.0.0.1:14550", "--signing-key-file", "/nonexistent/key"], "signing key file"),
])
def test_bad_input_is_one_line_and_exit_2(args, needle, capsys):
    from services.commands.cli import main

    assert main(["conformance", "vehicle", *args]) == 2
    err = capsys.readouterr().err
    assert needle in err and len(err.strip().splitlines()) == 1, err


def test_the_probe_command_and_frame_are_undefined():
    assert CV.UNDEFINED_COMMAND not in common.enums["MAV_CMD"]
    assert CV.UNDEFINED_COMMAND not in ardupilotmega.enums["MAV_CMD"]
    assert CV.UNDEFINED_FRAME not in common.enums["MAV_FRAME"]


def _bytewise(v: int, ptype: int) -> float:
    fmt = CV.INT_PARAM_TYPES[ptype]
    return struct.unpack("<f", struct.pack(fmt, v).ljust(4, b"\0"))[0]


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_bytewise_and_c_cast_encodings_are_told_apart(data):
    ptype = data.draw(st.sampled_from(sorted(CV.INT_PARAM_TYPES)))
    fmt = CV.INT_PARAM_TYPES[ptype]
    bits = struct.calcsize(fmt) * 8
    signed = fmt[1].islower()
    lo, hi = (-(2 ** (bits - 1)), 2 ** (bits - 1) - 1) if signed else (0, 2 ** bits - 1)
    # Typical parameter values: the bytewise float of a small integer is a denormal (or a quiet NaN).
    v = data.draw(st.integers(max(lo, -(2 ** 22)), min(hi, 2 ** 24 - 1)))
    f = _bytewise(v, ptype)
    assert CV.decode_bytewise(f, ptype) == v
    assert not CV.looks_float_cast(f)
    assert CV.looks_float_cast(float(v)) == (v != 0)
    assert not math.isnan(float(v))


def test_a_vehicle_on_tcp(tmp_path):
    """The tcp:HOST:PORT form: a TCP server in front of the SITL's UDP port (as PX4's and ArduPilot's SITLs offer TCP)."""
    import socket
    import threading

    proc, port = start_vehicle("ugv")
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    done = threading.Event()

    def bridge() -> None:
        conn, _ = srv.accept()
        conn.settimeout(0.02)
        udp.settimeout(0.02)
        while not done.is_set():
            try:
                data = conn.recv(65536)
                if not data:
                    return
                udp.sendto(data, ("127.0.0.1", port))
            except socket.timeout:
                pass
            try:
                conn.sendall(udp.recv(65536))
            except socket.timeout:
                pass
        conn.close()

    t = threading.Thread(target=bridge, daemon=True)
    t.start()
    try:
        j = tmp_path / "c.json"
        res = subprocess.run([sys.executable, "-m", "services.commands.cli", "conformance", "vehicle",
                              f"tcp:127.0.0.1:{srv.getsockname()[1]}", "--only", "heartbeat,param", "--json", str(j)],
                             capture_output=True, text=True, cwd=ROOT, env=ENV, timeout=110)
        report = json.loads(j.read_text())
        assert res.returncode == 0 and report["passed"], res.stdout + res.stderr
        assert {"heartbeat.rate", "param.list", "param.encoding"} <= {c["name"] for c in report["checks"]}
    finally:
        done.set()
        t.join(5)
        srv.close()
        udp.close()
        stop(proc)
