"""Wire log: MCAP writer, reader, killed-file recovery, Foxglove JSON messages."""
from __future__ import annotations

import base64
import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from protocol import foxglove
from protocol.errors import UserError
from protocol.wirelog import MAVLINK2_ENCODING, REJECTIONS_TOPIC, WireLogWriter
from protocol.wirelog_read import Record, read_log, recover

REPO = Path(__file__).resolve().parents[1]

META = {
    "b0_bits": 17,
    "budget_bits": 340,
    "period_steps": 1,
    "map": "maps/test.yaml",
    "framework": "voi-milp",
    "run_id": "t1",
    "version": "0.1.0",
}

keys = st.sampled_from(["flysend/cells/1", "flysend/cells/2", "flysend/req/1", "link/uav0", "a/b/**"])
frames = st.binary(min_size=0, max_size=280)
# one step = a list of (key, frame); steps are consecutive from 0
runs = st.lists(st.lists(st.tuples(keys, frames), max_size=6), min_size=0, max_size=6)


def _write_run(path: Path, run, *, metadata=META) -> list[Record]:
    """Log ``run`` (a list of steps) and return the records it should read back as."""
    expected = []
    with WireLogWriter(path, metadata=metadata) as w:
        for step, msgs in enumerate(run):
            for i, (key, frame) in enumerate(msgs):
                t = step * 1_000_000_000 + i * 1000
                w.log_frame(key, frame, t, step)
                expected.append(Record(key, MAVLINK2_ENCODING, t, step, frame))
            w.end_step(step)
    return expected


# --------------------------------------------------------------------------- round trip
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(run=runs)
def test_round_trip_finished_file(tmp_path: Path, run) -> None:
    path = tmp_path / "run.mcap"
    expected = _write_run(path, run)
    log = read_log(path)
    assert log.complete
    assert log.records == expected
    assert log.metadata == {k: str(v) for k, v in META.items()}
    assert {r.topic for r in expected} == set(log.channels)
    for ch in log.channels.values():
        assert ch.encoding == "mavlink2" and ch.schema_name == ""
    # the standard reader agrees (sequence = step, publish_time = log_time)
    with open(path, "rb") as f:
        std = [(c.topic, m.log_time, m.sequence, m.publish_time, m.data)
               for _s, c, m in make_reader(f).iter_messages(log_time_order=False)]
    assert std == [(r.topic, r.log_time_ns, r.step, r.log_time_ns, r.data) for r in expected]


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(run=runs, data=st.data())
def test_truncated_file_keeps_every_flushed_step(tmp_path: Path, run, data) -> None:
    """Cut the file anywhere after the header: the reader returns a prefix of the
    messages that includes every step whose end_step() completed before the cut."""
    path = tmp_path / "run.mcap"
    expected = []
    flushed_at: list[int] = []  # file size after end_step(s)
    with WireLogWriter(path, metadata=META) as w:
        metadata_end = os.path.getsize(path)  # the metadata record is on disk at once
        for step, msgs in enumerate(run):
            for i, (key, frame) in enumerate(msgs):
                w.log_frame(key, frame, step * 10**9 + i, step)
                expected.append(Record(key, MAVLINK2_ENCODING, step * 10**9 + i, step, frame))
            w.end_step(step)
            flushed_at.append(os.path.getsize(path))
    blob = path.read_bytes()
    cut = data.draw(st.integers(min_value=8, max_value=len(blob) - 1))
    cut_path = tmp_path / "cut.mcap"
    cut_path.write_bytes(blob[:cut])
    log = read_log(cut_path)
    assert not log.complete
    assert log.records == expected[: len(log.records)]
    done = [s for s, size in enumerate(flushed_at) if size <= cut]
    if done:
        assert len(log.records) >= sum(len(run[s]) for s in done)
    if cut >= metadata_end:
        assert log.metadata == {k: str(v) for k, v in META.items()}


def test_metadata_record_and_none_budget(tmp_path: Path) -> None:
    md = dict(META, budget_bits=None, b0_bits=19.0, extra=2.5)
    with WireLogWriter(tmp_path / "a.mcap", metadata=md):
        pass
    log = read_log(tmp_path / "a.mcap")
    assert log.metadata["budget_bits"] == "none"
    assert log.metadata["b0_bits"] == "19"
    assert log.metadata["extra"] == "2.5"
    assert log.records == [] and log.complete
    assert [name for name, _ in log.metadata_records] == ["flysend"]


