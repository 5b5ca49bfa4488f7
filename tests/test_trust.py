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


# -- findings 6 and 9: files and flags: one-line errors, nothing written, nothing lost -----------

from services.commands.cli import main  # noqa: E402

PAPER = str(ROOT / "configs" / "terrain32.yaml")


def _fails(capsys, argv, needle: str) -> str:
    t0 = time.monotonic()
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert needle in err and err.count("\n") == 1 and "Traceback" not in err, err
    assert time.monotonic() - t0 < 10, "a bad input must fail fast"
    return err


def _run_argv(out, *extra):
    return ["run", "--config", PAPER, "--framework", "milp1", "--budget-cells", "9", "--out", str(out), *extra]


def test_a_non_empty_out_is_refused_unless_force_and_replaced_whole(tmp_path, capsys):
    out = tmp_path / "o"
    assert main(_run_argv(out)) == 0
    first = (out / "result.json").read_bytes()
    (out / "mine.txt").write_text("keep me")
    _fails(capsys, _run_argv(out), "is not empty")
    assert (out / "result.json").read_bytes() == first and (out / "mine.txt").exists()  # nothing lost
    assert main(_run_argv(out, "--force")) == 0
    assert sorted(p.name for p in out.iterdir()) == ["arrays.npz", "frames.png", "result.json", "wire.mcap"]
    assert [p.name for p in tmp_path.iterdir()] == ["o"]  # no temporary sibling left


def test_a_run_that_fails_midway_leaves_the_earlier_run_whole(tmp_path, capsys, monkeypatch):
    out = tmp_path / "o"
    assert main(_run_argv(out)) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    import services.commands.cmd_run as cmd_run

    def boom(*a, **k):  # the drawing step dies after result.json and wire.mcap were written
        raise KeyboardInterrupt

    monkeypatch.setattr("services.experiments.figures.draw_frames", boom)
    assert main(_run_argv(out, "--force")) == 130
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert [p.name for p in tmp_path.iterdir()] == ["o"]
    assert cmd_run.staged_out  # (the mechanism under test)


def test_out_that_is_a_file(tmp_path, capsys):
    f = tmp_path / "f"
    f.write_text("x")
    _fails(capsys, _run_argv(f), "is a file")
    assert f.read_text() == "x"


@pytest.mark.parametrize("make, needle", [
    (lambda p: p.mkdir(), "is a directory"),
    (lambda p: p.write_bytes(b"map: \xff\xfe\n"), "not UTF-8"),
    (lambda p: p.write_text("name: x\n" + "#" * (1 << 20)), "bytes allowed"),
    (lambda p: os.mkfifo(p), "not a regular file"),
    (lambda p: p.write_text("map: maps/terrain32.yaml\nparams:\n  a: &a [1,1,1,1,1,1,1,1,1,1]\n"
                            + "".join(f"  {c}: &{c} [{', '.join(['*' + p_] * 10)}]\n"
                                      for p_, c in zip("abcdefgh", "bcdefghi"))), "alias bomb"),
])
def test_bad_config_files_fail_fast_in_one_line(tmp_path, capsys, make, needle):
    cfg = tmp_path / "c.yaml"
    make(cfg)
    _fails(capsys, ["run", "--config", str(cfg), "--framework", "ui", "--out", str(tmp_path / "o")], needle)
    assert not (tmp_path / "o").exists()


def _config_with(tmp_path, *, seekers: int = 1, width: int = 8, image: str | None = None) -> Path:
    from sim_vehicles.mapio import GridMap, save_map

    import numpy as np

    save_map(GridMap(np.zeros((2, width), dtype=np.int16)), tmp_path / "m.yaml")
    if image is not None:
        text = (tmp_path / "m.yaml").read_text().splitlines()
        (tmp_path / "m.yaml").write_text("\n".join(f"image: {image}" if ln.startswith("image:") else ln
                                                   for ln in text) + "\n")
    cfg = tmp_path / "c.yaml"
    cfg.write_text("map: m.yaml\nparams: {n_h: 1, n_s: 1}\nteam:\n  supporter: [1, 1]\n  seekers:\n"
                   + "    - {start: [1, 1], goal: [2, 2]}\n" * seekers)
    return cfg


