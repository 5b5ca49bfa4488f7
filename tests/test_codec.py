"""Frame codec conformance: golden vectors, round trips, bad input, signing."""
from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.cells import CellCodec
from protocol.codec import (
    CELL_DATA_BYTES,
    MSG_ID_MAP_CELLS,
    MSG_ID_PATH_REQUEST,
    MSG_ID_STEP,
    PATCH_VALUES_PER_FRAME,
    REJECTION_REASONS,
    WAYPOINTS_PER_FRAME,
    Codec,
    Decoder,
    FrameInfo,
    frame_info,
    iter_frames,
    map_cells_header,
)
from protocol.dialect import flysend
from protocol.errors import UserError
from protocol.messages import (
    CellsAck,
    MapCells,
    PathRequest,
    RunState,
    SensorPatch,
    StepDone,
    StepStatus,
    StepTick,
)
from protocol.signing import ENV_VAR, SigningConfig, load_signing_key, timestamp_from_seconds

GOLDEN = Path(__file__).resolve().parent / "golden" / "vectors.json"
TYPES = {c.__name__: c for c in (PathRequest, MapCells, SensorPatch, StepTick, StepDone, CellsAck)}
KEY = bytes(range(32))
CC17 = CellCodec(7, 5)


# -- value <-> JSON (golden vectors) -------------------------------------------

def value_to_json(v) -> dict:
    """A message value as JSON-able fields (tuples become lists, enums ints)."""
    d = {"type": type(v).__name__}
    for name in v.__slots__:
        x = getattr(v, name)
        if isinstance(x, tuple):
            x = [list(e) if isinstance(e, tuple) else e for e in x]
        elif isinstance(x, bool):
            pass
        elif isinstance(x, int):
            x = int(x)
        d[name] = x
    return d


def value_from_json(d: dict):
    d = dict(d)
    cls = TYPES[d.pop("type")]
    for name in ("goal",):
        if name in d:
            d[name] = tuple(d[name])
    for name in ("waypoints", "cells"):
        if name in d:
            d[name] = tuple(tuple(e) for e in d[name])
    if "values" in d:
        d["values"] = tuple(d["values"])
    if cls is StepTick:
        d["state"] = RunState(d["state"])
    if cls is StepDone:
        d["status"] = StepStatus(d["status"])
    return cls(**d)


def crc_mcrf4xx(data: bytes) -> int:
    """CRC-16/MCRF4XX written out from the MAVLink spec (oracle for pymavlink's)."""
    crc = 0xFFFF
    for b in data:
        tmp = (b ^ crc) & 0xFF
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


def golden():
    return json.loads(GOLDEN.read_text(encoding="utf-8"))


def golden_codec_pair(vec):
    cc = CellCodec(*vec["cell_codec"])
    sc = None
    if vec["signing"]:
        s = vec["signing"]
        sc = SigningConfig(bytes.fromhex(s["key"]), s["link_id"], lambda: s["timestamp"])
    enc = Codec(flysend, vec["sysid"], vec["compid"], cell_codec=cc, signing=sc)
    dec = Decoder(flysend, cell_codec=cc, map_size=tuple(vec["map_size"]), signing=sc)
    return enc, dec


def feed_all(dec, frames):
    out = []
    for f in frames:
        out += dec.feed(f)
    return out


# -- golden vectors --------------------------------------------------------------

GOLDEN_VECTORS = golden()


def test_golden_vectors_cover_every_custom_message_and_signing():
    kinds = {v["value"].get("type") for v in GOLDEN_VECTORS}
    assert set(TYPES) <= kinds
    assert any(v["signing"] for v in GOLDEN_VECTORS)
    assert any(len(v["frames"]) > 1 for v in GOLDEN_VECTORS if v["value"].get("type") == "MapCells")


@pytest.mark.parametrize("vec", GOLDEN_VECTORS, ids=[v["name"] for v in GOLDEN_VECTORS])
def test_golden_encode_gives_the_committed_bytes(vec):
    enc, _ = golden_codec_pair(vec)
    if "mavpackettype" in vec["value"]:
        fields = {k: v for k, v in vec["value"].items() if k != "mavpackettype"}
        msg = flysend.mavlink_map[flysend.MAVLINK_MSG_ID_HEARTBEAT](**fields)
        frames = [enc.encode_mavlink(msg)]
    else:
        frames = enc.encode(value_from_json(vec["value"]))
    assert [f.hex() for f in frames] == vec["frames"]


