"""MAVLink 2 signing on the vehicle links: a GCS without the key commands nothing.

Real ``flysend sitl`` processes (lockstep, so nothing moves unless a
FLYSEND_STEP is accepted) on free loopback ports; ground stations are
pymavlink MAVLink 2 objects of the flysend dialect on their own UDP sockets.

Synchronisation without sleeping: the SITL reads one socket, and a datagram
sent on loopback is in its queue when ``sendto`` returns, so once the SITL
answers a keyed GCS's command it has processed every datagram sent before it
(the attacker's included). The attack itself is first shown to work against
an unsigned SITL, so "nothing changed" is not "the attack was a no-op".
"""
from __future__ import annotations

import json
import os
import select
import socket
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from protocol.dialect import flysend
from protocol.mavlink_link import SIGNING_EPOCH_UNIX_S, MavlinkVehicleLink
from protocol.mission import FRAME_GLOBAL_RELATIVE_ALT_INT, MissionClient, MissionItem, TransferState
from protocol.vehicle_link import VehicleLinkError
from services.runtime.config import load_config
from sim_vehicles.sitl import scenario_cell_frame

pytestmark = pytest.mark.timeout(60)

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "terrain32.yaml"
KEY = bytes.fromhex("5e" * 16 + "a1" * 16)
WRONG_KEY = bytes.fromhex("5e" * 16 + "a2" * 16)
GCS_SYSID, GCS_COMPID = 255, 190
UAV = 1
CMD_ARM, CMD_MISSION_START, CMD_REQUEST_MESSAGE, CMD_DO_SET_MODE = 400, 300, 512, 176
MSG_HEARTBEAT, MSG_LOCAL_POSITION_NED = 0, 32
ARMED = 128


@pytest.fixture(scope="module")
def scenario():
    sc = load_config(CONFIG)
    return sc, scenario_cell_frame(sc)


