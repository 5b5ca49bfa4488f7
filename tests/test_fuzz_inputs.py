"""Fuzzing every process input: the vehicle, the services' inboxes, a live SITL, and the CI fuzz target.

Inputs: random bytes, mutations of real frames (bit flips, truncations,
splices; ``fuzz/corpus``), and well-formed frames with hostile field values
(NaN / inf / huge floats, huge steps, cells off the map, other vehicles'
target ids, spoofed source ids). The oracles:

* a :class:`SimVehicle` behind its :class:`VehicleFramer` never raises, every
  byte is accepted or counted as rejected, it stays on the map (a UGV off
  obstacles), and its state (position, mission, armed, ...) changes only when
  a message that commands that state reached it; with a signing key nothing
  but the key holder's fresh frames reach it at all;
* agent services on a bus that adds garbage after every frame produce the
  same run as on a clean bus (and, signed, also ignore forged and replayed
  well-formed frames);
* a ``flysend sitl`` process fuzzed over UDP still answers and counted it;
* ``fuzz/fuzz_decoders.py`` runs clean for a few seconds and fails loudly.
"""
from __future__ import annotations

import importlib.util
import itertools
import json
import math
import os
import random
import select
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
# At import time, not inside a strategy: importing a module that defines @given tests while drawing
# trips hypothesis's nested-@given health check (6.1xx).
from test_codec_fuzz import mutate as codec_mutate

from protocol import keys
from protocol.bus import MemoryBus
from protocol.cells import CellCodec
from protocol.codec import REJECTION_REASONS, Codec, Decoder
from protocol.dialect import flysend
from protocol.messages import MapCells, PathRequest, StepDone, StepTick
from protocol.signing import SigningConfig, timestamp_from_seconds
from sim_vehicles.vehicle import VehicleFramer
from test_codec_fuzz import mutate as codec_mutate  # imported here: importing it mid-draw nests its @given

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("fuzz_decoders", ROOT / "fuzz" / "fuzz_decoders.py")
fz = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fz)

CORPUS = fz.load_corpus()
KEY = bytes(range(40, 72))
WRONG_KEY = bytes(range(41, 73))
NOW = 1000.0
OWN = {"uav": fz.UAV_SYSID, "ugv": fz.UGV_SYSID}

# -- (a) the vehicle behind its framer -------------------------------------------------

HOSTILE_FLOATS = st.one_of(st.sampled_from([math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 0.0, 1.0, -1.0,
                                            0.5, 2.0, 1e9, 250000.0, 32.0]), st.floats(width=32))
I32 = st.one_of(st.sampled_from([0, -1, 2**31 - 1, -2**31]), st.integers(-2**31, 2**31 - 1))
U16 = st.one_of(st.sampled_from([0, 1, 2, 65535]), st.integers(0, 65535))
COMMANDS = st.one_of(st.sampled_from([16, 176, 224, 246, 300, 400, 510, 511, 512, 520]), U16)