@pytest.mark.parametrize("vec", GOLDEN_VECTORS, ids=[v["name"] for v in GOLDEN_VECTORS])
def test_golden_decode_gives_the_committed_fields(vec):
    _, dec = golden_codec_pair(vec)
    out = feed_all(dec, [bytes.fromhex(h) for h in vec["frames"]])
    assert len(out) == 1 and not dec.rejections
    if "mavpackettype" in vec["value"]:
        assert {"mavpackettype": out[0].get_type(), **{k: getattr(out[0], k) for k in out[0].get_fieldnames()}} == vec["value"]
    else:
        assert value_to_json(out[0]) == vec["value"]


@pytest.mark.parametrize("vec", GOLDEN_VECTORS, ids=[v["name"] for v in GOLDEN_VECTORS])
def test_golden_frames_parse_with_pymavlinks_own_parser(vec):
    """Independent check: pymavlink's stream parser accepts our frames (and signatures)."""
    mav = flysend.MAVLink(None)
    if vec["signing"]:
        mav.signing.secret_key = bytes.fromhex(vec["signing"]["key"])
    data = b"".join(bytes.fromhex(h) for h in vec["frames"])
    msgs = mav.parse_buffer(data)
    assert msgs is not None and len(msgs) == len(vec["frames"])
    for i, m in enumerate(msgs):
        assert m.get_type() != "BAD_DATA"
        assert m.get_srcSystem() == vec["sysid"] and m.get_srcComponent() == vec["compid"]
        assert m.get_seq() == i
        assert m.get_signed() == bool(vec["signing"])


def test_hand_checked_step_frame():
    frame = Codec(flysend, 1, 1, cell_codec=CC17).encode(StepTick(5))[0]
    # magic, len=1 (zeros trimmed), flags 0 0, seq 0, sys 1, comp 1, msgid 54003 LE, payload 05
    head = bytes.fromhex("fd 01 00 00 00 01 01 f3 d2 00 05")
    assert frame[:11] == head
    crc = crc_mcrf4xx(head[1:] + bytes([flysend.MAVLink_flysend_step_message.crc_extra]))
    assert frame[11:] == struct.pack("<H", crc)


def test_hand_checked_map_cells_payload():
    frame = Codec(flysend, 1, 1, cell_codec=CC17).encode(MapCells(2, 7, 17, ((100, 31, 0), (0, 0, 0), (55, 17, 3)), seq=9))[0]
    # step u32, seq u16, seeker, b0, count, part, part_count, then 3 cells * 17 bits = 7 bytes
    assert frame[10:21] == struct.pack("<IHBBBBB", 7, 9, 2, 17, 3, 0, 1)
    assert frame[21:-2] == bytes.fromhex("c9f000001bc460")


# -- round trips -------------------------------------------------------------------

W = H = 32
u8 = st.integers(0, 255)
u32 = st.integers(0, 2**32 - 1)
coord = st.integers(0, W - 1)
cell = st.tuples(coord, coord)
eps = st.floats(0.0, 1.0)

path_requests = st.builds(
    PathRequest, u8, u32, eps, cell, st.lists(cell, max_size=200).map(tuple), st.none() | cell
)
map_cells = st.builds(
    lambda s, t, cells, seq: MapCells(s, t, 17, tuple(cells), seq),
    u8, u32, st.lists(st.tuples(st.integers(0, 100), coord, coord), max_size=400), st.integers(0, 65535),
)


@st.composite
def sensor_patches(draw):
    w = draw(st.integers(1, 40))
    h = draw(st.integers(1, 40))
    x0 = draw(st.integers(0, 64 - w))
    y0 = draw(st.integers(0, 64 - h))
    values = draw(st.lists(st.integers(0, 100), min_size=w * h, max_size=w * h))
    return SensorPatch(draw(u8), draw(u32), x0, y0, w, h, tuple(values))


others = st.one_of(
    st.builds(StepTick, u32, st.sampled_from(list(RunState))),
    st.builds(StepDone, u8, u32, st.sampled_from(list(StepStatus))),
    st.builds(CellsAck, u8, st.integers(0, 65535), u32),
)


def roundtrip(value, map_size=(W, H)):
    enc = Codec(flysend, 7, 1, cell_codec=CC17)
    dec = Decoder(flysend, cell_codec=CC17, map_size=map_size)
    frames = enc.encode(value)
    out = feed_all(dec, frames)
    assert out == [value]
    assert not dec.rejections and dec.pending == 0
    return frames


