"""Trust (issue 14): nobody outside a run changes it; no file or datagram hangs it or destroys anything.

Each test here is the one that would have caught a finding of the issue; docs/security.md
("Threat model") points at them.
"""
from __future__ import annotations

import os
import select
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from protocol.dialect import flysend
from protocol.signing import timestamp_from_seconds

ROOT = Path(__file__).resolve().parents[1]
KEY = bytes(range(100, 132))
SIGNING_EPOCH_UNIX = 1_420_070_400


def _sitl(args: list[str], key: bytes | None):
    env = {k: v for k, v in os.environ.items() if k != "FLYSEND_SIGNING_KEY"}
    env["PYTHONPATH"] = str(ROOT)
    if key is not None:
        env["FLYSEND_SIGNING_KEY"] = key.hex()
    proc = subprocess.Popen([sys.executable, "-m", "services.commands.cli", "sitl", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)
    ready, _, _ = select.select([proc.stdout], [], [], 30)
    line = proc.stdout.readline() if ready else ""
    if " ready on udpin:127.0.0.1:" not in line:
        proc.kill()
        raise AssertionError((line, proc.communicate(timeout=10)))
    return proc, ("127.0.0.1", int(line.rsplit(":", 1)[1]))


def _heard(sock: socket.socket, mav, within_s: float) -> list:
    """The MAVLink messages ``sock`` receives within ``within_s`` seconds (verified by ``mav``)."""
    out = []
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        r, _, _ = select.select([sock], [], [], max(0.0, deadline - time.monotonic()))
        if r:
            out += mav.parse_buffer(sock.recv(65535)) or []
    return out


# -- finding 4: junk cannot evict the signed companion from a SITL's peers ---------------------

@pytest.mark.timeout(90)
def test_unsigned_junk_from_many_ports_does_not_evict_the_signed_companion():
    proc, addr = _sitl(["uav", "--config", str(ROOT / "configs" / "terrain32.yaml"),
                        "--link", "udpin:127.0.0.1:0"], KEY)
    companion = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    companion.bind(("127.0.0.1", 0))
    junk = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(20)]
    try:
        mav = flysend.MAVLink(None, srcSystem=1, srcComponent=191)
        mav.signing.secret_key, mav.signing.sign_outgoing = KEY, True
        mav.signing.timestamp = timestamp_from_seconds(time.time() - SIGNING_EPOCH_UNIX)
        mav.robust_parsing = True
        # The companion says hello (signed) until the SITL's telemetry reaches it.
        deadline = time.monotonic() + 20
        while not any(m.get_type() == "HEARTBEAT" for m in _heard(companion, mav, 0.5)):
            assert time.monotonic() < deadline, "the SITL never answered its signed companion"
            companion.sendto(bytes(mav.heartbeat_encode(18, 8, 0, 0, 4).pack(mav)), addr)
        for s in junk:  # more source ports than MAX_PEERS (16), each one byte
            s.bind(("127.0.0.1", 0))
            s.sendto(b"\x00", addr)
        for s in junk:
            s.sendto(b"\xfd", addr)
        got = _heard(companion, mav, 3.0)  # HEARTBEAT is 1 Hz: three of them at least
        assert [m for m in got if m.get_type() == "HEARTBEAT"], [m.get_type() for m in got]
        assert not any(select.select([s], [], [], 0)[0] for s in junk)  # junk is never answered
    finally:
        proc.terminate()
        proc.communicate(timeout=10)
        companion.close()
        for s in junk:
            s.close()
