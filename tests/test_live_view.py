"""`flysend launch --foxglove`: the live channels over Foxglove's WebSocket protocol, received by a
plain WebSocket client (the `websockets` package; Foxglove's WebSocket protocol, which foxglove-sdk
0.30 names ``foxglove.sdk.v1``, the successor of ``foxglove.websocket.v1``); the same
launch's wire log validates and its tlog shows dated vehicles. Also the launcher's progress line."""
from __future__ import annotations

import io
import json
import os
import re
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import jsonschema
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from foxglove_check import assert_reader_has_no_problems, validate_log
from protocol import foxglove

ROOT = Path(__file__).resolve().parents[1]
SUBPROTOCOL = "foxglove.sdk.v1"
WANTED = ("/map/supporter", "/map/seeker/1", "/scene", "flysend/run/seeker/1/cells/FLYSEND_MAP_CELLS")


def _live_client(url: str, got: dict, done: threading.Event, log: list | None = None) -> None:
    """Subscribe to the WANTED topics as they are advertised; keep one message of each.

    A subscription the server answers with "unknown channel" (the SDK can advertise a channel a
    moment before it accepts subscriptions to it) is sent again with the next message that arrives."""
    log = [] if log is None else log
    with connect(url, subprotocols=[SUBPROTOCOL], open_timeout=30, max_size=None) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        subs: dict[int, dict] = {}
        retry: list[dict] = []

        def subscribe(channels: list[dict]) -> None:
            batch = []
            for c in channels:
                sid = len(subs) + 1
                subs[sid] = c
                batch.append({"id": sid, "channelId": c["id"]})
            ws.send(json.dumps({"op": "subscribe", "subscriptions": batch}))

        while len(got) < len(WANTED):
            try:
                msg = ws.recv(timeout=60)
            except ConnectionClosed as exc:  # the run ended first: the test says what arrived
                log.append(f"closed: {exc}")
                return
            if retry:
                again = [c for c in retry if c["topic"] not in got]
                retry.clear()
                if again:
                    subscribe(again)
            if isinstance(msg, str):
                op = json.loads(msg)
                if op.get("op") not in ("advertise", "unadvertise", "serverInfo"):
                    log.append(msg[:300])  # e.g. a status message: shown if the test fails
                    # "unknown channel: 59" or, from newer SDKs, "Unknown channel ID: 59"
                    m = re.search(r"unknown channel(?: id)?:? (\d+)", op.get("message", ""), re.I)
                    if m:
                        retry += [c for c in subs.values() if c["id"] == int(m.group(1))][:1]
                if op.get("op") == "advertise":
                    new = [c for c in op["channels"] if c["topic"] in WANTED]
                    if new:
                        subscribe(new)
            elif msg[0] == 0x01:  # message data: opcode, subscription id, log time, payload
                sid, t = struct.unpack_from("<IQ", msg, 1)
                c = subs[sid]
                got.setdefault(c["topic"], (c, t, bytes(msg[13:])))
    done.set()


