"""``flysend log``: inspect (text and --json), export-tlog, recover, error paths."""
from __future__ import annotations

import json
import os
import struct
from collections import defaultdict
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol.cells import CellCodec
from protocol.codec import Codec
from protocol.dialect import flysend
from protocol.logcli import default_recovered_path, format_summary, summarize
from protocol.messages import MapCells, StepTick
from protocol.wirelog import WireLogWriter
from protocol.wirelog_read import read_log
from services.commands.cli import main

B0 = 17  # 32 x 32 map: 7 occupancy bits + 2 x 5 coordinate bits


def _meta(budget, period_steps=1):
    return dict(b0_bits=B0, budget_bits=budget, period_steps=period_steps, map="maps/t32.yaml",
                framework="voi-milp", run_id="cli", version="0.1.0")


def _cells(n: int, salt: int = 0) -> tuple:
    return tuple(((i * 7 + salt) % 101, (i + salt) % 32, (i // 32 + salt) % 32) for i in range(n))


def _codec() -> Codec:
    return Codec(flysend, 1, 1, cell_codec=CellCodec(7, 5))


def _synthetic(path: Path, *, finish: bool = True) -> list[int]:
    """A run with known bits: budget 340 bits (20 cells) per period of 2 steps.

    period 0: seeker 1 gets 10 cells (step 0), seeker 2 10 (step 1)  -> 340 bits
    period 1: seeker 1 gets 15 cells (step 2), seeker 2 6 (step 3)   -> 357 bits, over budget
    period 2: seeker 2 gets 20 cells (step 4), logged on two keys    -> 340 bits
    Returns the file size after each end_step.
    """
    codec = _codec()
    sends = {0: [(1, 10)], 1: [(2, 10)], 2: [(1, 15)], 3: [(2, 6)], 4: [(2, 20)], 5: []}
    sizes = []
    w = WireLogWriter(path, metadata=_meta(340, period_steps=2))
    seq = defaultdict(int)
    for step, plan in sends.items():
        t = step * 10**9
        for (frame,) in [codec.encode(StepTick(step))]:
            w.log_frame("flysend/step", frame, t, step)
        for seeker, n in plan:
            for frame in codec.encode(MapCells(seeker, step, B0, _cells(n, step), seq[seeker])):
                w.log_frame(f"flysend/cells/{seeker}", frame, t + 1, step)
                if step == 4:  # the receiver's link logs the same bytes again
                    w.log_frame(f"link/seeker{seeker}", frame, t + 2, step)
            seq[seeker] += 1
        if step in (1, 3):
            w.log_rejection("flysend/cells/2", "bad_crc", b"\xfd\x09", t + 3, step)
        if step == 3:
            w.log_rejection("flysend/req/1", "unknown_msgid", b"\xfd\x01", t + 4, step)
        w.end_step(step)
        sizes.append(os.path.getsize(path))
    if finish:
        w.close()
    else:  # simulate a killed writer: never finished, file left as is
        w._file.flush()
    return sizes


def _run(argv, capsys) -> tuple[int, str, str]:
    rc = main(argv)
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_inspect_json_known_bits(tmp_path: Path, capsys) -> None:
    path = tmp_path / "run.mcap"
    _synthetic(path)
    rc, out, err = _run(["log", "inspect", "--json", str(path)], capsys)
    assert rc == 0 and err == ""
    s = json.loads(out)
    assert s["complete"] is True
    assert s["b0_bits"] == 17 and s["budget_bits"] == 340 and s["period_steps"] == 2
    assert [(p["period"], p["bits"], p["cells"]) for p in s["periods"]] == [
        (0, 340, 20), (1, 357, 21), (2, 340, 20)]
    assert s["periods"][1]["seekers"] == {"1": {"cells": 15, "bits": 255, "frames": 1},
                                          "2": {"cells": 6, "bits": 102, "frames": 1}}
    assert s["max_bits_per_period"] == 357
    assert s["budget_violations"] == 1 and s["violating_periods"] == [1]
    assert s["duplicate_frames"] == 1
    assert s["b0_mismatches"] == 0
    assert s["rejections"]["total"] == 3
    assert s["rejections"]["by_reason"] == {"bad_crc": 2, "unknown_msgid": 1}
    channels = {c["topic"]: c for c in s["channels"]}
    log = read_log(path)
    for topic in channels:
        recs = [r for r in log.records if r.topic == topic]
        assert channels[topic]["frames"] == len(recs)
        assert channels[topic]["bytes"] == sum(len(r.data) for r in recs)
    assert channels["flysend/step"]["frames"] == 6
    assert channels["flysend/rejections"]["frames"] == 3


def test_inspect_text(tmp_path: Path, capsys) -> None:
    path = tmp_path / "run.mcap"
    _synthetic(path)
    rc, out, _ = _run(["log", "inspect", str(path)], capsys)
    assert rc == 0
    assert "complete" in out and "INCOMPLETE" not in out
    assert "budget violations: 1 (periods 1)" in out
    assert "OVER BUDGET" in out
    assert "bad_crc: 2" in out
    assert "flysend/cells/1" in out


def test_inspect_killed_file(tmp_path: Path, capsys) -> None:
    path = tmp_path / "run.mcap"
    sizes = _synthetic(path, finish=False)
    killed = tmp_path / "killed.mcap"
    killed.write_bytes(path.read_bytes()[: sizes[3] + 5])  # steps 0..3 flushed, a torn tail
    rc, out, _ = _run(["log", "inspect", "--json", str(killed)], capsys)
    assert rc == 0
    s = json.loads(out)
    assert s["complete"] is False
    assert [(p["period"], p["bits"]) for p in s["periods"]] == [(0, 340), (1, 357)]
    assert s["budget_violations"] == 1
    rc, out, _ = _run(["log", "inspect", str(killed)], capsys)
    assert "INCOMPLETE" in out


def test_unbudgeted_run_has_no_violations(tmp_path: Path, capsys) -> None:
    path = tmp_path / "fi.mcap"
    codec = _codec()
    with WireLogWriter(path, metadata=_meta(None)) as w:
        for frame in codec.encode(MapCells(1, 0, B0, _cells(225), 0)):  # FI: a 15 x 15 window, split
            w.log_frame("flysend/cells/1", frame, 0, 0)
        w.end_step(0)
    s = json.loads(_run(["log", "inspect", "--json", str(path)], capsys)[1])
    assert s["budget_bits"] is None and s["budget_violations"] == 0
    assert s["periods"][0]["seekers"]["1"]["cells"] == 225
    assert s["periods"][0]["seekers"]["1"]["frames"] > 1
    assert s["max_bits_per_period"] == 225 * B0


sends = st.lists(st.tuples(st.integers(0, 12), st.integers(0, 3), st.integers(0, 60)), max_size=20)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(sends=sends, period_steps=st.integers(1, 4), budget=st.integers(0, 2000))
def test_summary_matches_an_oracle(tmp_path: Path, sends, period_steps, budget) -> None:
    """Per-period bits from the frame headers equal cells x b0 summed from the values sent."""
    path = tmp_path / "p.mcap"
    codec = _codec()
    oracle: dict[int, dict[int, int]] = defaultdict(lambda: defaultdict(int))
    with WireLogWriter(path, metadata=_meta(budget, period_steps)) as w:
        for k, (step, seeker, n) in enumerate(sorted(sends)):
            for frame in codec.encode(MapCells(seeker, step, B0, _cells(n, k), k)):
                w.log_frame(f"flysend/cells/{seeker}", frame, step * 10**9 + k, step)
            oracle[step // period_steps][seeker] += n * B0
    s = summarize(read_log(path))
    got = {p["period"]: {int(k): v["bits"] for k, v in p["seekers"].items()} for p in s["periods"]}
    assert got == {p: dict(v) for p, v in oracle.items()}
    totals = {p: sum(v.values()) for p, v in oracle.items()}
    assert s["budget_violations"] == sum(1 for b in totals.values() if b > budget)
    assert s["max_bits_per_period"] == max(totals.values(), default=0)


def test_summary_with_a_stub_header_function(tmp_path: Path) -> None:
    """The inspector only needs the header callable: frames here are plain structs."""
    path = tmp_path / "stub.mcap"
    with WireLogWriter(path, metadata=_meta(100)) as w:
        for step, (seeker, count) in enumerate([(1, 3), (2, 7), (1, 6)]):
            w.log_frame("c", struct.pack("<BBB", seeker, step, count), step, step)
    stub = lambda f: (f[0], f[1], 0, 10, f[2])  # noqa: E731
    s = summarize(read_log(path), header_fn=stub)
    assert [p["bits"] for p in s["periods"]] == [30, 70, 60]
    assert s["budget_violations"] == 0
    assert s["b0_mismatches"] == 3  # the stub says b0 = 10, the run says 17
    assert "b0 other than" in format_summary(s)


def test_export_tlog_command(tmp_path: Path, capsys) -> None:
    path = tmp_path / "run.mcap"
    _synthetic(path)
    out = tmp_path / "run.tlog"
    rc, text, _ = _run(["log", "export-tlog", str(path), str(out)], capsys)
    frames = [r.data for r in read_log(path).records if r.encoding == "mavlink2"]
    assert rc == 0 and f"wrote {len(frames)} MAVLink frames" in text
    assert out.stat().st_size == sum(8 + len(f) for f in frames)


def test_recover_command(tmp_path: Path, capsys) -> None:
    path = tmp_path / "run.mcap"
    sizes = _synthetic(path, finish=False)
    killed = tmp_path / "killed.mcap"
    killed.write_bytes(path.read_bytes()[: sizes[2] + 1])
    rc, text, _ = _run(["log", "recover", str(killed)], capsys)
    default = tmp_path / "killed.recovered.mcap"
    n = len(read_log(killed).records)
    assert rc == 0 and f"recovered {n} messages" in text and str(default) in text
    rec = read_log(default)
    assert rec.complete and rec.records == read_log(killed).records
    explicit = tmp_path / "x.mcap"
    rc, _, _ = _run(["log", "recover", str(killed), "-o", str(explicit)], capsys)
    assert rc == 0 and read_log(explicit).records == rec.records
    assert default_recovered_path("a/b.mcap") == "a/b.recovered.mcap"
    assert default_recovered_path("a/b.log") == "a/b.log.recovered.mcap"


@pytest.mark.parametrize("command", ["inspect", "export-tlog", "recover"])
@pytest.mark.parametrize("kind", ["missing", "directory", "empty", "text", "bad-metadata"])
def test_bad_input_exits_2_with_one_line(tmp_path: Path, capsys, command, kind) -> None:
    target = tmp_path / f"{kind}.mcap"
    if kind == "directory":
        target.mkdir()
    elif kind == "empty":
        target.write_bytes(b"")
    elif kind == "text":
        target.write_text("time,x,y\n0,1,2\n")
    elif kind == "bad-metadata":
        with WireLogWriter(target, metadata=dict(_meta(None), b0_bits="seventeen")):
            pass
        if command != "inspect":
            return  # only inspect reads the numbers
    argv = ["log", command, str(target)] + ([str(tmp_path / "o.tlog")] if command == "export-tlog" else [])
    rc, out, err = _run(argv, capsys)
    assert rc == 2
    assert out == ""
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("flysend: error: ")
    assert str(target) in lines[0]
    assert "Traceback" not in err


def test_bad_output_paths_exit_2(tmp_path: Path, capsys) -> None:
    path = tmp_path / "run.mcap"
    _synthetic(path)
    for argv, name in [
        (["log", "export-tlog", str(path), str(tmp_path / "nodir" / "o.tlog")], "nodir"),
        (["log", "recover", str(path), "-o", str(tmp_path / "nodir" / "o.mcap")], "nodir"),
        (["log", "recover", str(path), "-o", str(path)], str(path)),
    ]:
        rc, _, err = _run(argv, capsys)
        assert rc == 2 and len(err.splitlines()) == 1 and name in err


def test_log_without_subcommand_is_a_usage_error(capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["log"])
    assert exc.value.code == 2
