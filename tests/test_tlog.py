"""tlog export, read back with pymavlink's own tlog reader."""
from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink import mavutil
from pymavlink.dialects.v20 import common

from protocol.errors import UserError
from protocol.tlog import export_tlog, tlog_timestamp_us


def read_tlog(path: Path) -> list:
    """Every message mavutil reads from ``path``, leaving mavutil's globals and
    the MAVLINK20 variable as they were (mavutil changes both when it meets a
    MAVLink 2 frame)."""
    saved_env = os.environ.get("MAVLINK20")
    saved = (mavutil.mavlink, mavutil.current_dialect)
    try:
        os.environ["MAVLINK20"] = "1"
        conn = mavutil.mavlink_connection(str(path), dialect="common")
        out = []
        while (msg := conn.recv_match()) is not None:
            out.append(msg)
        conn.close()
        return out
    finally:
        mavutil.mavlink, mavutil.current_dialect = saved
        if saved_env is None:
            os.environ.pop("MAVLINK20", None)
        else:
            os.environ["MAVLINK20"] = saved_env


def _mav(sysid: int = 1) -> common.MAVLink:
    return common.MAVLink(None, srcSystem=sysid, srcComponent=1)


def test_hand_checked_bytes(tmp_path: Path) -> None:
    frame = common.MAVLink_heartbeat_message(2, 3, 81, 0, 4, 3).pack(_mav())
    assert frame[0] == 0xFD  # MAVLink 2
    out = tmp_path / "one.tlog"
    assert export_tlog([("flysend/link/uav0", "mavlink2", 1_234_567_891, 0, frame)], out) == 1
    # 1_234_567 µs with the two link bits cleared
    assert out.read_bytes() == struct.pack(">Q", 1_234_564) + frame
    (msg,) = read_tlog(out)
    assert msg.get_type() == "HEARTBEAT" and msg.base_mode == 81 and msg.system_status == 4
    assert msg._timestamp == pytest.approx(1.234564)
    assert msg._link == 0


def test_timestamp_rules() -> None:
    assert tlog_timestamp_us(0) == 0
    assert tlog_timestamp_us(3999) == 0
    assert tlog_timestamp_us(4000) == 4
    assert tlog_timestamp_us(7_999) == 4
    assert all(tlog_timestamp_us(t) & 3 == 0 for t in range(0, 50_000, 777))
    with pytest.raises(ValueError):
        tlog_timestamp_us(-1)


heartbeat = st.builds(
    lambda t, a, bm, cm, ss: ("HEARTBEAT", {"type": t, "autopilot": a, "base_mode": bm, "custom_mode": cm,
                                            "system_status": ss, "mavlink_version": 3}),
    st.integers(0, 40), st.integers(0, 20), st.integers(0, 255), st.integers(0, 2**32 - 1), st.integers(0, 8),
)
system_time = st.builds(
    lambda u, b: ("SYSTEM_TIME", {"time_unix_usec": u, "time_boot_ms": b}),
    st.integers(0, 2**64 - 1), st.integers(0, 2**32 - 1),
)
f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
attitude = st.builds(
    lambda b, r, p, y: ("ATTITUDE", {"time_boot_ms": b, "roll": r, "pitch": p, "yaw": y,
                                     "rollspeed": 0.0, "pitchspeed": 0.0, "yawspeed": 0.0}),
    st.integers(0, 2**32 - 1), f32, f32, f32,
)
DAY_NS = 86_400 * 10**9
entries = st.lists(
    st.tuples(st.one_of(heartbeat, system_time, attitude), st.integers(0, DAY_NS), st.integers(1, 250),
              st.booleans()),
    max_size=25,
)