@settings(max_examples=60, deadline=None)
@given(path_requests)
def test_path_request_roundtrip_and_split(req):
    frames = roundtrip(req)
    assert len(frames) == max(1, math.ceil(len(req.waypoints) / WAYPOINTS_PER_FRAME))
    infos = [frame_info(f) for f in frames]
    assert all(i.msgid == MSG_ID_PATH_REQUEST and i.payload_len <= 255 for i in infos)


@settings(max_examples=60, deadline=None)
@given(map_cells)
def test_map_cells_roundtrip_split_and_bit_exact_size(msg):
    frames = roundtrip(msg)
    per = CELL_DATA_BYTES * 8 // 17
    assert len(frames) == max(1, math.ceil(len(msg.cells) / per))
    counts = []
    for f in frames:
        seeker, step, seq, b0, count = map_cells_header(f)
        assert (seeker, step, seq, b0) == (msg.seeker, msg.step, msg.seq, 17)
        counts.append(count)
        info = frame_info(f)
        # payload = 11 header bytes + the packed cells, minus trimmed trailing zeros
        assert info.payload_len <= 11 + CC17.packed_len(count)
        assert info.total_len == len(f)
    assert sum(counts) == len(msg.cells)


@settings(max_examples=40, deadline=None)
@given(sensor_patches())
def test_sensor_patch_roundtrip_and_split(patch):
    frames = roundtrip(patch, map_size=(64, 64))
    assert len(frames) == math.ceil(patch.width * patch.height / PATCH_VALUES_PER_FRAME)


def test_epsilon_arrives_exactly():
    """eps (eq. 6) feeds the MILP (eq. 15): the bus must not round it."""
    req = PathRequest(1, 0, 5 / 6, (13, 15), ((13, 1), (13, 4)))
    roundtrip(req)


def test_15x15_patch_is_one_frame():
    patch = SensorPatch(0, 1, 0, 0, 15, 15, tuple([100] * 225))
    assert len(roundtrip(patch)) == 1


@settings(max_examples=40, deadline=None)
@given(others)
def test_small_messages_roundtrip(value):
    (frame,) = roundtrip(value)
    assert frame[0] == 0xFD


@settings(max_examples=20, deadline=None)
@given(st.lists(st.one_of(path_requests, map_cells, others), min_size=1, max_size=6))
def test_a_datagram_of_many_frames_decodes_in_order(values):
    enc = Codec(flysend, 7, 1, cell_codec=CC17)
    dec = Decoder(flysend, cell_codec=CC17, map_size=(W, H))
    datagram = b"".join(f for v in values for f in enc.encode(v))
    assert dec.feed(datagram) == values
    assert list(iter_frames(datagram)) == [f for f in iter_frames(datagram)]
    assert b"".join(iter_frames(datagram)) == datagram