@pytest.fixture(scope="module")
def launched(tmp_path_factory):
    """The README's `flysend launch ... --foxglove` line, verbatim, on a free port (FOXGLOVE_PORT=0)."""
    from test_readme_ecosystem import block, env

    (line,) = [ln for ln in block("ecosystem-commands") if ln.startswith("flysend launch")]
    assert "--foxglove 127.0.0.1:${FOXGLOVE_PORT:-8765} --out out/live" in line
    cwd = tmp_path_factory.mktemp("live")
    (cwd / "configs").symlink_to(ROOT / "configs")
    out = cwd / "out" / "live"
    t0 = time.time_ns()
    proc = subprocess.Popen(["bash", "-c", line], cwd=cwd, env={**env(), "FOXGLOVE_PORT": "0"}, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    got: dict = {}
    client_log: list[str] = []
    done = threading.Event()
    client = None
    for line in proc.stdout:
        lines.append(line)
        m = re.search(r"^\[clock\] foxglove: live view at (ws://127\.0\.0\.1:\d+)$", line.rstrip())
        if m and client is None:
            client = threading.Thread(target=_live_client, args=(m.group(1), got, done, client_log), daemon=True)
            client.start()
    rc = proc.wait(timeout=600)
    if client is not None:
        client.join(timeout=60)
    return {"rc": rc, "out": out, "stdout": "".join(lines), "got": got, "done": done.is_set(), "t0": t0,
            "client_log": client_log,
            "t1": time.time_ns()}


def test_live_channels_are_served_and_received(launched):
    assert launched["rc"] == 0, launched["stdout"][-3000:]
    assert launched["done"], (sorted(launched["got"]), launched["client_log"][:20], launched["client_log"][-20:])
    for topic, (channel, t, payload) in launched["got"].items():
        assert launched["t0"] <= t <= launched["t1"] + 10**12  # stamped from the run's wall-clock start
        obj = json.loads(payload)
        if topic.startswith("/map/"):
            assert channel["schemaName"] == "foxglove.Grid" and channel["encoding"] == "json"
            assert channel["schema"].encode() == foxglove.GRID_SCHEMA_BYTES
            jsonschema.validate(obj, foxglove.GRID_SCHEMA)
        elif topic == "/scene":
            assert channel["schemaName"] == "foxglove.SceneUpdate"
            jsonschema.validate(obj, foxglove.SCENE_UPDATE_SCHEMA)
            assert {e["id"] for e in obj["entities"]} >= {"pos/supporter", "pos/seeker1"}
        else:
            assert channel["schemaName"] == "mavlink.FLYSEND_MAP_CELLS" and obj["seeker"] == 1


def test_the_launch_log_validates_and_foxglove_reads_it(launched):
    counts = validate_log(launched["out"] / "wire.mcap")
    assert counts["foxglove.Grid"] > 0 and counts["foxglove.SceneUpdate"] > 0
    assert counts["mavlink.FLYSEND_SENSOR_PATCH"] > 0 and counts["mavlink.GLOBAL_POSITION_INT"] > 0
    assert_reader_has_no_problems(launched["out"] / "wire.mcap")


def test_progress_line_is_quiet_when_stdout_is_not_a_terminal(launched):
    assert "progress" not in launched["stdout"] and "of at most" not in launched["stdout"]
    assert "clock: progress step=1 max=4096 done=0/3" in (launched["out"] / "logs" / "clock.log").read_text()


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_line_on_a_terminal():
    from services.commands.cmd_launch import ProgressOut

    tty = _Tty()
    p = ProgressOut(tty)
    p.write("[clock] clock: progress step=1 max=4096 done=0/3 cells=27 bits=459\n")
    p.write("[clock] clock: progress step=2 max=4096 done=1/3 cells=54 bits=918\n")
    p.write("[seeker1] seeker 1 done\n")
    p.end()
    text = tty.getvalue()
    assert "\rstep 1 of at most 4096: 0/3 seekers done, 27 cells / 459 bits sent" in text
    assert "\rstep 2 of at most 4096: 1/3 seekers done, 54 cells / 918 bits sent" in text
    assert text.endswith("[seeker1] seeker 1 done\n")
    plain = io.StringIO()
    q = ProgressOut(plain)
    q.write("[clock] clock: progress step=1 max=4096 done=0/3 cells=27 bits=459\n[x] y\n")
    q.end()
    assert plain.getvalue() == "[x] y\n"


def test_a_bad_foxglove_address_is_one_line(capsys, tmp_path):
    from services.commands.cli import main

    assert main(["launch", "--config", "configs/terrain32.yaml", "--framework", "ui", "--foxglove", "localhost:x",
                 "--out", str(tmp_path / "o")]) == 2
    assert not (tmp_path / "o").exists()
    err = capsys.readouterr().err
    assert "--foxglove" in err and err.count("\n") == 1


def test_the_launch_tlog_is_dated_and_shows_every_vehicle(launched):
    from test_readme_ecosystem import check_tlog

    out = launched["out"]
    p = subprocess.run([sys.executable, "-m", "services.commands.cli", "log", "export-tlog", str(out / "wire.mcap"),
                        str(out / "run.tlog")], cwd=ROOT, capture_output=True, text=True, check=True)
    assert "dated from the run's start" in p.stdout
    subprocess.run([sys.executable, "-m", "services.commands.cli", "dialect", "--install"], check=True,
                   capture_output=True)
    types = check_tlog(out / "run.tlog", launched["t0"], launched["t1"], {1, 2, 3, 4})
    assert all({"HEARTBEAT", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"} <= types[s] for s in (1, 2, 3, 4))


def test_run_foxglove_serves_the_in_process_run_live(tmp_path):
    """`flysend run --foxglove`'s sink (services.runtime.live) on an in-process run, a client already connected."""
    from services.runtime.config import load_config
    from services.runtime.live import FoxgloveLive
    from services.runtime.runs import run_one

    live = FoxgloveLive("127.0.0.1", 0)
    got: dict = {}
    done = threading.Event()
    client = threading.Thread(target=_live_client, args=(live.url, got, done), daemon=True)
    client.start()
    sc = load_config(ROOT / "configs" / "terrain32.yaml")
    try:
        for _ in range(3):  # a 2-second run may end before the client has subscribed: run it again
            run_one(sc, "milp1", 27, sc.team, None, tmp_path, live=live)
            if done.wait(timeout=5):
                break
    finally:
        live.close()
    assert done.is_set(), sorted(got)
    jsonschema.validate(json.loads(got["/scene"][2]), foxglove.SCENE_UPDATE_SCHEMA)
    jsonschema.validate(json.loads(got["/map/supporter"][2]), foxglove.GRID_SCHEMA)


def test_foxglove_addresses():
    from protocol.errors import UserError
    from services.runtime.live import parse_address

    assert parse_address("") == ("127.0.0.1", 8765)
    assert parse_address("127.0.0.1:9000") == ("127.0.0.1", 9000)
    assert parse_address("9001") == ("127.0.0.1", 9001)
    assert parse_address(":0") == ("127.0.0.1", 0)
    for bad in ("localhost:1", "127.0.0.1:x", "127.0.0.1:70000"):
        with pytest.raises(UserError, match="--foxglove"):
            parse_address(bad)