@st.composite
def hostile_message(draw, target=None):
    """A well-formed frame with hostile field values, from a drawn (possibly spoofed) source."""
    d = flysend
    ts = draw(st.sampled_from([0, 1, 2, 3, 255])) if target is None else target
    tc = draw(st.sampled_from([0, 1, 191]))
    f = lambda: draw(HOSTILE_FLOATS)  # noqa: E731
    kind = draw(st.sampled_from(["cmd_long", "cmd_int", "target", "count", "item_int", "item", "set_current",
                                 "clear", "request_list", "request_int", "ack", "step", "param_read", "ftp",
                                 "timesync"]))
    if kind == "cmd_long":
        msg = d.MAVLink_command_long_message(ts, tc, draw(COMMANDS), draw(st.integers(0, 255)),
                                             f(), f(), f(), f(), f(), f(), f())
    elif kind == "cmd_int":
        msg = d.MAVLink_command_int_message(ts, tc, draw(st.integers(0, 255)), draw(COMMANDS), 0, 0,
                                            f(), f(), f(), f(), draw(I32), draw(I32), f())
    elif kind == "target":
        msg = d.MAVLink_set_position_target_local_ned_message(
            0, ts, tc, draw(st.sampled_from([1, 7, 8, 0])), draw(st.sampled_from([0b110111111000, 0, 0xFFFF])),
            f(), f(), f(), 0, 0, 0, 0, 0, 0, 0, 0)
    elif kind == "count":
        msg = d.MAVLink_mission_count_message(ts, tc, draw(U16), draw(st.sampled_from([0, 1, 2, 255])))
    elif kind == "item_int":
        msg = d.MAVLink_mission_item_int_message(ts, tc, draw(U16), draw(st.sampled_from([0, 1, 3, 5, 6, 99])),
                                                 draw(COMMANDS), draw(st.integers(0, 2)), 1, f(), f(), f(), f(),
                                                 draw(I32), draw(I32), f(), draw(st.sampled_from([0, 1, 255])))
    elif kind == "item":
        msg = d.MAVLink_mission_item_message(ts, tc, draw(U16), draw(st.sampled_from([0, 1, 3])), draw(COMMANDS),
                                             0, 1, f(), f(), f(), f(), f(), f(), f(), 0)
    elif kind == "set_current":
        msg = d.MAVLink_mission_set_current_message(ts, tc, draw(U16))
    elif kind == "clear":
        msg = d.MAVLink_mission_clear_all_message(ts, tc, draw(st.sampled_from([0, 1, 255])))
    elif kind == "request_list":
        msg = d.MAVLink_mission_request_list_message(ts, tc, draw(st.sampled_from([0, 1, 255])))
    elif kind == "request_int":
        msg = d.MAVLink_mission_request_int_message(ts, tc, draw(U16), 0)
    elif kind == "ack":
        msg = d.MAVLink_mission_ack_message(ts, tc, draw(st.integers(0, 255)), 0)
    elif kind == "step":
        msg = d.MAVLink_flysend_step_message(draw(st.sampled_from([0, 1, 2, 2**32 - 1])) if draw(st.booleans())
                                             else draw(st.integers(0, 2**32 - 1)), draw(st.integers(0, 255)))
    elif kind == "param_read":
        msg = d.MAVLink_param_request_read_message(ts, tc, draw(st.binary(max_size=16)), draw(st.integers(-32768, 32767)))
    elif kind == "ftp":
        msg = d.MAVLink_file_transfer_protocol_message(0, ts, tc, list(draw(st.binary(min_size=251, max_size=251))))
    else:
        msg = d.MAVLink_timesync_message(draw(st.integers(-2**63, 2**63 - 1)), draw(st.integers(-2**63, 2**63 - 1)))
    src = (draw(st.sampled_from([1, 2, 66, 255])), draw(st.sampled_from([1, 190, 191])))
    return msg, src


def pack(msg, src, key: bytes | None = None, ts_s: float = NOW) -> bytes:
    mav = flysend.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    if key is not None:
        mav.signing.secret_key, mav.signing.sign_outgoing = key, True
        mav.signing.timestamp = timestamp_from_seconds(ts_s)
    return bytes(msg.pack(mav))


def mutate(draw, frame: bytes) -> bytes:
    """tests/test_codec_fuzz.py's mutations, at least one of them."""
    return codec_mutate(draw, frame, at_least=1)


@st.composite
def datagram(draw, pool=None):
    """One datagram: random, mutated, spliced, hostile-valued, or several of those back to back."""
    pool = CORPUS if pool is None else pool
    kind = draw(st.sampled_from(["random", "mutated", "crc_fixed", "splice", "hostile", "hostile", "several"]))
    if kind == "random":
        return draw(st.binary(max_size=300))
    if kind == "mutated":
        return mutate(draw, draw(st.sampled_from(pool)))
    if kind == "crc_fixed":
        return bytes(fz.fix_crc(bytearray(mutate(draw, draw(st.sampled_from(pool))))))
    if kind == "splice":
        a, b = draw(st.sampled_from(pool)), draw(st.sampled_from(pool))
        return a[: draw(st.integers(0, len(a)))] + b[draw(st.integers(0, len(b))):]
    if kind == "hostile":
        return pack(*draw(hostile_message()))
    return b"".join(draw(st.sampled_from([*pool, pack(*draw(hostile_message()))])) for _ in range(draw(st.integers(2, 4))))


