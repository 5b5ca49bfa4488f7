"""The budget gate: at most B bits of map cells per period, refused whole, counted exactly."""
from __future__ import annotations

import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import keys
from protocol.budget import BudgetExceeded, BudgetGate
from protocol.bus import MemoryBus
from protocol.cells import CellCodec
from protocol.codec import Codec, Decoder, map_cells_header
from protocol.dialect import flysend
from protocol.errors import ConfigError
from protocol.messages import MapCells, PathRequest

RUN = "budget"
_STUB = struct.Struct("<2sBIHBB")  # magic, seeker, step, seq, b0, count


def stub_frame(seeker: int, step: int, count: int, b0: int, seq: int = 0, pad: int = 0) -> bytes:
    return _STUB.pack(b"MC", seeker, step, seq, b0, count) + bytes(pad)


def stub_header(frame: bytes):
    if frame[:2] != b"MC":
        return None
    _, seeker, step, seq, b0, count = _STUB.unpack_from(frame)
    return seeker, step, seq, b0, count


def gate_on_memory(budget, b0, period_steps=1, header_fn=stub_header):
    bus = MemoryBus()
    wire = bus.subscribe(keys.all_keys(RUN))
    return BudgetGate(bus, budget, b0, period_steps, header_fn=header_fn), wire


send = st.tuples(st.integers(0, 3), st.integers(0, 12), st.integers(0, 30), st.integers(0, 40))