def start_sitl(*extra: str, key: bytes | None = None, kind: str = "uav") -> tuple[subprocess.Popen, int]:
    env = {k: v for k, v in os.environ.items() if k != "FLYSEND_SIGNING_KEY"}
    env["PYTHONPATH"] = str(ROOT)
    if key is not None:
        env["FLYSEND_SIGNING_KEY"] = key.hex()
    proc = subprocess.Popen([sys.executable, "-m", "services.commands.cli", "sitl", kind, "--config", str(CONFIG),
                             "--link", "udpin:127.0.0.1:0", "--lockstep", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)
    ready, _, _ = select.select([proc.stdout], [], [], 30)
    line = proc.stdout.readline() if ready else ""
    if " ready on udpin:127.0.0.1:" not in line:
        proc.kill()
        raise RuntimeError(f"sitl did not start: {line!r} {proc.stderr.read()}")
    return proc, int(line.rsplit(":", 1)[1])


def stop_sitl(proc: subprocess.Popen) -> dict:
    """Stop the SITL; the counters it printed at exit."""
    proc.terminate()
    out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    lines = [ln for ln in out.splitlines() if " counters " in ln]
    assert lines and out.rstrip().endswith("stopped"), out
    return json.loads(lines[-1].split(" counters ", 1)[1])


@pytest.fixture
def sitls():
    procs = []

    def start(*extra, **kw) -> int:
        proc, port = start_sitl(*extra, **kw)
        procs.append(proc)
        return port

    start.stop = lambda: stop_sitl(procs.pop())
    yield start
    for p in procs:
        p.kill()
        p.communicate(timeout=10)


class Gcs:
    """A pymavlink MAVLink 2 ground station; signs (and verifies) when given a key."""

    def __init__(self, port: int, key: bytes | None = None, *, sysid: int = GCS_SYSID, link_id: int = 1) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.addr = ("127.0.0.1", port)
        self.mav = flysend.MAVLink(None, srcSystem=sysid, srcComponent=GCS_COMPID)
        if key is not None:
            # As mavutil.setup_signing: timestamps from the wall clock since 2015.
            self.mav.signing.secret_key = key
            self.mav.signing.link_id = link_id
            self.mav.signing.timestamp = int((time.time() - SIGNING_EPOCH_UNIX_S) * 100_000)
            self.mav.signing.sign_outgoing = True
        self.sent: list[bytes] = []
        self.signed_replies = 0

    def send(self, msg) -> bytes:
        frame = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        self.send_raw(frame)
        return frame

    def send_raw(self, frame: bytes) -> None:
        self.sent.append(frame)
        self.sock.sendto(frame, self.addr)

    def messages(self, timeout: float = 5.0):
        """Messages from the vehicle's autopilot (verified when keyed) until ``timeout`` s pass."""
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            r, _, _ = select.select([self.sock], [], [], left)
            if not r:
                return
            for m in self.mav.parse_buffer(self.sock.recv(65535)) or []:
                if m.get_type() != "BAD_DATA" and (m.get_srcSystem(), m.get_srcComponent()) == (UAV, 1):
                    self.signed_replies += bool(getattr(m, "_signed", False))
                    yield m

    def wait(self, pred, what: str, timeout: float = 5.0):
        for m in self.messages(timeout):
            if pred(m):
                return m
        raise AssertionError(f"no {what} within {timeout} s")

    def command(self, cmd: int, *params: float):
        p = list(params) + [0.0] * (7 - len(params))
        self.send(self.mav.command_long_encode(UAV, 1, cmd, 0, *p))
        return self.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd, f"ACK of {cmd}").result

    def request(self, msgid: int):
        self.send(self.mav.command_long_encode(UAV, 1, CMD_REQUEST_MESSAGE, 0, msgid, 0, 0, 0, 0, 0, 0))
        return self.wait(lambda m: m.get_msgId() == msgid, f"message {msgid}")

    def armed(self) -> bool:
        return bool(self.request(MSG_HEARTBEAT).base_mode & ARMED)

    def position(self, frame) -> tuple[int, int]:
        m = self.request(MSG_LOCAL_POSITION_NED)
        return frame.local_ned_to_cell(m.x, m.y)

    def step(self, k: int, frame) -> tuple[int, int]:
        """FLYSEND_STEP(k): the vehicle moves, senses and reports; its cell."""
        self.send(self.mav.flysend_step_encode(k, 0))
        self.wait(lambda m: m.get_type() == "FLYSEND_SENSOR_PATCH" and m.step == k, f"patch of step {k}")
        return self.position(frame)

    def _mission(self, first: list, client: MissionClient) -> None:
        for m in first:
            self.send(m)
        while client.state is TransferState.IN_PROGRESS:
            got = False
            for m in self.messages(0.5):
                got = True
                for reply in client.handle(m, time.monotonic()):
                    self.send(reply)
                if client.state is not TransferState.IN_PROGRESS:
                    break
            if not got:
                for reply in client.poll(time.monotonic()):
                    self.send(reply)
        assert client.state is TransferState.DONE, client.detail

    def upload(self, items: list[MissionItem]) -> None:
        client = MissionClient(flysend, GCS_SYSID, GCS_COMPID, UAV, 1)
        self._mission(client.start_upload(items, time.monotonic()), client)

    def download(self) -> list[tuple[int, int, int]]:
        """The vehicle's mission as (command, lat, lon) per item."""
        client = MissionClient(flysend, GCS_SYSID, GCS_COMPID, UAV, 1)
        self._mission(client.start_download(time.monotonic()), client)
        return where(client.items)

    def close(self) -> None:
        self.sock.close()


def where(items: list[MissionItem]) -> list[tuple[int, int, int]]:
    return [(it.command, it.x, it.y) for it in items]


def mission(frame, cells) -> list[MissionItem]:
    return [MissionItem.waypoint(i, *frame.cell_to_global_int(x, y), 10.0, frame=FRAME_GLOBAL_RELATIVE_ALT_INT)
            for i, (x, y) in enumerate(cells)]


def attack(gcs: Gcs, frame, cells) -> int:
    """Everything a GCS could try, sent blind (no waiting for answers); the number of frames sent."""
    mav = gcs.mav
    n = len(gcs.sent)
    gcs.send(mav.command_long_encode(UAV, 1, CMD_ARM, 0, 1, 0, 0, 0, 0, 0, 0))
    north, east, _ = frame.cell_to_local_ned(*cells[0])
    gcs.send(mav.set_position_target_local_ned_encode(0, UAV, 1, 1, 0b110111111000, north, east, 0,
                                                       0, 0, 0, 0, 0, 0, 0, 0))
    for k in (1, 2):
        gcs.send(mav.flysend_step_encode(k, 0))
    items = mission(frame, cells)
    gcs.send(mav.mission_count_encode(UAV, 1, len(items), 0))
    for it in items:
        gcs.send(it.to_msg(flysend, UAV, 1))
    gcs.send(mav.command_long_encode(UAV, 1, CMD_MISSION_START, 0, 0, len(items) - 1, 0, 0, 0, 0, 0))
    gcs.send(mav.command_long_encode(UAV, 1, CMD_DO_SET_MODE, 0, 4, 0, 0, 0, 0, 0, 0))
    for k in (3, 4):
        gcs.send(mav.flysend_step_encode(k, 0))
    return len(gcs.sent) - n