def _pack(name: str, fields: dict, sysid: int) -> bytes:
    cls = getattr(common, f"MAVLink_{name.lower()}_message")
    return cls(**fields).pack(_mav(sysid))


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(entries=entries)
def test_export_read_back_by_mavutil(tmp_path: Path, entries) -> None:
    records, expected = [], []
    for i, ((name, fields), t, sysid, json_too) in enumerate(entries):
        frame = _pack(name, fields, sysid)
        records.append((f"link/{sysid}", "mavlink2", t, i, frame))
        expected.append((t, i, name, fields, sysid))
        if json_too:  # other encodings are not exported
            records.append(("maps/s", "json", t, i, b'{"a": 1}'))
    out = tmp_path / "run.tlog"
    assert export_tlog(records, out) == len(expected)
    expected.sort(key=lambda e: e[0])  # log-time order, stable
    got = read_tlog(out)
    assert len(got) == len(expected)
    for msg, (t, _i, name, fields, sysid) in zip(got, expected):
        assert msg.get_type() == name
        assert msg.get_srcSystem() == sysid
        assert msg._link == 0
        assert msg._timestamp == pytest.approx(tlog_timestamp_us(t) * 1e-6, abs=1e-7)
        for k, v in fields.items():
            got_v = getattr(msg, k)
            if isinstance(v, float):
                assert np.float32(got_v) == np.float32(v)
            else:
                assert got_v == v


def test_export_from_a_wire_log(tmp_path: Path) -> None:
    from protocol.wirelog import WireLogWriter
    from protocol.wirelog_read import read_log

    meta = dict(b0_bits=17, budget_bits=None, period_steps=1, map="m", framework="fi", run_id="r", version="0")
    path = tmp_path / "run.mcap"
    with WireLogWriter(path, metadata=meta) as w:
        for step in range(4):
            w.log_frame("link/uav0", _pack("HEARTBEAT", {"type": 2, "autopilot": 0, "base_mode": step,
                                                          "custom_mode": 0, "system_status": 4,
                                                          "mavlink_version": 3}, 7), step * 10**9, step)
            w.log_rejection("link/uav0", "bad_crc", b"\xfd\x00", step * 10**9 + 1, step)
            w.end_step(step)
    out = tmp_path / "run.tlog"
    assert export_tlog(read_log(path).records, out) == 4
    msgs = read_tlog(out)
    assert [m.base_mode for m in msgs] == [0, 1, 2, 3]
    assert [m._timestamp for m in msgs] == pytest.approx([0.0, 1.0, 2.0, 3.0])


def test_unwritable_output(tmp_path: Path) -> None:
    with pytest.raises(UserError, match="no-such-dir"):
        export_tlog([], tmp_path / "no-such-dir" / "x.tlog")


def test_frames_are_dated_from_the_runs_wall_clock_start(tmp_path: Path) -> None:
    start = 1_765_000_000_123_456_789  # ns since 1970 (December 2025)
    frame = common.MAVLink_heartbeat_message(2, 3, 81, 0, 4, 3).pack(_mav())
    out = tmp_path / "dated.tlog"
    export_tlog([("k", "mavlink2", 2_000_000_000, 2, frame)], out, start_unix_ns=start)
    (msg,) = read_tlog(out)
    assert msg._timestamp == pytest.approx((start + 2_000_000_000) / 1e9, abs=1e-5)
    assert tlog_timestamp_us(0, start) & 3 == 0


def test_export_tlog_command_dates_from_the_metadata(tmp_path: Path, capsys) -> None:
    from protocol.wirelog import WireLogWriter
    from services.commands.cli import main

    meta = dict(b0_bits=17, budget_bits=None, period_steps=1, map="m", framework="fi", run_id="r", version="0",
                start_unix_ns=1_765_000_000_000_000_000, start_utc="2025-12-06T05:46:40.000+00:00")
    with WireLogWriter(tmp_path / "a.mcap", metadata=meta) as w:
        w.log_frame("k", _pack("HEARTBEAT", {"type": 2, "autopilot": 0, "base_mode": 0, "custom_mode": 0,
                                             "system_status": 4, "mavlink_version": 3}, 7), 10**9, 1)
    assert main(["log", "export-tlog", str(tmp_path / "a.mcap"), str(tmp_path / "a.tlog")]) == 0
    assert "dated from the run's start 2025-12-06T05:46:40.000+00:00" in capsys.readouterr().out
    (msg,) = read_tlog(tmp_path / "a.tlog")
    assert msg._timestamp == pytest.approx(1_765_000_001.0, abs=1e-5)
    meta.pop("start_unix_ns")
    with WireLogWriter(tmp_path / "b.mcap", metadata=meta) as w:
        pass
    assert main(["log", "export-tlog", str(tmp_path / "b.mcap"), str(tmp_path / "b.tlog")]) == 0
    assert "no wall-clock start" in capsys.readouterr().out