def snapshot(v) -> tuple:
    return (v.pos, v.armed, v.mission_running, v.mission_finished, v.guided_target, v.last_step,
            [(it.command, it.frame, it.x, it.y) for it in v.mission.items()], v.mission.current_seq)


class Probe:
    """A vehicle behind its framer, with every message that reached ``handle`` recorded."""

    def __init__(self, kind: str, key: bytes | None = None) -> None:
        self.v = fz.vehicle(kind)
        self.rejected_bytes = 0
        self.framer = VehicleFramer(self.v, signing_key=key, on_reject=self._on_reject)
        self.handled: list = []
        handle = self.v.handle
        self.v.handle = lambda m, now: (self.handled.append(m), handle(m, now))[1]

    def _on_reject(self, reason: str, frame: bytes) -> None:
        if reason != "incomplete":
            self.rejected_bytes += len(frame)

    def feed(self, data: bytes) -> tuple[tuple, tuple, list]:
        """Feed one datagram; (state before, state after, messages handled)."""
        before, self.handled = snapshot(self.v), []
        accounted = self.framer.decoder.accepted_bytes + self.rejected_bytes
        self.framer.feed(data, NOW)
        self.framer.poll(NOW)
        assert self.framer.decoder.accepted_bytes + self.rejected_bytes - accounted == len(data)
        assert set(self.framer.rejections) <= set(REJECTION_REASONS)
        w = self.v.world
        assert w.inside(self.v.pos) and (self.v.kind == "uav" or w.traversable(self.v.pos)), self.v.pos
        return before, snapshot(self.v), self.handled


def _targets(m, sysid: int) -> bool:
    return getattr(m, "target_system", 0) in (0, sysid) and getattr(m, "target_component", 0) in (0, 1)


def explained(before: tuple, after: tuple, handled: list, sysid: int) -> bool:
    """Whether a state change is one that a message that reached the vehicle commands."""
    types = {m.get_type() for m in handled if _targets(m, sysid) and
             (m.get_srcSystem(), m.get_srcComponent()) != (sysid, 1)}
    commands = {m.command for m in handled if m.get_type() in ("COMMAND_LONG", "COMMAND_INT")
                and _targets(m, sysid)}
    reboot = 246 in commands
    pos, armed, running, finished, guided, last_step, items, cur = (a != b for a, b in zip(before, after))
    ok = True
    if pos or last_step:
        ok &= "FLYSEND_STEP" in types or reboot
    if armed:
        # PX4: MISSION_START arms; a landed UAV disarms itself a few steps after touchdown.
        ok &= bool(commands & {300, 400}) or reboot or "FLYSEND_STEP" in types
    if items:
        ok &= bool(types & {"MISSION_COUNT", "MISSION_ITEM", "MISSION_ITEM_INT", "MISSION_CLEAR_ALL"}) or reboot
    if running or finished or cur:
        ok &= bool(types & {"COMMAND_LONG", "COMMAND_INT", "SET_POSITION_TARGET_LOCAL_NED", "FLYSEND_STEP",
                            "MISSION_COUNT", "MISSION_ITEM", "MISSION_ITEM_INT", "MISSION_CLEAR_ALL",
                            "MISSION_SET_CURRENT"})
    if guided:
        ok &= bool(types & {"COMMAND_LONG", "COMMAND_INT", "SET_POSITION_TARGET_LOCAL_NED", "FLYSEND_STEP"})
    return ok


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(["uav", "ugv"]), st.lists(datagram(), min_size=1, max_size=6))
def test_vehicle_state_changes_only_by_a_command_that_reached_it(kind, inputs):
    p = Probe(kind)
    arm = pack(flysend.MAVLink_command_long_message(OWN[kind], 1, 400, 0, 1, 0, 0, 0, 0, 0, 0), (255, 190))
    p.feed(arm)  # armed first, so that commands can move it
    for data in inputs:
        before, after, handled = p.feed(data)
        if before != after:
            assert explained(before, after, handled, OWN[kind]), (before, after, [m.get_type() for m in handled])
    # It still answers.
    hb = pack(flysend.MAVLink_command_long_message(OWN[kind], 1, 512, 0, 0, 0, 0, 0, 0, 0, 0), (254, 190))
    assert any(flysend.MAVLink(None).parse_buffer(f)[0].get_type() == "HEARTBEAT" for f, _ in p.framer.feed(hb, NOW))