@pytest.mark.parametrize("kw, needle", [
    ({"seekers": 201}, "201 seekers; at most 200"),
    ({"width": 65536}, "at most 65535 cells a side"),
    ({"image": "/dev/zero"}, "not a regular file"),
    ({"image": "fifo.pgm"}, "not a regular file"),
    ({"image": "bomb.png"}, "too many pixels"),  # PIL's DecompressionBombError, caught
    ({"image": "big.png"}, "pixels is more than the 100000000 allowed"),
    ({"image": "junk.png"}, "unreadable or corrupt image"),
])
def test_bad_teams_maps_and_images_are_refused_before_anything_is_written(tmp_path, capsys, kw, needle):
    import struct
    import zlib

    os.mkfifo(tmp_path / "fifo.pgm")
    for name, side in (("bomb.png", 20000), ("big.png", 12000)):  # 400 and 144 Mpx claimed in 70 bytes
        ihdr = struct.pack(">IIBBBBB", side, side, 8, 0, 0, 0, 0)
        (tmp_path / name).write_bytes(b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + ihdr
                                      + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
                                      + struct.pack(">I", 0) + b"IDAT" + struct.pack(">I", zlib.crc32(b"IDAT")))
    (tmp_path / "junk.png").write_bytes(b"no image format starts like this")
    cfg = _config_with(tmp_path, **kw)
    err = _fails(capsys, ["run", "--config", str(cfg), "--framework", "ui", "--out", str(tmp_path / "o")], needle)
    assert "BytesIO" not in err
    assert not (tmp_path / "o").exists()


def test_flags_that_would_be_silently_ignored_or_useless_are_errors(tmp_path, capsys):
    _fails(capsys, _run_argv(tmp_path / "o")[:-4] + ["--budget-bits", "3", "--out", str(tmp_path / "o")],
           "less than one cell (b0 = 17")
    _fails(capsys, _run_argv(tmp_path / "o", "--seed", "5"), "--seed: seeds the random teams of --trial")
    assert not (tmp_path / "o").exists()
    assert main(_run_argv(tmp_path / "o", "--seed", "5", "--trial", "1")) in (0, 1)


def test_export_tlog_refuses_to_overwrite_its_input(tmp_path, capsys):
    out = tmp_path / "o"
    assert main(_run_argv(out)) == 0
    log = out / "wire.mcap"
    before = log.read_bytes()
    _fails(capsys, ["log", "export-tlog", str(log), str(log)], "is the input file")
    os.link(log, tmp_path / "hard.mcap")
    _fails(capsys, ["log", "export-tlog", str(log), str(tmp_path / "hard.mcap")], "is the input file")
    assert log.read_bytes() == before


# -- finding 7: log recovery skips what is damaged and goes on ---------------------------------