def test_metadata_missing_field_is_rejected(tmp_path: Path) -> None:
    md = dict(META)
    del md["run_id"]
    with pytest.raises(ValueError, match="run_id"):
        WireLogWriter(tmp_path / "a.mcap", metadata=md)


def test_bad_step_and_closed_writer(tmp_path: Path) -> None:
    w = WireLogWriter(tmp_path / "a.mcap", metadata=META)
    with pytest.raises(ValueError, match="step"):
        w.log_frame("k", b"x", 0, -1)
    with pytest.raises(ValueError, match="step"):
        w.log_frame("k", b"x", 0, 2**32)
    w.close()
    w.close()  # idempotent
    with pytest.raises(ValueError, match="closed"):
        w.log_frame("k", b"x", 0, 0)


# --------------------------------------------------------------------------- killed writer
CHILD = textwrap.dedent(
    """
    import sys
    sys.path.insert(0, {repo!r})
    from protocol.wirelog import WireLogWriter
    meta = {meta!r}
    def frame(step, i):
        return bytes([0xFD, i % 256, step % 256]) + bytes((step * 7 + i * 13 + j) % 256 for j in range(40))
    w = WireLogWriter(sys.argv[1], metadata=meta, chunk_size=int(sys.argv[3]))
    stop = int(sys.argv[2])
    step = 0
    while True:
        for i in range(5 + step % 4):
            w.log_frame("flysend/cells/%d" % (i % 3), frame(step, i), step * 10**9 + i, step)
        w.log_rejection("flysend/cells/1", "bad_crc", frame(step, 99), step * 10**9 + 50, step)
        w.end_step(step)
        print("flushed", step, flush=True)
        if step == stop:
            # half a step that is never flushed, then wait to be killed
            for i in range(3):
                w.log_frame("flysend/cells/0", frame(step + 1, i), (step + 1) * 10**9 + i, step + 1)
            sys.stdin.read()
        step += 1
    """
)


def _expected_child_records(n_steps: int) -> list[Record]:
    def frame(step, i):
        return bytes([0xFD, i % 256, step % 256]) + bytes((step * 7 + i * 13 + j) % 256 for j in range(40))

    out = []
    for step in range(n_steps):
        for i in range(5 + step % 4):
            out.append(Record(f"flysend/cells/{i % 3}", "mavlink2", step * 10**9 + i, step, frame(step, i)))
        rej = json.dumps({"key": "flysend/cells/1", "reason": "bad_crc", "step": step,
                          "frame_len": 43, "frame_hex": frame(step, 99).hex()}, separators=(",", ":")).encode()
        out.append(Record(REJECTIONS_TOPIC, "json", step * 10**9 + 50, step, rej))
    return out


def _run_and_kill(tmp_path: Path, stop: int, chunk_size: int, kill_after: int | None = None) -> tuple[Path, int]:
    """Start a writer, wait (through its stdout) until step ``kill_after`` is
    flushed, SIGKILL it; return the file and the last step known flushed."""
    path = tmp_path / "killed.mcap"
    script = tmp_path / "child.py"
    script.write_text(CHILD.format(repo=str(REPO), meta=META))
    proc = subprocess.Popen(
        [sys.executable, str(script), str(path), str(stop), str(chunk_size)],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )
    target = stop if kill_after is None else kill_after
    last = -1
    try:
        while last < target:
            line = proc.stdout.readline()
            assert line.startswith("flushed"), f"child said {line!r}"
            last = int(line.split()[1])
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        proc.stdout.close()
        proc.stdin.close()
    assert proc.returncode == -signal.SIGKILL
    return path, last


def test_sigkilled_writer_waiting_keeps_exactly_the_flushed_steps(tmp_path: Path) -> None:
    path, last = _run_and_kill(tmp_path, stop=6, chunk_size=1 << 20)
    expected = _expected_child_records(last + 1)
    log = read_log(path)
    assert not log.complete
    assert log.metadata == {k: str(v) for k, v in META.items()}
    assert log.records == expected  # the unflushed half step is lost, nothing else

    out = tmp_path / "rec.mcap"
    assert recover(path, out) == len(expected)
    rec = read_log(out)
    assert rec.complete
    assert rec.records == expected
    assert rec.metadata == log.metadata
    assert rec.channels == log.channels
    assert rec.channels[REJECTIONS_TOPIC].schema_name == "flysend.Rejection"
    # and it is a proper finished MCAP for the standard reader
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == len(expected)