@settings(max_examples=300, deadline=None)
@given(
    budget=st.one_of(st.none(), st.integers(0, 300)),
    b0=st.integers(1, 24),
    period_steps=st.integers(1, 4),
    sends=st.lists(send, max_size=40),
)
def test_accepted_bits_never_exceed_budget_and_refusals_were_necessary(budget, b0, period_steps, sends):
    gate, wire = gate_on_memory(budget, b0, period_steps)
    used: dict[int, int] = {}
    refused = 0
    for i, (seeker, step, count, pad) in enumerate(sends):
        frame = stub_frame(seeker, step, count, b0, seq=i, pad=pad)
        period = step // period_steps
        try:
            gate.publish(keys.cells_key(RUN, seeker), frame)
        except BudgetExceeded as exc:
            refused += 1
            # Refused only if it really would have gone over, and says so.
            assert budget is not None and used.get(period, 0) + count * b0 > budget
            assert (exc.period, exc.used, exc.asked, exc.budget) == (period, used.get(period, 0), count * b0, budget)
        else:
            assert budget is None or used.get(period, 0) + count * b0 <= budget
            used[period] = used.get(period, 0) + count * b0

    sent = wire.drain()
    # What reached the wire, recounted from the frames themselves.
    per_period: dict[int, dict[int, int]] = {}
    for key, frame in sent:
        seeker, step, _seq, fb0, count = stub_header(frame)
        assert keys.parse_key(key) == ("cells", seeker)
        by = per_period.setdefault(step // period_steps, {})
        by[seeker] = by.get(seeker, 0) + count * fb0
    if budget is not None:
        assert all(sum(v.values()) <= budget for v in per_period.values())
    st_ = gate.stats()
    assert st_["refused"] == gate.refused == refused
    assert st_["frames"] == st_["map_frames"] == len(sent) == len(sends) - refused
    assert st_["wire_bytes"] == sum(len(f) for _, f in sent)
    assert st_["wire_bytes_by_key"] == _bytes_by_key(sent)
    assert st_["per_period"] == per_period
    assert st_["bits_sent"] == sum(sum(v.values()) for v in per_period.values()) == st_["cells_sent"] * b0
    assert st_["max_bits_per_period"] == max((sum(v.values()) for v in per_period.values()), default=0)
    # Refused frames were never sent, accepted ones untouched.
    accepted = [stub_frame(s, t, c, b0, seq=i, pad=p) for i, (s, t, c, p) in enumerate(sends)]
    assert all(f in accepted for _, f in sent)


def _bytes_by_key(sent):
    out: dict[str, int] = {}
    for key, frame in sent:
        out[key] = out.get(key, 0) + len(frame)
    return out


@settings(max_examples=150, deadline=None)
@given(
    budget=st.integers(0, 200),
    messages=st.lists(st.lists(st.integers(0, 20), min_size=1, max_size=4), max_size=12),
)
def test_publish_many_is_all_or_nothing(budget, messages):
    b0 = 5
    gate, wire = gate_on_memory(budget, b0)
    used = 0
    for counts in messages:
        frames = [stub_frame(1, 0, c, b0, pad=part) for part, c in enumerate(counts)]
        bits = sum(counts) * b0
        try:
            gate.publish_many(keys.cells_key(RUN, 1), frames)
        except BudgetExceeded:
            assert used + bits > budget
            assert wire.drain() == []
        else:
            assert used + bits <= budget
            used += bits
            assert [f for _, f in wire.drain()] == frames
    assert gate.stats()["bits_sent"] == used


def test_hand_checked_budget_of_three_cells():
    # B = 27 bits, b0 = 9: three cells per step over all seekers (the paper's B = 27 example).
    gate, wire = gate_on_memory(27, 9)
    gate.publish(keys.cells_key(RUN, 0), stub_frame(0, 0, 2, 9))
    assert gate.remaining(0) == 9
    gate.publish(keys.cells_key(RUN, 1), stub_frame(1, 0, 1, 9))
    assert gate.remaining(0) == 0
    with pytest.raises(BudgetExceeded) as info:
        gate.publish(keys.cells_key(RUN, 2), stub_frame(2, 0, 1, 9))
    msg = str(info.value)
    assert "period 0" in msg and "27 bits already" in msg and "9 bits asked" in msg and "budget 27" in msg
    gate.publish(keys.cells_key(RUN, 2), stub_frame(2, 1, 3, 9))  # next step, next period
    gate.publish(keys.cells_key(RUN, 2), stub_frame(2, 1, 0, 9))  # an empty frame costs nothing
    assert len(wire.drain()) == 4
    s = gate.stats()
    assert s["per_period"] == {0: {0: 18, 1: 9}, 1: {2: 27}}
    assert s["refused"] == 1 and s["cells_sent"] == 6 and s["bits_sent"] == 54
    assert s["max_bits_per_period"] == 27


def test_period_spans_t_steps():
    gate, _ = gate_on_memory(20, 10, period_steps=3)
    gate.publish(keys.cells_key(RUN, 0), stub_frame(0, 3, 1, 10))
    gate.publish(keys.cells_key(RUN, 0), stub_frame(0, 5, 1, 10))
    with pytest.raises(BudgetExceeded):
        gate.publish(keys.cells_key(RUN, 1), stub_frame(1, 4, 1, 10))
    gate.publish(keys.cells_key(RUN, 1), stub_frame(1, 6, 2, 10))
    assert gate.stats()["per_period"] == {1: {0: 20}, 2: {1: 20}}
    assert gate.period_of(5) == 1 and gate.used(3) == 20 and gate.remaining(8) == 0


def test_unbudgeted_sends_everything_and_counts_it():
    gate, wire = gate_on_memory(None, 17)
    for step in range(5):
        gate.publish(keys.cells_key(RUN, 0), stub_frame(0, step, 100, 17))
    assert len(wire.drain()) == 5 and gate.remaining(0) is None
    s = gate.stats()
    assert s["refused"] == 0 and s["bits_sent"] == 500 * 17 and s["max_bits_per_period"] == 1700


def test_other_frames_pass_through_and_count_only_as_wire_bytes():
    gate, wire = gate_on_memory(0, 9)
    gate.publish(keys.tick_key(RUN), b"tick-frame")
    gate.publish(keys.cells_key(RUN, 1), b"not a map-cells frame")  # header_fn says None
    gate.publish(keys.request_key(RUN, 1), stub_frame(1, 0, 50, 9))  # not a cells key
    with pytest.raises(BudgetExceeded):
        gate.publish(keys.cells_key(RUN, 1), stub_frame(1, 0, 1, 9))
    s = gate.stats()
    assert [k for k, _ in wire.drain()] == [keys.tick_key(RUN), keys.cells_key(RUN, 1), keys.request_key(RUN, 1)]
    assert s["frames"] == 3 and s["map_frames"] == 0 and s["bits_sent"] == 0
    assert s["wire_bytes"] == 10 + 21 + _STUB.size


def test_inconsistent_frames_are_bugs_not_budget_refusals():
    gate, wire = gate_on_memory(100, 9)
    with pytest.raises(ValueError, match="b0=8"):
        gate.publish(keys.cells_key(RUN, 1), stub_frame(1, 0, 1, 8))
    with pytest.raises(ValueError, match="seeker 2"):
        gate.publish(keys.cells_key(RUN, 1), stub_frame(2, 0, 1, 9))
    assert wire.drain() == [] and gate.refused == 0


@pytest.mark.parametrize("kw", [dict(budget_bits=-1), dict(b0=0), dict(period_steps=0), dict(budget_bits=1.5)])
def test_bad_parameters_are_config_errors(kw):
    args = dict(budget_bits=10, b0=9, period_steps=1) | kw
    with pytest.raises(ConfigError):
        BudgetGate(MemoryBus(), header_fn=stub_header, **args)


def test_gate_delegates_subscribe_wait_and_close():
    bus = MemoryBus()
    with BudgetGate(bus, 10, 5, header_fn=stub_header) as gate:
        sub = gate.subscribe(keys.all_requests(RUN))
        gate.wait_for_subscribers(keys.request_key(RUN, 0), timeout=0)
        bus.publish(keys.request_key(RUN, 0), b"r")
        assert sub.drain() == [(keys.request_key(RUN, 0), b"r")]
    assert sub.closed


# --- real MAVLink 2 frames from protocol.codec -------------------------------

CELLS = CellCodec(7, 5)  # b0 = 17 bits on a 32 x 32 map


def _cells(n: int, salt: int = 0) -> tuple:
    return tuple(((i * 7 + salt) % 101, (i + salt) % 32, (i // 32 + salt) % 32) for i in range(n))


def test_real_frames_counted_by_the_codec_header():
    codec = Codec(flysend, 1, 1, cell_codec=CELLS)
    gate, wire = gate_on_memory(30 * CELLS.b0, CELLS.b0, header_fn=map_cells_header)
    msg = MapCells(seeker=2, step=4, b0=CELLS.b0, cells=_cells(30), seq=7)
    frames = codec.encode(msg)
    gate.publish_many(keys.cells_key(RUN, 2), frames)
    with pytest.raises(BudgetExceeded):
        gate.publish_many(keys.cells_key(RUN, 0), codec.encode(MapCells(0, 4, CELLS.b0, _cells(1))))
    sent = wire.drain()
    s = gate.stats()
    assert s["per_period"] == {4: {2: 30 * 17}} and s["cells_sent"] == 30
    assert s["wire_bytes"] == sum(len(f) for f in frames) == sum(len(f) for _, f in sent)
    dec = Decoder(flysend, cell_codec=CELLS, map_size=(32, 32))
    assert [v for _, f in sent for v in dec.feed(f)] == [msg]


def test_real_multipart_message_is_refused_whole():
    codec = Codec(flysend, 1, 1, cell_codec=CELLS)
    msg = MapCells(seeker=1, step=0, b0=CELLS.b0, cells=_cells(300, salt=1))
    frames = codec.encode(msg)
    assert len(frames) >= 3  # really multi-part
    assert sum(map_cells_header(f)[4] for f in frames) == 300
    gate, wire = gate_on_memory(299 * CELLS.b0, CELLS.b0, header_fn=map_cells_header)
    with pytest.raises(BudgetExceeded) as info:
        gate.publish_many(keys.cells_key(RUN, 1), frames)
    assert info.value.asked == 300 * 17 and wire.drain() == []
    bus = MemoryBus()
    wire2 = bus.subscribe(keys.all_keys(RUN))
    gate2 = BudgetGate(bus, 300 * CELLS.b0, CELLS.b0)  # default header_fn: the codec's
    gate2.publish_many(keys.cells_key(RUN, 1), frames)
    dec = Decoder(flysend, cell_codec=CELLS, map_size=(32, 32))
    assert [v for _, f in wire2.drain() for v in dec.feed(f)] == [msg]
    # A path request on a request key is not map data, whatever its size.
    req = PathRequest(seeker=1, step=0, epsilon=0.5, goal=(3, 3), waypoints=((1, 1), (2, 2)))
    for f in codec.encode(req):
        gate2.publish(keys.request_key(RUN, 1), f)
    assert gate2.stats()["bits_sent"] == 300 * 17 and gate2.stats()["frames"] == len(frames) + 1