def _records(blob: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, length) of every top-level MCAP record of an intact file."""
    out, pos = [], 8
    while pos + 9 <= len(blob) - 8:
        op, length = blob[pos], int.from_bytes(blob[pos + 1:pos + 9], "little")
        out.append((pos, op, length))
        pos += 9 + length
    return out


@pytest.fixture(scope="module")
def many_chunks(tmp_path_factory):
    """A wire log of 40 steps (one chunk each), killed before its summary, and its messages."""
    from protocol.wirelog import WireLogWriter
    from protocol.wirelog_read import read_log

    path = tmp_path_factory.mktemp("log") / "run.mcap"
    w = WireLogWriter(path, metadata={"map": "x", "b0_bits": 17, "budget_bits": 100, "period_steps": 1,
                                      "framework": "milp1", "run_id": "run", "version": "0"})
    for step in range(40):
        for i in range(3):
            w.log_frame(f"flysend/run/seeker/{1 + i}/request", bytes([0xFD, step, i]) * 20, step * 10**9 + i, step)
        w.end_step(step)
    blob = path.read_bytes()  # no finish(): as a SIGKILL leaves it
    return blob, read_log(path).records


def test_recover_skips_a_chunk_that_fails_its_crc_and_keeps_the_rest(tmp_path, capsys, many_chunks):
    from protocol.wirelog_read import read_log

    blob, records = many_chunks
    chunks = [(o, n) for o, op, n in _records(blob) if op == 0x06]
    assert len(chunks) >= 30
    bad = bytearray(blob)
    off, n = chunks[10]
    bad[off + 9 + n - 5] ^= 0xFF  # inside the compressed bytes of the 11th chunk
    off2, _ = chunks[20]
    bad[off2 + 1:off2 + 9] = (1 << 40).to_bytes(8, "little")  # a length claiming 2**40 bytes
    src = tmp_path / "bad.mcap"
    src.write_bytes(bytes(bad))
    rc = main(["log", "recover", str(src), "-o", str(tmp_path / "fixed.mcap")])
    out = capsys.readouterr().out
    assert rc == 0 and "skipped:" in out, out
    got = read_log(tmp_path / "fixed.mcap").records
    lost = {r.step for r in records} - {r.step for r in got}
    assert lost == {10, 20} and len(got) == len(records) - 6, (lost, len(got))
    assert [r for r in records if r.step not in lost] == got


def test_a_header_claiming_2_to_the_40_bytes_recovers_what_is_there(tmp_path, capsys, many_chunks):
    """The first record (the MCAP header) says it is 2**40 bytes long: every chunk after it, and the
    run's metadata record, are still recovered; and a chunk whose own uncompressed_size says 2**40
    costs nothing (decompression is capped, the CRC vouches for the data)."""
    from protocol.wirelog_read import read_log

    blob, records = many_chunks
    recs = _records(blob)
    assert recs[0][1] == 0x01  # the Header record
    bad = bytearray(blob)
    bad[recs[0][0] + 1:recs[0][0] + 9] = (1 << 40).to_bytes(8, "little")
    off, _n = next((o, n) for o, op, n in recs if op == 0x06)
    bad[off + 9 + 16:off + 9 + 24] = (1 << 40).to_bytes(8, "little")  # the first chunk's uncompressed_size
    src = tmp_path / "big.mcap"
    src.write_bytes(bytes(bad))
    t0 = time.monotonic()
    assert main(["log", "recover", str(src), "-o", str(tmp_path / "fixed.mcap")]) == 0
    assert "skipped: record claiming 1099511627776 bytes" in capsys.readouterr().out
    got = read_log(tmp_path / "fixed.mcap")
    assert got.records == records and got.metadata["framework"] == "milp1"
    assert time.monotonic() - t0 < 10


def test_magic_then_garbage_exits_non_zero(tmp_path, capsys):
    src = tmp_path / "g.mcap"
    src.write_bytes(b"\x89MCAP0\r\n" + bytes(range(256)) * 8)
    _fails(capsys, ["log", "recover", str(src)], "no readable record")
    assert not (tmp_path / "g.recovered.mcap").exists()


# -- finding 8: checkpoints are durable ---------------------------------------------------------

def test_a_checkpoint_is_fsynced_before_and_after_its_rename(tmp_path, monkeypatch):
    from protocol import checkpoint

    events: list[str] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append("fsync-dir" if os.path.isdir(f"/proc/self/fd/{fd}") else "fsync-file")
        real_fsync(fd)

    def replace(a, b):
        events.append("rename")
        real_replace(a, b)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    monkeypatch.setattr(checkpoint, "FSYNC", True)  # the default
    checkpoint.Checkpoint(tmp_path / "state", "supporter").save({"x": 1})
    assert events == ["fsync-file", "rename", "fsync-dir"]
    # FLYSEND_CHECKPOINT_FSYNC=0: the rename alone (atomic against a killed process, not a power cut).
    events.clear()
    monkeypatch.setattr(checkpoint, "FSYNC", False)
    checkpoint.Checkpoint(tmp_path / "state", "supporter").save({"x": 2})
    assert events == ["rename"]
    assert checkpoint.Checkpoint(tmp_path / "state", "supporter").load() == {"x": 2}


def test_checkpoint_fsync_is_on_unless_turned_off():
    import subprocess
    import sys

    code = "from protocol import checkpoint; print(checkpoint.FSYNC)"
    env = {k: v for k, v in os.environ.items() if k != "FLYSEND_CHECKPOINT_FSYNC"}
    for value, want in ((None, "True"), ("0", "False"), ("1", "True")):
        e = env if value is None else {**env, "FLYSEND_CHECKPOINT_FSYNC": value}
        out = subprocess.run([sys.executable, "-c", code], env=e, capture_output=True, text=True, check=True,
                             cwd=Path(__file__).resolve().parents[1]).stdout.strip()
        assert out == want, value


# -- findings 2 and 3: forged frames change nothing, are counted by reason, and blame nobody ----

def _forger(bus, spec, stop):
    """Joins the bus like any local process: on every tick, for every seeker, map cells marking its
    goal (and the cells around it) as obstacles, far over the budget, unsigned and with a wrong key."""
    from protocol import keys
    from protocol.bus import BusTimeout
    from protocol.cells import CellCodec
    from protocol.codec import Codec, Decoder
    from protocol.ids import COMPANION_COMPID, agent_sysid
    from protocol.messages import MapCells, RunState, StepTick
    from protocol.signing import SigningConfig

    cc = spec.cell_codec()
    plain = Codec(flysend, agent_sysid(0), COMPANION_COMPID, cell_codec=cc)
    wrong = Codec(flysend, agent_sysid(0), COMPANION_COMPID, cell_codec=cc,
                  signing=SigningConfig(bytes(32), 0, lambda: 10**9))
    ticks = bus.subscribe(keys.tick_key(spec.run_id))
    dec = Decoder(flysend, cell_codec=CellCodec(cc.occ_bits, cc.coord_bits, cc.b0))
    sent = 0
    while not stop:
        try:
            _key, frame = ticks.get(0.2)
        except BusTimeout:
            continue
        except Exception:  # the bus was closed: the run is over
            return sent
        for v in dec.feed(frame):
            if not isinstance(v, StepTick) or v.state != RunState.RUNNING:
                continue
            for sid in spec.seeker_ids:
                gx, gy = spec.team.seekers[sid - 1][1]
                cells = tuple((100, min(max(gx + dx, 0), spec.sc.width - 1), min(max(gy + dy, 0), spec.sc.height - 1))
                              for dx in range(-3, 4) for dy in range(-3, 4))
                msg = MapCells(sid, v.step, cc.b0, cells, seq=v.step)
                for codec in (plain, wrong):
                    for f in codec.encode(msg):
                        bus.publish(keys.cells_key(spec.run_id, sid), f)
                        sent += 1
    return sent


def test_forged_cells_change_nothing_are_counted_and_blame_nobody(tmp_path):
    import itertools
    import threading

    from protocol.bus import MemoryBus
    from protocol.logcli import summarize
    from protocol.signing import SigningConfig
    from protocol.wirelog_read import read_log
    from services.core.simulator import run_simulation
    from services.processes.agents import ClockService, RunSpec, SeekerService, SupporterService
    from services.runtime.config import load_config
    from services.runtime.runs import make_transport
    from sim_vehicles.world import World
    from test_agents import WorldLink, drive, same

    sc = load_config(ROOT / "configs" / "maze30.yaml")
    spec = RunSpec(sc, "milp1", 9, sc.team, None, "forged")
    ref = run_simulation(sc, "milp1", 9, transport=make_transport(sc, "milp1", 9, sc.team))
    ticks = itertools.count(1)
    signing = SigningConfig(KEY, 0, lambda: next(ticks))
    bus = MemoryBus()
    world = World(sc.occ, sc.params.phi_obs)
    clock = ClockService(spec, bus, tmp_path, timeout_s=20, signing=signing)
    services = [SupporterService(spec, bus, WorldLink(world, 0, sc.team.supporter, sc.params.n_h, "uav"),
                                 timeout_s=20, signing=signing)]
    services += [SeekerService(spec, sid, bus, WorldLink(world, sid, sc.team.seekers[sid - 1][0], sc.params.n_s, "ugv"),
                               timeout_s=20, signing=signing) for sid in spec.seeker_ids]
    stop: list = []
    forged: list[int] = []
    forger = threading.Thread(target=lambda: forged.append(_forger(bus, spec, stop)), daemon=True)
    forger.start()
    try:
        res = drive(clock, [s.run for s in services], lambda: None)
    finally:
        stop.append(1)
        forger.join(10)
        bus.close()
    same(ref, res)  # the forgery changed nothing
    assert forged and forged[0] > 0
    rej = res.extra["rejections"]
    assert rej.get("unsigned", 0) > 0 and rej.get("bad_signature", 0) > 0, rej
    assert res.extra["rejections_by_process"]["recorder"]["unsigned"] > 0
    result = __import__("json").loads((tmp_path / "result.json").read_text())
    assert result["rejections"] == rej
    # The wire log: the forger's frames are rejections, not the supporter's over-budget traffic.
    s = summarize(read_log(tmp_path / "wire.mcap"))
    assert s["budget_violations"] == 0 and s["max_bits_per_period"] <= spec.budget_bits
    assert s["total_cells"] == ref.cells_sent
    # every forged frame the recorder saw is in the log as a rejection (the forger may still be
    # sending after the last step was recorded, so not necessarily all it sent)
    recorder = res.extra["rejections_by_process"]["recorder"]
    assert s["rejections"]["by_reason"] == recorder and 0 < recorder["unsigned"] <= forged[0]


def test_launch_gives_its_children_a_fresh_key_by_default_and_only_through_the_environment(capsys):
    import argparse

    from protocol.signing import ENV_VAR
    from services.commands.cmd_launch import run_environ

    a = run_environ(argparse.Namespace(), {"PATH": "/bin"})
    b = run_environ(argparse.Namespace(), {"PATH": "/bin"})
    assert len(bytes.fromhex(a[ENV_VAR])) == 32 and a[ENV_VAR] != b[ENV_VAR]  # per run, random
    assert run_environ(argparse.Namespace(), {ENV_VAR: "ab" * 32})[ENV_VAR] == "ab" * 32  # the user's key wins
    off = run_environ(argparse.Namespace(insecure_no_signing=True), {ENV_VAR: "ab" * 32})
    assert ENV_VAR not in off and "--insecure-no-signing" in capsys.readouterr().err


def test_launch_hands_the_key_to_its_supervisor_never_to_a_command_line(tmp_path, monkeypatch):
    """What `flysend launch` starts: the key in the children's environment, in no argv. (That every
    frame of a default launch is signed, and that no file of the run holds the key, is checked on
    every real launch of tests/test_launch_equality.py.)"""
    from protocol.signing import ENV_VAR
    import services.processes.supervisor as supervisor

    monkeypatch.delenv(ENV_VAR, raising=False)
    seen: dict = {}

    class Fake:
        def __init__(self, specs, out_dir, **kw):
            seen["key"], seen["argv"] = kw["environ"][ENV_VAR], [" ".join(s.argv) for s in specs]
            seen["env"] = [s.env for s in specs]
            self.restarts = []

        def __enter__(self):
            return self

        def __exit__(self, *a):
            return False

        def wait(self):
            return 3

    monkeypatch.setattr(supervisor, "Supervisor", Fake)
    assert main(["launch", "--config", PAPER, "--framework", "milp1", "--out", str(tmp_path / "o")]) == 3
    key = seen["key"]
    assert len(bytes.fromhex(key)) == 32
    assert not any(key in a for a in seen["argv"]) and not any(key in str(e) for e in seen["env"])


# -- finding 8 (memory): a long-lived Zenoh session declares a bounded set of keys ----------------

def test_a_session_serving_run_after_run_declares_a_bounded_set_of_token_keys():
    """Every subscription announces itself with a liveliness token; with a fresh id each time, every run
    added new keys that Zenoh keeps state for in every session of the mesh (the RSS growth per run).
    Closed subscriptions' ids are reused: 50 subscribe/close cycles declare the same key again."""
    import threading

    import zenoh

    from protocol.keys import TOKEN_PREFIX
    from protocol.zenoh_bus import ZenohBus
    from protocol.zenoh_config import ZenohEndpoint, free_tcp_port

    port = free_tcp_port()
    seen: set[str] = set()
    lock = threading.Lock()
    with ZenohBus(ZenohEndpoint.peer_listening(port)) as watcher, \
            ZenohBus(ZenohEndpoint.peer_connecting(port)) as bus:
        def on_token(sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                with lock:
                    seen.add(str(sample.key_expr))

        sub = watcher.session.liveliness().declare_subscriber(f"{TOKEN_PREFIX}/**", on_token)
        try:
            keep = bus.subscribe("flysend/soak/clock/tick")  # one that stays open throughout
            for _ in range(50):
                s = bus.subscribe(["flysend/soak/seeker/1/cells", "flysend/soak/clock/tick"])
                bus.wait_for_subscribers("flysend/soak/clock/tick", 2, timeout=10)
                s.close()
            keep.close()
        finally:
            sub.undeclare()
    with lock:
        names = {k.split("/")[2] for k in seen}
    assert len(names) <= 2, sorted(names)


def test_launch_refuses_a_non_empty_out_before_starting_anything(tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / "result.json").write_text("an earlier run")
    _fails(capsys, ["launch", "--config", PAPER, "--framework", "ui", "--out", str(out)], "is not empty")
    assert sorted(p.name for p in out.iterdir()) == ["result.json"]
    assert (out / "result.json").read_text() == "an earlier run"