def test_sigkilled_writer_mid_run_with_small_chunks(tmp_path: Path) -> None:
    """Killed while running free (chunks also close mid-step): every flushed step
    is there and what is read is a prefix of what was written."""
    path, last = _run_and_kill(tmp_path, stop=10**6, chunk_size=300, kill_after=8)
    log = read_log(path)
    assert not log.complete
    n_flushed = len(_expected_child_records(last + 1))
    assert len(log.records) >= n_flushed
    steps_read = max(r.step for r in log.records) + 1
    assert log.records == _expected_child_records(steps_read + 1)[: len(log.records)]
    out = tmp_path / "rec.mcap"
    assert recover(path, out) == len(log.records)
    assert read_log(out).records == log.records


# --------------------------------------------------------------------------- errors
def test_read_errors_name_the_file(tmp_path: Path) -> None:
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    text = tmp_path / "notes.mcap"
    text.write_text("hello, this is not mcap\n")
    cases = [tmp_path / "missing.mcap", tmp_path, empty, text]
    for p in cases:
        with pytest.raises(UserError) as exc:
            read_log(p)
        msg = str(exc.value)
        assert str(p) in msg and "\n" not in msg


def test_writer_unwritable_path_is_a_user_error(tmp_path: Path) -> None:
    target = tmp_path / "no-such-dir" / "run.mcap"
    with pytest.raises(UserError, match="no-such-dir"):
        WireLogWriter(target, metadata=META)