def keyed_setup(port: int, frame, start) -> tuple[Gcs, list[MissionItem]]:
    """A keyed GCS that loads the "old" mission A (next to the start cell), disarmed."""
    owner = Gcs(port, KEY)
    old = mission(frame, [(start[0] + 1, start[1]), (start[0] + 1, start[1] + 1)])
    owner.upload(old)
    assert owner.download() == where(old)
    assert not owner.armed()
    return owner, old


def far_cells(start):
    return [(start[0] + 6, start[1] + 6), (start[0] + 9, start[1] + 3)]


def nothing_changed(owner: Gcs, frame, start, old) -> None:
    # The owner's answers come after every attack datagram has been read.
    assert owner.download() == where(old)
    assert not owner.armed()
    assert owner.position(frame) == start
    assert owner.step(100, frame) == start  # no pending motion or running mission either


def test_the_attack_works_on_an_unsigned_vehicle(sitls, scenario):
    """Control: the same blind attack takes over a SITL that has no key."""
    sc, frame = scenario
    start = tuple(sc.team.supporter)
    port = sitls()
    owner = Gcs(port)
    owner.upload(mission(frame, [(start[0] + 1, start[1])]))
    attacker = Gcs(port, sysid=66)
    cells = far_cells(start)
    attack(attacker, frame, cells)
    assert owner.download() == where(mission(frame, cells))
    assert owner.armed()
    assert owner.step(100, frame) != start
    counters = sitls.stop()
    assert counters["rejected"] == {}


def test_a_gcs_without_the_key_commands_nothing(sitls, scenario):
    sc, frame = scenario
    start = tuple(sc.team.supporter)
    port = sitls(key=KEY)  # the key from $FLYSEND_SIGNING_KEY
    owner, old = keyed_setup(port, frame, start)
    attacker = Gcs(port, sysid=66)
    sent = attack(attacker, frame, far_cells(start))
    # Even spoofing the owner's own system and component ids.
    spoof = Gcs(port, sysid=GCS_SYSID)
    sent += attack(spoof, frame, far_cells(start))
    nothing_changed(owner, frame, start, old)
    assert owner.signed_replies > 0
    counters = sitls.stop()
    assert counters["rejected"] == {"unsigned": sent}


def test_a_gcs_with_a_wrong_key_commands_nothing(sitls, scenario, tmp_path):
    sc, frame = scenario
    start = tuple(sc.team.supporter)
    key_file = tmp_path / "key.hex"
    key_file.write_text(KEY.hex() + "\n")
    port = sitls("--signing-key-file", str(key_file))
    owner, old = keyed_setup(port, frame, start)
    attacker = Gcs(port, WRONG_KEY, sysid=66)
    sent = attack(attacker, frame, far_cells(start))
    nothing_changed(owner, frame, start, old)
    counters = sitls.stop()
    assert counters["rejected"] == {"bad_signature": sent}


def test_replayed_signed_frames_are_rejected(sitls, scenario):
    sc, frame = scenario
    start = tuple(sc.team.supporter)
    port = sitls(key=KEY)
    owner, old = keyed_setup(port, frame, start)
    # The owner arms and flies one step, an eavesdropper records every frame it sends.
    first = len(owner.sent)
    assert owner.command(CMD_ARM, 1) == 0
    north, east, _ = frame.cell_to_local_ned(start[0] + 2, start[1])
    owner.send(owner.mav.set_position_target_local_ned_encode(0, UAV, 1, 1, 0b110111111000, north, east, 0,
                                                               0, 0, 0, 0, 0, 0, 0, 0))
    assert owner.step(1, frame) == (start[0] + 1, start[1])
    captured = owner.sent[first:]
    # The owner disarms, which also drops the move target: the UAV holds its cell.
    here = (start[0] + 1, start[1])
    assert owner.command(CMD_ARM, 0) == 0
    assert owner.step(2, frame) == here
    # Replaying the captured frames (arm, target, step, requests) must do nothing.
    eavesdropper = Gcs(port)
    for f in captured:
        eavesdropper.send_raw(f)
    assert not owner.armed()
    assert owner.position(frame) == here
    assert owner.step(3, frame) == here
    assert owner.download() == where(old)
    counters = sitls.stop()
    assert counters["rejected"] == {"replay": len(captured)}