@settings(max_examples=150, deadline=None)
@given(st.sampled_from(["uav", "ugv"]), st.data())
def test_frames_for_another_vehicle_change_nothing_and_are_counted(kind, data):
    p = Probe(kind)
    other = data.draw(st.sampled_from([s for s in (1, 2, 3, 200) if s != OWN[kind]]))
    msg, src = data.draw(hostile_message(target=other))
    refused = p.v.refusals["other_target"]
    before, after, handled = p.feed(pack(msg, src))
    if msg.get_type() != "FLYSEND_STEP":  # the tick carries no target: it is the lockstep's
        assert before == after
        if handled and hasattr(msg, "target_system") and not msg.get_type().startswith("MISSION_") \
                and src != (OWN[kind], 1):
            assert p.v.refusals["other_target"] == refused + 1


def captured_session(kind: str) -> list[bytes]:
    """What the key holder sent: arm, a move, mission upload and start, ticks (all signed, fresh)."""
    sysid = OWN[kind]
    comp = Codec(flysend, sysid, 191, cell_codec=CellCodec.for_map(fz.W, fz.H),
                 signing=SigningConfig(KEY, 0, lambda: timestamp_from_seconds(NOW)))
    d = flysend
    frame = fz.cell_frame()
    north, east, _ = frame.cell_to_local_ned(2, 5)
    lat, lon = frame.cell_to_global_int(1, 5)
    msgs = [d.MAVLink_command_long_message(sysid, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0),
            d.MAVLink_set_position_target_local_ned_message(0, sysid, 1, 1, 0b110111111000, north, east, 0,
                                                            0, 0, 0, 0, 0, 0, 0, 0),
            d.MAVLink_mission_count_message(sysid, 1, 1, 0),
            d.MAVLink_mission_item_int_message(sysid, 1, 0, 6, 16, 0, 1, 0, 0, 0, 0, lat, lon, 10, 0),
            d.MAVLink_command_long_message(sysid, 1, 300, 0, 0, 0, 0, 0, 0, 0, 0)]
    frames = [comp.encode_mavlink(m) for m in msgs]
    frames += [comp.encode(StepTick(k))[0] for k in (1, 2)]
    return frames


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(["uav", "ugv"]), st.data())
def test_a_signed_vehicle_takes_nothing_from_a_peer_without_the_key(kind, data):
    p = Probe(kind, KEY)
    session = captured_session(kind)
    for f in session:
        before, after, handled = p.feed(f)
        assert handled  # the key holder is obeyed
    assert p.v.armed and p.framer.rejections == {}
    accepted = p.framer.decoder.accepted
    inputs = data.draw(st.lists(st.one_of(
        datagram(pool=session),                                   # replays, mutations, splices of the session
        st.sampled_from(session),                                 # plain replays
        hostile_message().map(lambda ms: pack(*ms)),              # unsigned
        hostile_message().map(lambda ms: pack(*ms, key=WRONG_KEY)),  # signed with another key
    ), min_size=1, max_size=6))
    for f in inputs:
        rejected = sum(p.framer.rejections.values())
        before, after, handled = p.feed(f)
        assert before == after and handled == []
        assert p.framer.decoder.accepted == accepted
        assert f == b"" or sum(p.framer.rejections.values()) > rejected


# -- (b) the services' inboxes -----------------------------------------------------------