def test_recover_refuses_to_overwrite_its_input(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    _write_run(path, [[("k", b"\xfd")]])
    with pytest.raises(UserError, match="input"):
        recover(path, path)


# --------------------------------------------------------------------------- foxglove channels
def _conforms(obj, schema, where="$") -> None:
    """The official schema validates ``obj`` (jsonschema), and ``obj`` has no field the schema lacks."""
    if where == "$":
        import jsonschema

        jsonschema.validate(obj, schema)
    t = schema.get("type")
    if t == "object":
        assert isinstance(obj, dict), where
        props = schema.get("properties", {})
        for k, v in obj.items():
            assert k in props, f"{where}.{k} not in schema"
            _conforms(v, props[k], f"{where}.{k}")
    elif t == "array":
        assert isinstance(obj, list), where
        for i, v in enumerate(obj):
            _conforms(v, schema["items"], f"{where}[{i}]")
    elif t == "integer":
        assert isinstance(obj, int) and not isinstance(obj, bool), where
    elif t == "number":
        assert isinstance(obj, (int, float)) and not isinstance(obj, bool), where
    elif t == "string":
        assert isinstance(obj, str), where
    elif t == "boolean":
        assert isinstance(obj, bool), where
    if "minimum" in schema:
        assert obj >= schema["minimum"], where
    if "maximum" in schema:
        assert obj <= schema["maximum"], where


def test_grid_hand_checked() -> None:
    occ = np.array([[0, 100, -1], [50, np.nan, 7]])  # row 0 = bottom
    g = foxglove.grid(occ, timestamp_ns=2_500_000_001, resolution=0.5, origin=(1.0, -2.0))
    _conforms(g, foxglove.GRID_SCHEMA)
    assert g["timestamp"] == {"sec": 2, "nsec": 500_000_001}
    assert g["column_count"] == 3 and g["row_stride"] == 3 and g["cell_stride"] == 1
    assert g["cell_size"] == {"x": 0.5, "y": 0.5}
    assert g["pose"]["position"] == {"x": 1.0, "y": -2.0, "z": 0.0}
    assert g["fields"] == [{"name": "occupancy", "offset": 0, "type": 1}]
    assert base64.b64decode(g["data"]) == bytes([0, 100, 255, 50, 255, 7])


@given(occ=st.lists(st.lists(st.integers(-5, 300), min_size=1, max_size=6), min_size=1, max_size=6)
       .filter(lambda rows: len({len(r) for r in rows}) == 1))
def test_grid_bytes_property(occ) -> None:
    arr = np.array(occ)
    data = base64.b64decode(foxglove.grid(arr, timestamp_ns=0)["data"])
    h, w = arr.shape
    assert len(data) == h * w
    for y in range(h):
        for x in range(w):
            v = arr[y, x]
            assert data[y * w + x] == (v if 0 <= v <= 100 else 255)


def test_scene_hand_checked() -> None:
    s = foxglove.scene_of(
        timestamp_ns=10, positions={"seeker1": (2, 3)}, paths={"seeker1": [(0, 0), (1, 0), (1, 1)]},
        resolution=2.0, origin=(10.0, 20.0), shape="sphere",
    )
    _conforms(s, foxglove.SCENE_UPDATE_SCHEMA)
    pos, path = s["entities"]
    assert pos["id"] == "pos/seeker1" and len(pos["spheres"]) == 1 and pos["cubes"] == []
    centre = pos["spheres"][0]["pose"]["position"]
    assert (centre["x"], centre["y"]) == (15.0, 27.0)
    line = path["lines"][0]
    assert line["type"] == foxglove.LINE_STRIP
    assert [(p["x"], p["y"]) for p in line["points"]] == [(11.0, 21.0), (13.0, 21.0), (13.0, 23.0)]
    with pytest.raises(ValueError, match="shape"):
        foxglove.position_entity("a", (0, 0), timestamp_ns=0, shape="cone")


def test_json_channels_in_the_file(tmp_path: Path) -> None:
    path = tmp_path / "fox.mcap"
    with WireLogWriter(path, metadata=META) as w:
        for step in range(3):
            w.log_frame("flysend/cells/1", b"\xfd\x01\x02", step * 100, step)
            w.log_grid("maps/supporter", np.full((4, 5), -1), log_time_ns=step * 100 + 1, step=step, resolution=0.25)
            w.log_scene("scene", log_time_ns=step * 100 + 2, step=step, positions={"uav": (step, 0)},
                        paths={"s1": [(0, 0), (step, step)]})
            w.log_rejection("flysend/cells/2", "bad_crc", b"\xfd\xff", step * 100 + 3, step)
            w.end_step(step)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        by_topic = {c.topic: c for c in summary.channels.values()}
        schemas = summary.schemas
        assert by_topic["flysend/cells/1"].schema_id == 0
        assert by_topic["flysend/cells/1"].message_encoding == "mavlink2"
        for topic, name, schema in [
            ("maps/supporter", "foxglove.Grid", foxglove.GRID_SCHEMA),
            ("scene", "foxglove.SceneUpdate", foxglove.SCENE_UPDATE_SCHEMA),
        ]:
            ch = by_topic[topic]
            assert ch.message_encoding == "json"
            sch = schemas[ch.schema_id]
            assert (sch.name, sch.encoding) == (name, "jsonschema")
            assert json.loads(sch.data) == schema
        msgs = [(c.topic, m, json.loads(m.data)) for _s, c, m in reader.iter_messages(log_time_order=False)
                if c.message_encoding == "json"]
    grids = [o for t, _m, o in msgs if t == "maps/supporter"]
    assert len(grids) == 3 and all(base64.b64decode(g["data"]) == b"\xff" * 20 for g in grids)
    assert grids[0]["cell_size"] == {"x": 0.25, "y": 0.25}
    rejs = [(m.sequence, o) for t, m, o in msgs if t == REJECTIONS_TOPIC]
    assert rejs[2] == (2, {"key": "flysend/cells/2", "reason": "bad_crc", "step": 2, "frame_len": 2,
                           "frame_hex": "fdff"})
    for t, _m, o in msgs:
        _conforms(o, foxglove.GRID_SCHEMA if t == "maps/supporter" else
                  foxglove.SCENE_UPDATE_SCHEMA if t == "scene" else json.loads(schemas[by_topic[t].schema_id].data))


def test_topic_cannot_change_encoding(tmp_path: Path) -> None:
    with WireLogWriter(tmp_path / "a.mcap", metadata=META) as w:
        w.log_frame("x", b"\xfd", 0, 0)
        with pytest.raises(ValueError, match="encoding"):
            w.log_grid("x", np.zeros((2, 2)), log_time_ns=0, step=0)