def test_fi_225_cells_at_19_bits_take_three_frames():
    cc = CellCodec(7, 6, 19)
    msg = MapCells(1, 3, 19, tuple((i % 101, i % 15, i // 15) for i in range(225)), seq=1)
    frames = Codec(flysend, 1, 1, cell_codec=cc).encode(msg)
    assert len(frames) == 3 and [map_cells_header(f)[4] for f in frames] == [102, 102, 21]
    dec = Decoder(flysend, cell_codec=cc, map_size=(64, 64))
    assert feed_all(dec, frames) == [msg]


def test_sequence_numbers_wrap_per_codec():
    a = Codec(flysend, 1, 1, cell_codec=CC17)
    b = Codec(flysend, 2, 1, cell_codec=CC17)
    seqs = [frame_info(a.encode(StepTick(i))[0]).seq for i in range(300)]
    assert seqs == [i % 256 for i in range(300)]
    assert frame_info(b.encode(StepTick(0))[0]).seq == 0


def test_frames_are_mavlink2_whatever_the_environment(monkeypatch):
    monkeypatch.delenv("MAVLINK20", raising=False)
    monkeypatch.setenv("MAVLINK10", "1")
    frame = Codec(flysend, 1, 1, cell_codec=CC17).encode(CellsAck(1, 2, 3))[0]
    assert frame[0] == 0xFD


def test_a_mavlink1_dialect_is_refused():
    from pymavlink.dialects.v10 import common as v1

    with pytest.raises(ValueError, match="MAVLink 2"):
        Codec(v1, 1, 1, cell_codec=CC17)
    with pytest.raises(ValueError, match="MAVLink 2"):
        Decoder(v1, cell_codec=CC17)


def test_standard_messages_pass_through():
    enc = Codec(flysend, 9, 1, cell_codec=CC17)
    frame = enc.encode_mavlink(flysend.MAVLink_heartbeat_message(2, 0, 0, 0, 4, 3))
    (m,) = Decoder(flysend, cell_codec=CC17).feed(frame)
    assert m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 9 and m.type == 2


# -- header helpers --------------------------------------------------------------------

def test_frame_info_and_map_cells_header():
    enc = Codec(flysend, 42, 3, cell_codec=CC17, signing=SigningConfig(KEY, 1, lambda: 5))
    f = enc.encode(MapCells(6, 77, 17, ((1, 2, 3),), seq=500))[0]
    assert frame_info(f) == FrameInfo(MSG_ID_MAP_CELLS, 42, 3, 0, len(f) - 12 - 13, True, len(f))
    assert map_cells_header(f) == (6, 77, 500, 17, 1)
    g = enc.encode(StepTick(1))[0]
    assert frame_info(g).msgid == MSG_ID_STEP and map_cells_header(g) is None
    assert map_cells_header(b"") is None and map_cells_header(b"\xfe" * 20) is None
    with pytest.raises(ValueError, match="shorter"):
        frame_info(f[:5])
    with pytest.raises(ValueError, match="marker"):
        frame_info(b"\x00" * 12)


def test_map_cells_header_restores_trimmed_zeros():
    # count 0 and part fields 0: everything after b0 is trimmed
    enc = Codec(flysend, 1, 1, cell_codec=CC17)
    f = enc.encode_mavlink(flysend.MAVLink_flysend_map_cells_message(0, 0, 0, 17, 0, 0, 0, [0] * 244))
    assert frame_info(f).payload_len == 8
    assert map_cells_header(f) == (0, 0, 0, 17, 0)


# -- encoder errors --------------------------------------------------------------------

@pytest.mark.parametrize(
    "value, match",
    [
        (PathRequest(1, 1, float("nan"), (0, 0), ()), "epsilon"),
        (PathRequest(1, 1, 1.5, (0, 0), ()), "epsilon"),
        (PathRequest(256, 1, 0.5, (0, 0), ()), "seeker"),
        (PathRequest(1, 1, 0.5, (0, 70000), ()), "goal y"),
        (PathRequest(1, 1, 0.5, (0, 0), ((0, 0),) * (WAYPOINTS_PER_FRAME * 255 + 1)), "waypoints"),
        (MapCells(1, 1, 19, ((1, 1, 1),)), "b0"),
        (MapCells(1, 1, 17, ((101, 1, 1),)), "occupancy"),
        (MapCells(1, 1, 17, ((1, 32, 1),)), "x=32"),
        (MapCells(1, 1, 17, ((1, 1, 1),), seq=70000), "seq"),
        (SensorPatch(1, 1, 0, 0, 2, 2, (0, 0, 0)), "values"),
        (SensorPatch(1, 1, 0, 0, 0, 2, ()), "width"),
        (SensorPatch(1, 1, 0, 0, 1, 1, (101,)), "values\\[0\\]"),
        (StepTick(-1), "step"),
        (StepDone(1, 1, 9), "status"),
        (CellsAck(1, 1, 2**32), "bitmap"),
        (PathRequest(1, 1, 0.5, 7, ()), "cannot encode PathRequest"),
        (MapCells(1, 1, 17, (5,)), "MapCells.cells\\[0\\]"),
        ("hello", "cannot encode"),
    ],
)
def test_encode_refuses_bad_values_with_a_one_line_message(value, match):
    enc = Codec(flysend, 1, 1, cell_codec=CC17)
    with pytest.raises(ValueError, match=match) as exc:
        enc.encode(value)
    assert "\n" not in str(exc.value)
    assert enc.seq == 0  # nothing consumed


# -- bad input: dropped, counted, state untouched ----------------------------------------

@pytest.fixture
def pair():
    enc = Codec(flysend, 5, 1, cell_codec=CC17)
    seen = []
    dec = Decoder(flysend, cell_codec=CC17, map_size=(20, 20), on_reject=lambda r, f: seen.append((r, f)))
    return enc, dec, seen


def raw(enc, msg):
    """Pack a pymavlink message object without the Codec's validation."""
    return enc.encode_mavlink(msg)


def assert_state_kept(enc, dec, half):
    """A partial set started before the bad frame still completes after it."""
    out = dec.feed(half[1])
    assert len(out) == 1 and isinstance(out[0], MapCells)
    good = enc.encode(StepTick(99))[0]
    assert dec.feed(good) == [StepTick(99)]


def start_partial(enc, dec):
    msg = MapCells(1, 50, 17, tuple((i % 101, i % 20, i % 7) for i in range(150)), seq=3)
    frames = enc.encode(msg)
    assert len(frames) == 2
    assert dec.feed(frames[0]) == [] and dec.pending == 1
    return frames


def bad_frames(enc):
    d = flysend
    good = enc.encode(StepTick(1))[0]
    bad_crc = bytearray(good)
    bad_crc[10] ^= 0x40
    unknown = bytearray(good)
    unknown[7:10] = (60999).to_bytes(3, "little")
    flags = bytearray(good)
    flags[2] = 0x02
    zero8 = [0] * 57
    nopos = (0xFFFF, 0xFFFF)
    nan_eps = raw(enc, d.MAVLink_flysend_path_request_message(1, 50, float("nan"), 1, 1, 0, 1, 0, *nopos, zero8, zero8))
    big_eps = raw(enc, d.MAVLink_flysend_path_request_message(1, 50, 1.25, 1, 1, 0, 1, 0, *nopos, zero8, zero8))
    neg_eps = raw(enc, d.MAVLink_flysend_path_request_message(1, 50, -0.01, 1, 1, 0, 1, 0, *nopos, zero8, zero8))
    far_cell = Codec(flysend, 5, 1, cell_codec=CC17).encode(MapCells(1, 50, 17, ((0, 25, 3),), seq=1))[0]
    far_goal = enc.encode(PathRequest(1, 50, 0.5, (20, 0), ()))[0]
    far_wp = enc.encode(PathRequest(1, 50, 0.5, (0, 0), ((3, 21),)))[0]
    far_pos = enc.encode(PathRequest(1, 50, 0.5, (0, 0), ((3, 2),), (4, 20)))[0]
    far_patch = enc.encode(SensorPatch(1, 50, 10, 10, 11, 2, (0,) * 22))[0]
    bad_part = raw(enc, d.MAVLink_flysend_step_done_message(1, 1, max(StepStatus) + 1))  # one past the enum
    part_ge = raw(enc, d.MAVLink_flysend_map_cells_message(1, 50, 3, 17, 0, 2, 2, [0] * 244))
    part_zero = raw(enc, d.MAVLink_flysend_map_cells_message(1, 50, 3, 17, 0, 0, 0, [0] * 244))
    conflict = raw(enc, d.MAVLink_flysend_map_cells_message(1, 50, 3, 17, 1, 1, 3, [0] * 244))
    dup_part = raw(enc, d.MAVLink_flysend_map_cells_message(1, 50, 3, 17, 1, 0, 2, [0] * 244))
    wrong_b0 = raw(enc, d.MAVLink_flysend_map_cells_message(1, 50, 3, 19, 1, 0, 1, [0] * 244))
    too_many = raw(enc, d.MAVLink_flysend_map_cells_message(1, 50, 3, 17, 115, 0, 1, [0] * 244))
    occ = raw(enc, d.MAVLink_flysend_map_cells_message(1, 50, 4, 17, 1, 0, 1, [0xFF] + [0] * 243))
    patch_occ = raw(enc, d.MAVLink_flysend_sensor_patch_message(1, 50, 0, 0, 1, 1, 0, 1, [101] + [0] * 241))
    patch_parts = raw(enc, d.MAVLink_flysend_sensor_patch_message(1, 50, 0, 0, 16, 16, 0, 1, [0] * 242))
    patch_empty = raw(enc, d.MAVLink_flysend_sensor_patch_message(1, 50, 0, 0, 0, 3, 0, 1, [0] * 242))
    wp_count = raw(enc, d.MAVLink_flysend_path_request_message(1, 50, 0.5, 1, 1, 0, 1, 60, *nopos, zero8, zero8))
    v1 = bytes([0xFE, 2, 0, 1, 1, 0, 9, 9, 0, 0])
    return [
        ("truncated", good[:-1]),
        ("truncated", good[:6]),
        ("bad_crc", bytes(bad_crc)),
        ("unknown_msgid", bytes(unknown)),
        ("bad_flags", bytes(flags)),
        ("bad_magic", b"\x00\x01garbage"),
        ("mavlink1", v1),
        ("bad_epsilon", nan_eps),
        ("bad_epsilon", big_eps),
        ("bad_epsilon", neg_eps),
        ("cell_out_of_map", far_cell),
        ("cell_out_of_map", far_goal),
        ("cell_out_of_map", far_wp),
        ("cell_out_of_map", far_pos),
        ("cell_out_of_map", far_patch),
        ("bad_enum", bad_part),
        ("bad_part", part_ge),
        ("bad_part", part_zero),
        ("bad_part", conflict),
        ("duplicate_part", dup_part),
        ("bad_b0", wrong_b0),
        ("bad_count", too_many),
        ("bad_occupancy", occ),
        ("bad_occupancy", patch_occ),
        ("bad_part", patch_parts),
        ("bad_patch", patch_empty),
        ("bad_count", wp_count),
    ]


def test_every_bad_frame_is_dropped_with_its_reason_and_state_kept(pair):
    enc, dec, seen = pair
    cases = bad_frames(enc)
    half = start_partial(enc, dec)
    for reason, frame in cases:
        before = dict(dec.rejections)
        assert dec.feed(frame) == [], reason
        after = dict(dec.rejections)
        assert after.get(reason, 0) == before.get(reason, 0) + 1, (reason, after)
        assert sum(after.values()) == sum(before.values()) + 1, (reason, after)
        assert seen[-1] == (reason, frame)
        assert dec.pending == 1
    assert set(dec.rejections) <= set(REJECTION_REASONS)
    assert_state_kept(enc, dec, half)


def test_bad_frame_inside_a_datagram_does_not_hide_its_neighbours(pair):
    enc, dec, _ = pair
    a = enc.encode(StepTick(1))[0]
    b = bytearray(enc.encode(StepTick(2))[0])
    b[10] ^= 1
    c = enc.encode(StepTick(3))[0]
    assert dec.feed(a + bytes(b) + c) == [StepTick(1), StepTick(3)]
    assert dec.rejections == {"bad_crc": 1}
    assert dec.feed(b"junk" + a) == [StepTick(1)]
    assert dec.rejections["bad_magic"] == 1


def test_more_waypoints_than_map_cells(pair):
    enc, dec, _ = pair
    small = Decoder(flysend, cell_codec=CC17, map_size=(4, 4))
    req = PathRequest(1, 2, 0.5, (3, 3), tuple((i % 4, 0) for i in range(17)))
    assert small.feed(enc.encode(req)[0]) == []
    assert small.rejections == {"too_many_waypoints": 1}
    ok = PathRequest(1, 2, 0.5, (3, 3), tuple((i % 4, 0) for i in range(16)))
    assert small.feed(enc.encode(ok)[0]) == [ok]


def test_too_many_waypoints_across_parts_and_max_waypoints(pair):
    enc, _, _ = pair
    dec = Decoder(flysend, cell_codec=CC17, map_size=(10, 10))  # 100 cells
    req = PathRequest(1, 2, 0.5, (3, 3), tuple((i % 10, i // 10 % 10) for i in range(120)))
    f0, f1, f2 = enc.encode(req)
    assert dec.feed(f0) == [] and dec.feed(f1) == [] and dec.feed(f2) == []
    assert dec.rejections == {"too_many_waypoints": 1}  # 58 + 58 > 100; f2 (4) still fits
    assert dec.expire(3) == 1 and dec.rejections["incomplete"] == 1 and dec.pending == 0
    capped = Decoder(flysend, cell_codec=CC17, max_waypoints=5)
    assert capped.waypoint_limit == 5
    assert capped.feed(enc.encode(PathRequest(1, 2, 0.5, (3, 3), ((1, 1),) * 6))[0]) == []
    assert capped.rejections == {"too_many_waypoints": 1}


def test_a_part_set_that_never_completes_expires(pair):
    enc, dec, seen = pair
    half = start_partial(enc, dec)
    # another stream's newer step does not expire it
    other = Codec(flysend, 6, 1, cell_codec=CC17).encode(MapCells(1, 60, 17, ((0, 1, 1),), seq=3))[0]
    assert len(dec.feed(other)) == 1 and dec.pending == 1
    # a newer step of the same stream (same sender, same seeker) does
    newer = enc.encode(MapCells(1, 51, 17, ((0, 1, 1),), seq=4))[0]
    assert len(dec.feed(newer)) == 1
    assert dec.pending == 0 and dec.rejections == {"incomplete": 1}
    assert seen[-1] == ("incomplete", b"")
    # the late second half now starts a new set of its own, which expire() drops
    assert dec.feed(half[1]) == [] and dec.pending == 1
    assert dec.expire(50) == 0 and dec.expire(51) == 1
    assert dec.rejections == {"incomplete": 2}


def test_parts_out_of_order_reassemble():
    enc = Codec(flysend, 5, 1, cell_codec=CC17)
    dec = Decoder(flysend, cell_codec=CC17, map_size=(32, 32))
    req = PathRequest(1, 2, 0.5, (3, 3), tuple((i % 32, i // 32) for i in range(150)))
    frames = enc.encode(req)
    assert len(frames) == 3
    assert dec.feed(frames[2]) == [] and dec.feed(frames[0]) == []
    assert dec.feed(frames[1]) == [req]


def test_pending_sets_are_bounded():
    enc = Codec(flysend, 5, 1, cell_codec=CC17)
    dec = Decoder(flysend, cell_codec=CC17)
    from protocol import codec as codec_mod

    for seq in range(codec_mod.MAX_PENDING):
        f = enc.encode_mavlink(flysend.MAVLink_flysend_map_cells_message(1, 1, seq, 17, 0, 0, 2, [0] * 244))
        assert dec.feed(f) == []
    f = enc.encode_mavlink(flysend.MAVLink_flysend_map_cells_message(1, 1, 60000, 17, 0, 0, 2, [0] * 244))
    assert dec.feed(f) == [] and dec.rejections == {"pending_overflow": 1}
    assert dec.pending == codec_mod.MAX_PENDING


# -- signing ------------------------------------------------------------------------------

def signed_pair(now):
    sc = SigningConfig(KEY, 2, lambda: now[0])
    enc = Codec(flysend, 3, 1, cell_codec=CC17, signing=sc)
    dec = Decoder(flysend, cell_codec=CC17, signing=sc)
    return enc, dec


def test_signed_frames_carry_the_passed_in_timestamp_and_increase():
    now = [timestamp_from_seconds(12.5)]
    enc, dec = signed_pair(now)
    f1, f2 = enc.encode(StepTick(1))[0], enc.encode(StepTick(2))[0]
    ts = [int.from_bytes(f[-12:-6], "little") for f in (f1, f2)]
    assert ts == [1_250_000, 1_250_001]
    assert f1[-13] == 2
    now[0] = 5  # clock going backwards never makes timestamps go backwards
    f3 = enc.encode(StepTick(3))[0]
    assert int.from_bytes(f3[-12:-6], "little") == 1_250_002
    assert feed_all(dec, [f1, f2, f3]) == [StepTick(1), StepTick(2), StepTick(3)]


def test_unsigned_wrong_key_tampered_and_replayed_frames_are_rejected():
    now = [1_000_000]
    enc, dec = signed_pair(now)
    good = enc.encode(StepTick(1))[0]
    unsigned = Codec(flysend, 3, 1, cell_codec=CC17).encode(StepTick(2))[0]
    other_key = Codec(flysend, 3, 1, cell_codec=CC17,
                      signing=SigningConfig(bytes(32), 2, lambda: now[0] + 10)).encode(StepTick(3))[0]
    tampered = bytearray(enc.encode(StepTick(4))[0])
    tampered[-1] ^= 0x80
    assert dec.feed(good) == [StepTick(1)]
    assert dec.feed(good) == []  # replay
    assert dec.feed(unsigned) == [] and dec.feed(other_key) == [] and dec.feed(bytes(tampered)) == []
    assert dec.rejections == {"replay": 1, "unsigned": 1, "bad_signature": 2}
    assert dec.feed(enc.encode(StepTick(5))[0]) == [StepTick(5)]


def test_verified_standard_messages_are_marked_signed():
    now = [10]
    enc, dec = signed_pair(now)
    (m,) = dec.feed(enc.encode_mavlink(flysend.MAVLink_heartbeat_message(2, 0, 0, 0, 4, 3)))
    assert m.get_signed() and m.get_link_id() == 2


def test_a_forged_high_timestamp_does_not_lock_out_the_real_sender():
    """pymavlink records a stream's timestamp before checking the signature; we do not."""
    now = [1_000_000]
    enc, dec = signed_pair(now)
    forged = Codec(flysend, 3, 1, cell_codec=CC17,
                   signing=SigningConfig(bytes(32), 2, lambda: 2**47)).encode(StepTick(9))[0]
    assert dec.feed(forged) == [] and dec.rejections == {"bad_signature": 1}
    assert dec.feed(enc.encode(StepTick(1))[0]) == [StepTick(1)]


def test_a_new_stream_more_than_a_minute_old_is_a_replay():
    now = [100_000_000]
    enc, dec = signed_pair(now)
    old = Codec(flysend, 4, 1, cell_codec=CC17,
                signing=SigningConfig(KEY, 2, lambda: now[0] - 6_000_001)).encode(StepTick(1))[0]
    assert dec.feed(old) == [] and dec.rejections == {"replay": 1}
    recent = Codec(flysend, 4, 1, cell_codec=CC17,
                   signing=SigningConfig(KEY, 2, lambda: now[0] - 6_000_000)).encode(StepTick(1))[0]
    assert dec.feed(recent) == [StepTick(1)]


def test_a_signed_frame_far_in_the_future_cannot_lock_out_the_stream():
    """A validly signed frame 50 years ahead would become the stream's last timestamp and make every
    honest frame after it a replay: frames more than MAX_FUTURE (60 s) ahead are refused."""
    from protocol.signing import MAX_FUTURE

    now = [timestamp_from_seconds(10 * 365 * 86400)]
    enc, dec = signed_pair(now)
    ahead = Codec(flysend, 3, 1, cell_codec=CC17,
                  signing=SigningConfig(KEY, 2, lambda: now[0] + timestamp_from_seconds(50 * 365.25 * 86400)))
    assert dec.feed(ahead.encode(StepTick(9))[0]) == [] and dec.rejections == {"future_timestamp": 1}
    assert dec.feed(enc.encode(StepTick(1))[0]) == [StepTick(1)]  # the honest stream goes on
    edge = Codec(flysend, 5, 1, cell_codec=CC17, signing=SigningConfig(KEY, 2, lambda: now[0] + MAX_FUTURE))
    assert dec.feed(edge.encode(StepTick(2))[0]) == [StepTick(2)]  # exactly 60 s ahead is still accepted


def test_semantically_rejected_signed_frame_does_not_advance_the_stream():
    now = [1_000_000]
    sc = SigningConfig(KEY, 0, lambda: now[0])
    enc = Codec(flysend, 3, 1, cell_codec=CC17, signing=sc)
    dec = Decoder(flysend, cell_codec=CC17, map_size=(8, 8), signing=sc)
    bad = enc.encode(MapCells(1, 1, 17, ((0, 9, 9),)))[0]
    good = enc.encode(MapCells(1, 1, 17, ((0, 1, 1),)))[0]
    assert dec.feed(bad) == [] and dec.rejections == {"cell_out_of_map": 1}
    assert len(dec.feed(good)) == 1


def test_load_signing_key(tmp_path):
    hexkey = KEY.hex()
    assert load_signing_key({}) is None
    assert load_signing_key({ENV_VAR: hexkey}) == KEY
    assert load_signing_key({ENV_VAR: hexkey.upper() + "\n"}) == KEY
    for bad in ("", "abc", hexkey + "00", "zz" * 32):
        with pytest.raises(UserError, match=ENV_VAR):
            load_signing_key({ENV_VAR: bad})
    f = tmp_path / "key.hex"
    f.write_text(hexkey + "\n")
    assert load_signing_key({ENV_VAR: "bad"}, key_file=f) == KEY  # the file wins
    f.write_text("not a key")
    with pytest.raises(UserError, match="key.hex"):
        load_signing_key({}, key_file=f)
    with pytest.raises(UserError, match="missing.hex"):
        load_signing_key({}, key_file=tmp_path / "missing.hex")


def test_signing_config_validates():
    with pytest.raises(ValueError, match="32 bytes"):
        SigningConfig(b"short", 0, lambda: 0)
    with pytest.raises(ValueError, match="link_id"):
        SigningConfig(KEY, 256, lambda: 0)
    with pytest.raises(ValueError, match="timestamp_fn"):
        SigningConfig(KEY, 0, 5)