class HostileBus(MemoryBus):
    """A MemoryBus that follows every frame with garbage on keys of the run.

    Garbage is what every inbox must drop: random bytes, 1-3 bit flips (a
    CRC-16 catches them all at these lengths), truncations, MAVLink 1 and
    unknown-id frames, well-formed frames with values out of the dialect's
    range; with ``signing`` also the frame's value re-sent unsigned, signed
    with another key, and the frame itself replayed on its key.
    """

    def __init__(self, spec, seed: int, signing: bool, with_reports: bool = False) -> None:
        super().__init__()
        self.rng = random.Random(seed)
        self.signing = signing
        self.lock = threading.Lock()
        run, sids = spec.run_id, spec.seeker_ids
        agents = [0, *sids]
        self.keys = [keys.tick_key(run)]
        for s in sids:
            self.keys += [keys.request_key(run, s), keys.cells_key(run, s), keys.ack_key(run, s)]
        for a in agents:
            self.keys += [keys.done_key(run, a), keys.sensor_key(run, a), keys.vehicle_tx_key(run, a + 1),
                          keys.vehicle_rx_key(run, a + 1)]
            if with_reports:
                self.keys.append(keys.report_key(run, a))
        cc, (w, h) = spec.cell_codec(), spec.map_size
        self.cc = cc
        self.decoder = Decoder(flysend, cell_codec=cc, map_size=spec.map_size)  # reads what is published
        forger = Codec(flysend, 200, 191, cell_codec=cc)
        d, mav = flysend, flysend.MAVLink(None, srcSystem=1, srcComponent=191)
        self.fixed = [
            bytes(d.MAVLink_flysend_step_message(3, 77).pack(mav)),               # bad_enum
            bytes(d.MAVLink_flysend_step_done_message(1, 3, 99).pack(mav)),       # bad_enum
            bytes(d.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mav, force_mavlink1=True)),  # mavlink1
            bytes(d.MAVLink_flysend_path_request_message(1, 0, math.nan, 1, 1, 0, 1, 0, 0xFFFF, 0xFFFF, [0] * 57, [0] * 57).pack(mav)),
            bytes(d.MAVLink_flysend_path_request_message(1, 0, 0.5, w + 3, 1, 0, 1, 0, 0xFFFF, 0xFFFF, [0] * 57, [0] * 57).pack(mav)),
            bytes(d.MAVLink_flysend_sensor_patch_message(1, 0, 0, 0, 0, 3, 0, 1, [0] * 242).pack(mav)),  # bad_patch
            bytes(d.MAVLink_flysend_map_cells_message(1, 0, 0, (cc.b0 + 1) % 256, 0, 0, 1, [0] * 244).pack(mav)),
            bytes(d.MAVLink_flysend_map_cells_message(1, 0, 0, cc.b0, 255, 0, 1, [0] * 244).pack(mav)),  # bad_count
            bytes.fromhex("fd0900000001f0ffffff") + bytes(11),                    # unknown msgid
        ]
        if 2 ** cc.coord_bits > w:
            self.fixed += forger.encode(MapCells(1, 0, cc.b0, ((0, w, 0),), 0))  # cell_out_of_map
        self.signer = {k: Codec(flysend, 1, 191, cell_codec=cc, signing=SigningConfig(
            k, 0, itertools.count(10**9).__next__)) for k in (WRONG_KEY,)} if signing else {}
        self.injected = 0

    def _garbage(self, key: str, frame: bytes) -> list[tuple[str, bytes]]:
        r = self.rng
        out = [r.randbytes(r.randint(0, 120)), frame[: r.randrange(len(frame))] if frame else b"",
               r.choice(self.fixed)]
        flipped = bytearray(frame)
        for i in r.sample(range(len(flipped) * 8), min(len(flipped) * 8, r.randint(1, 3))):
            flipped[i // 8] ^= 1 << (i % 8)
        out.append(bytes(flipped))
        same_key = [(key, r.randbytes(40))]
        if self.signing and frame[:1] == b"\xfd":
            same_key.append((key, frame))  # a replay on its own key, after the original
            for v in self.decoder.feed(frame):
                if isinstance(v, (StepTick, StepDone, PathRequest, MapCells)):
                    # The same value, well formed, from a forger: unsigned and wrongly signed.
                    try:
                        out += Codec(flysend, frame[5], frame[6], cell_codec=self.cc).encode(v)
                        out += self.signer[WRONG_KEY].encode(v)
                    except ValueError:
                        pass
        return [(r.choice(self.keys), g) for g in out] + same_key

    def publish(self, key: str, frame: bytes) -> None:
        super().publish(key, frame)
        if keys.parse_key(key)[0] == "report":
            return
        with self.lock:
            batch = self._garbage(key, bytes(frame))
            self.injected += len(batch)
        for k, g in batch:
            super().publish(k, g)


def run_services(spec, bus, signing: bool):
    """tests/test_agents.py's harness: the services in threads, stub vehicle links."""
    from services.processes.agents import ClockService, SeekerService, SupporterService
    from sim_vehicles.world import World

    from test_agents import WorldLink, drive

    sign = (lambda: SigningConfig(KEY, 0, itertools.count(1).__next__)) if signing else (lambda: None)
    world = World(spec.sc.occ, spec.sc.params.phi_obs)
    clock = ClockService(spec, bus, None, timeout_s=20, wire_log=False, signing=sign())
    services = []
    if spec.policy != "none":
        services.append(SupporterService(spec, bus, WorldLink(world, 0, spec.team.supporter, spec.sc.params.n_h,
                                                              "uav"), timeout_s=20, signing=sign()))
    for sid in spec.seeker_ids:
        services.append(SeekerService(spec, sid, bus, WorldLink(world, sid, spec.team.seekers[sid - 1][0],
                                                                spec.sc.params.n_s, "ugv"),
                                      timeout_s=20, signing=sign()))
    return drive(clock, [s.run for s in services], bus.close)


def same(a, b):
    for f in ("cost", "steps", "reached", "cells_received", "trajectory"):
        assert [getattr(s, f) for s in a.seekers] == [getattr(s, f) for s in b.seekers], f
    assert a.cells_sent == b.cells_sent and a.steps == b.steps
    assert a.supporter_trajectory == b.supporter_trajectory


@pytest.fixture(scope="module")
def maze():
    from services.runtime.config import load_config

    return load_config(ROOT / "configs" / "maze30.yaml")


@pytest.fixture(scope="module")
def clean_runs(maze):
    """The reference: each framework's run on a clean, unsigned bus (signing changes no result)."""
    from services.processes.agents import RunSpec

    cache = {}

    def get(framework):
        if framework not in cache:
            cache[framework] = run_services(RunSpec(maze, framework, 9, maze.team, None, f"clean-{framework}"),
                                            MemoryBus(), False)
        return cache[framework]
    return get


@pytest.mark.timeout(60)
@pytest.mark.parametrize("framework,signing", [("milp1", False), ("milp1", True), ("fi0", True)])
def test_garbage_on_every_key_changes_no_run(maze, clean_runs, framework, signing, run_id):
    from services.processes.agents import RunSpec

    spec = RunSpec(maze, framework, 9, maze.team, None, run_id)
    bus = HostileBus(spec, seed=len(framework) + signing, signing=signing)
    hostile = run_services(spec, bus, signing)
    assert bus.injected > 1000
    same(clean_runs(framework), hostile)


@pytest.mark.timeout(60)
def test_garbage_on_the_report_keys_changes_no_run(maze, clean_runs, run_id):
    from services.processes.agents import RunSpec

    spec = RunSpec(maze, "milp1", 9, maze.team, None, run_id)
    bus = HostileBus(spec, seed=7, signing=False, with_reports=True)
    same(clean_runs("milp1"), run_services(spec, bus, False))


# -- (c) a live SITL over UDP ---------------------------------------------------------------

@pytest.mark.timeout(60)
@pytest.mark.parametrize("signed", [False, True])
def test_a_sitl_fuzzed_over_udp_survives_and_counts(signed):
    config = ROOT / "configs" / "terrain32.yaml"
    env = {k: v for k, v in os.environ.items() if k != "FLYSEND_SIGNING_KEY"}
    env["PYTHONPATH"] = str(ROOT)
    if signed:
        env["FLYSEND_SIGNING_KEY"] = KEY.hex()
    proc = subprocess.Popen([sys.executable, "-m", "services.commands.cli", "sitl", "uav", "--config", str(config),
                             "--link", "udpin:127.0.0.1:0", "--lockstep"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)
    try:
        ready, _, _ = select.select([proc.stdout], [], [], 30)
        line = proc.stdout.readline() if ready else ""
        assert " ready on udpin:127.0.0.1:" in line, (line, proc.stderr.read() if not ready else "")
        addr = ("127.0.0.1", int(line.rsplit(":", 1)[1]))
        rng = random.Random(11)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        sent = 0
        for i in range(600):
            data = fz.mutate(rng, CORPUS) if i % 3 else rng.randbytes(rng.randint(1, 400))
            if data:
                sock.sendto(data, addr)
                sent += 1
        # Then a fresh GCS asks for a HEARTBEAT (signed when the SITL has a key) until the SITL
        # acknowledges the command: it still serves. (UDP may drop part of a burst under load,
        # so the request is repeated, and the counts below are bounds, not equalities.)
        mav = flysend.MAVLink(None, srcSystem=254, srcComponent=190)
        if signed:
            mav.signing.secret_key, mav.signing.sign_outgoing = KEY, True
            mav.signing.timestamp = timestamp_from_seconds(time.time() - 1_420_070_400)
        deadline = time.monotonic() + 15
        heard = False
        next_ask = 0.0
        while not heard and time.monotonic() < deadline:
            if time.monotonic() >= next_ask:
                sock.sendto(bytes(mav.command_long_encode(1, 1, 512, 0, 0, 0, 0, 0, 0, 0, 0).pack(mav)), addr)
                next_ask = time.monotonic() + 0.5
            r, _, _ = select.select([sock], [], [], 0.1)
            if r:
                heard = any(m.get_type() == "COMMAND_ACK" and m.command == 512
                            for m in mav.parse_buffer(sock.recv(65535)) or [])
        sock.close()
        assert heard and proc.poll() is None
    finally:
        proc.terminate()
        out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    counters = json.loads(next(ln for ln in out.splitlines() if " counters " in ln).split(" counters ", 1)[1])
    assert set(counters["rejected"]) <= set(REJECTION_REASONS)
    assert sum(counters["rejected"].values()) >= (sent // 2 if signed else sent // 8), json.dumps(counters)
    if signed:
        assert counters["accepted"] >= 1 and counters["refused"] == {}, json.dumps(counters)
        assert {"unsigned", "bad_signature", "replay"} & set(counters["rejected"])


# -- the CI fuzz target ----------------------------------------------------------------------

@pytest.mark.timeout(60)
def test_the_fuzz_target_runs_clean_for_a_few_seconds():
    got = subprocess.run([sys.executable, str(ROOT / "fuzz" / "fuzz_decoders.py"), "--seconds", "5"],
                         capture_output=True, text=True, cwd=ROOT, timeout=50)
    assert got.returncode == 0, got.stdout + got.stderr
    assert "no exception" in got.stdout


def test_the_fuzz_target_fails_loudly(monkeypatch, capsys):
    def boom(self, data):
        if len(data) > 30:
            raise KeyError("planted")

    monkeypatch.setattr(fz.Targets, "feed", boom)
    assert fz.run(5.0, 1, CORPUS) == 1
    out = capsys.readouterr().out
    assert "raised KeyError" in out and "input hex " in out


def test_the_committed_corpus_is_the_generated_one():
    """fuzz/corpus/ is what ``--write-corpus`` writes (real frames of today's dialect)."""
    assert sorted(CORPUS) == sorted(fz.seed_frames().values())


def test_a_udpin_link_answers_a_bounded_number_of_peers():
    """A flood from ever-new source ports keeps only the most recent peers (and the link still answers them)."""
    from protocol.udp import UdpEndpoint

    ep = UdpEndpoint("udpin:127.0.0.1:0", max_peers=3)
    senders = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(6)]
    for s in senders:
        s.bind(("127.0.0.1", 0))
    try:
        for s in [*senders, senders[1]]:  # senders[1] again: it becomes the newest
            s.sendto(b"x", ("127.0.0.1", ep.local_port))
            assert ep.wait(5)
            _data, addr = ep.recv()
            ep.add_peer(addr)  # what the SITL does once a frame from addr passed every check
        assert ep.peers == [s.getsockname() for s in (senders[4], senders[5], senders[1])]
        ep.send(b"hello")
        for s in (senders[4], senders[5], senders[1]):
            assert select.select([s], [], [], 5)[0] and s.recv(10) == b"hello"
    finally:
        ep.close()
        for s in senders:
            s.close()
