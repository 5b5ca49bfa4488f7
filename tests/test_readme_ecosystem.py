"""The README's "SLAM maps, Foxglove, tlogs" commands, run verbatim, and what they promise:
a SLAM map runs with each choice; tlogs from `run` and from `launch` are dated by the wall clock,
show every vehicle (HEARTBEAT and positions) and decode with the dialect in pymavlink's mavutil,
mavlogdump.py and MAVProxy."""
from __future__ import annotations

import datetime as dt
import json
import os
import select
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def block(marker: str) -> list[str]:
    text = README.split(f"<!-- {marker}", 1)[1]
    body = text.split("```sh\n", 1)[1].split("```", 1)[0]
    return [ln for ln in body.splitlines() if ln.strip()]


def env() -> dict:
    e = dict(os.environ)
    e["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{e.get('PATH', '')}"
    return e


def check_tlog(path: Path, t0_ns: int, t1_ns: int, sysids: set[int]) -> dict:
    """Every frame dated inside the run's wall-clock span; a HEARTBEAT and positions from each vehicle;
    the flysend messages by name (pymavlink's mavutil with the installed dialect)."""
    from pymavlink import mavutil

    saved = (mavutil.mavlink, mavutil.current_dialect, os.environ.get("MAVLINK20"))
    try:
        conn = mavutil.mavlink_connection(str(path), dialect="flysend")
        types: dict[int, set[str]] = {}
        names = set()
        n = 0
        while (m := conn.recv_match()) is not None:
            n += 1
            assert t0_ns / 1e9 - 1 <= m._timestamp <= t1_ns / 1e9 + 3600, m._timestamp
            types.setdefault(m.get_srcSystem(), set()).add(m.get_type())
            names.add(m.get_type())
        conn.close()
    finally:
        mavutil.mavlink, mavutil.current_dialect = saved[:2]
        if saved[2] is None:
            os.environ.pop("MAVLINK20", None)
    assert n > 0 and not any(t.startswith("UNKNOWN") for t in names), names
    for sysid in sysids:
        assert {"HEARTBEAT", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"} <= types.get(sysid, set()), (sysid, types)
    assert {"FLYSEND_MAP_CELLS", "FLYSEND_PATH_REQUEST"} <= names
    return types


@pytest.fixture(scope="module")
def readme_run(tmp_path_factory):
    cwd = tmp_path_factory.mktemp("readme")
    (cwd / "configs").symlink_to(ROOT / "configs")
    t0 = time.time_ns()
    outputs = []
    for line in block("ecosystem-commands"):
        if line.startswith("flysend launch"):
            continue  # run verbatim by tests/test_live_view.py, which watches it live
        p = subprocess.run(["bash", "-c", line], cwd=cwd, env=env(), capture_output=True, text=True, timeout=900)
        assert p.returncode == 0, f"{line}\n{p.stdout[-2000:]}\n{p.stderr[-2000:]}"
        outputs.append((line, p.stdout))
    return {"cwd": cwd, "outputs": outputs, "t0": t0, "t1": time.time_ns()}


def test_the_slam_map_runs_with_each_choice(readme_run):
    cwd = readme_run["cwd"]
    full = json.loads((cwd / "out/tb3/result.json").read_text())
    free = json.loads((cwd / "out/tb3-free/result.json").read_text())
    crop = json.loads((cwd / "out/tb3-crop/result.json").read_text())
    assert full["all_reached"] and free["all_reached"] and crop["all_reached"]
    assert crop["b0_bits"] < full["b0_bits"]  # the cropped grid needs fewer coordinate bits


def test_mavlogdump_and_mavutil_name_the_flysend_messages(readme_run):
    out = dict(readme_run["outputs"])
    dump = next(v for k, v in out.items() if k.startswith("mavlogdump.py"))
    today = dt.datetime.fromtimestamp(readme_run["t0"] / 1e9, tz=dt.timezone.utc).astimezone().strftime("%Y-%m-%d")
    lines = dump.splitlines()
    assert any(" FLYSEND_MAP_CELLS {seeker : " in ln for ln in lines)
    assert any(" HEARTBEAT {" in ln for ln in lines) and any(" GLOBAL_POSITION_INT {" in ln for ln in lines)
    assert all(ln.startswith(today) for ln in lines if "{" in ln), lines[:3]
    assert "UNKNOWN" not in dump
    py = next(v for k, v in out.items() if k.startswith("python -c"))
    assert py.startswith("FLYSEND_MAP_CELLS {")


def test_the_run_tlog_is_dated_and_shows_the_vehicles(readme_run):
    """(The launch's tlog: tests/test_live_view.py.)"""
    cwd, t0, t1 = readme_run["cwd"], readme_run["t0"], readme_run["t1"]
    types = check_tlog(cwd / "out/tb3/run.tlog", t0, t1, {1, 2, 3})  # the UAV and two UGVs
    vehicle = {"HEARTBEAT", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"}
    assert all(vehicle <= types[s] for s in (1, 2, 3))


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_mavproxy_names_the_flysend_messages(readme_run, tmp_path):
    from pymavlink import mavutil

    (line,) = block("mavproxy-command")
    port = _free_udp_port()
    proc = subprocess.Popen(["bash", "-c", f"exec {line} --state-basedir={tmp_path}"], cwd=readme_run["cwd"],
                            env={**env(), "GCS_PORT": str(port)}, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, bufsize=1)
    seen: list[str] = []
    try:
        for out in proc.stdout:
            seen.append(out)
            if "Waiting for heartbeat" in out:
                break
        saved = (mavutil.mavlink, mavutil.current_dialect, os.environ.get("MAVLINK20"))
        try:
            src = mavutil.mavlink_connection(str(readme_run["cwd"] / "out/tb3/run.tlog"), dialect="flysend")
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as udp:
                while (m := src.recv_match()) is not None:
                    udp.sendto(m.get_msgbuf(), ("127.0.0.1", port))
        finally:
            mavutil.mavlink, mavutil.current_dialect = saved[:2]
            if saved[2] is None:
                os.environ.pop("MAVLINK20", None)
        found = False
        deadline = time.monotonic() + 60  # a watchdog, not a synchronisation: we wait on its output
        while not found and time.monotonic() < deadline:
            proc.stdin.write("status FLYSEND*\n")
            proc.stdin.flush()
            while not found and select.select([proc.stdout], [], [], 2.0)[0]:
                out = proc.stdout.readline()
                if not out:
                    break
                seen.append(out)
                found = " FLYSEND_MAP_CELLS {seeker : " in out or " FLYSEND_PATH_REQUEST {seeker : " in out
        assert found, "".join(seen)[-3000:]
        assert "UNKNOWN_54" not in "".join(seen)
    finally:
        proc.stdin.write("exit\n")
        proc.stdin.flush()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