def test_a_gcs_with_the_key_can_do_everything(sitls, scenario):
    sc, frame = scenario
    start = tuple(sc.team.supporter)
    port = sitls(key=KEY)
    owner, old = keyed_setup(port, frame, start)
    cells = [(start[0] + 2, start[1] + 2)]
    owner.upload(mission(frame, cells))
    assert owner.download() == where(mission(frame, cells))
    assert owner.command(CMD_ARM, 1) == 0 and owner.armed()
    assert owner.command(CMD_MISSION_START, 0, 0) == 0
    assert owner.step(1, frame) == (start[0] + 1, start[1] + 1)
    assert owner.step(2, frame) == cells[0]
    north, east, _ = frame.cell_to_local_ned(start[0], start[1])
    owner.send(owner.mav.set_position_target_local_ned_encode(0, UAV, 1, 1, 0b110111111000, north, east, 0,
                                                               0, 0, 0, 0, 0, 0, 0, 0))
    assert owner.step(3, frame) == (start[0] + 1, start[1] + 1)
    assert owner.signed_replies > 10  # pymavlink verified the vehicle's signatures with the key
    counters = sitls.stop()
    assert counters["rejected"] == {} and counters["accepted"] == len(owner.sent)


def test_the_lockstep_link_works_signed_end_to_end(sitls, scenario):
    sc, frame = scenario
    start = tuple(sc.team.supporter)
    port = sitls(key=KEY)
    link = MavlinkVehicleLink(f"udpout:127.0.0.1:{port}", sysid=UAV, cell_frame=frame, agent=0,
                              timeout_s=10, signing_key=KEY,
                              signing_offset_s=time.time() - SIGNING_EPOCH_UNIX_S - time.monotonic())
    try:
        link.connect(10)
        assert link.observe(0).position == start
        path = [(start[0] + 1, start[1] + 1), (start[0] + 2, start[1] + 1)]
        link.set_path(path)
        assert link.observe(1).position == path[0]
        assert link.observe(2).position == path[1]
        target = (start[0] + 3, start[1] + 3)
        assert link.move(target)
        assert link.observe(3).position == (start[0] + 3, start[1] + 2)
        assert link.rejections == {} and link.accepted > 0
    finally:
        link.close()
    # A link with the wrong key hears nothing it trusts and cannot connect.
    wrong = MavlinkVehicleLink(f"udpout:127.0.0.1:{port}", sysid=UAV, cell_frame=frame, agent=0,
                               timeout_s=1, signing_key=WRONG_KEY)
    try:
        with pytest.raises(VehicleLinkError):
            wrong.connect(1)
        # The SITL never even answers it: a peer is registered only once one of its frames passed every
        # check (protocol/udp.py), so it hears nothing at all, trusted or not.
        assert wrong.accepted == 0 and sum(wrong.rejections.values()) == 0
    finally:
        wrong.close()
    counters = sitls.stop()
    assert set(counters["rejected"]) == {"bad_signature"}


def test_the_service_link_is_signed_when_a_key_is_configured(scenario, monkeypatch):
    """``flysend service``'s link (in-process vehicle here) signs with $FLYSEND_SIGNING_KEY."""
    from services.processes.agents import RunSpec
    from services.commands.cmd_service import _link

    sc, _ = scenario
    spec = RunSpec(sc, "milp1", 6, sc.team, None, "sig")
    args = SimpleNamespace(home=None, vehicle="inprocess", timeout_s=5.0, signing_key_file=None)
    monkeypatch.setenv("FLYSEND_SIGNING_KEY", KEY.hex())
    link = _link(args, spec, 0)
    frames = []
    link.tap = lambda d, f: frames.append(f)
    link.connect(5)
    assert link.observe(0).position == tuple(sc.team.supporter)
    assert link.signing is not None and link.rejections == {}
    assert frames and all(f[2] & 1 for f in frames)  # every frame both ways is signed
    monkeypatch.delenv("FLYSEND_SIGNING_KEY")
    assert _link(args, spec, 0).signing is None
