"""Fuzzing the Decoder: nothing escapes ``feed``, every byte is accounted for.

Invariant checked on every input: each byte fed is either part of an accepted
frame (``accepted_bytes``) or of a rejected one (reported to ``on_reject``),
every rejection reason is a documented one, and the decoder still decodes a
good frame afterwards.
"""
from __future__ import annotations

import json
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol.cells import CellCodec
from protocol.codec import REJECTION_REASONS, Codec, Decoder
from protocol.dialect import flysend
from protocol.messages import CellsAck, MapCells, PathRequest, SensorPatch, StepDone, StepTick
from protocol.signing import SigningConfig

HERE = Path(__file__).resolve().parent
GOLDEN = json.loads((HERE / "golden" / "vectors.json").read_text(encoding="utf-8"))
CORPUS = json.loads((HERE / "fuzz_corpus" / "corpus.json").read_text(encoding="utf-8"))
KEY = bytes(range(32))
CC = CellCodec(7, 5)
FRAMES = [bytes.fromhex(h) for v in GOLDEN if v["cell_codec"] == [7, 5, 17] for h in v["frames"]]
VALUE_TYPES = (PathRequest, MapCells, SensorPatch, StepTick, StepDone, CellsAck, flysend.MAVLink_message)


class Harness:
    def __init__(self, signed: bool) -> None:
        self.sc = SigningConfig(KEY, 0, lambda: 0) if signed else None
        self.rejected_bytes = 0
        self.reasons: list[str] = []
        self.dec = Decoder(flysend, cell_codec=CC, map_size=(32, 32), signing=self.sc, on_reject=self._on_reject)

    def _on_reject(self, reason: str, frame: bytes) -> None:
        self.reasons.append(reason)
        if reason != "incomplete":  # expiry of a set, not bytes of this input
            self.rejected_bytes += len(frame)

    def feed_checked(self, data: bytes) -> list:
        before_ok, before_bad = self.dec.accepted_bytes, self.rejected_bytes
        out = self.dec.feed(data)
        assert (self.dec.accepted_bytes - before_ok) + (self.rejected_bytes - before_bad) == len(data)
        assert set(self.dec.rejections) <= set(REJECTION_REASONS)
        assert sum(self.dec.rejections.values()) == len(self.reasons)
        assert all(isinstance(v, VALUE_TYPES) for v in out)
        return out

    def still_works(self) -> None:
        # a sender the fuzz input cannot have spoken for (sysid 77)
        enc = Codec(flysend, 77, 9, cell_codec=CC, signing=self.sc)
        assert self.dec.feed(enc.encode(StepTick(12345))[0]) == [StepTick(12345)]
        self.dec.expire(2**32)
        assert self.dec.pending == 0


def mutate(draw, frame: bytes, at_least: int = 0) -> bytes:
    """Up to four bit flips, byte sets, truncations, insertions and deletions (at least ``at_least``)."""
    f = bytearray(frame)
    for _ in range(draw(st.integers(at_least, 4))):
        op = draw(st.sampled_from(["flip", "set", "truncate", "insert", "delete"]))
        if not f:
            break
        pos = draw(st.integers(0, len(f) - 1))
        if op == "flip":
            f[pos] ^= 1 << draw(st.integers(0, 7))
        elif op == "set":
            f[pos] = draw(st.integers(0, 255))
        elif op == "truncate":
            del f[pos:]
        elif op == "insert":
            f[pos:pos] = draw(st.binary(min_size=1, max_size=8))
        else:
            del f[pos]
    return bytes(f)


@st.composite
def fuzz_inputs(draw):
    kind = draw(st.sampled_from(["random", "mutated", "splice", "datagram"]))
    if kind == "random":
        return draw(st.binary(max_size=400))
    if kind == "mutated":
        return mutate(draw, draw(st.sampled_from(FRAMES)))
    if kind == "splice":
        a, b = draw(st.sampled_from(FRAMES)), draw(st.sampled_from(FRAMES))
        return a[: draw(st.integers(0, len(a)))] + b[draw(st.integers(0, len(b))) :]
    parts = draw(st.lists(st.sampled_from(FRAMES), min_size=1, max_size=5))
    return b"".join(mutate(draw, p) if draw(st.booleans()) else p for p in parts)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(fuzz_inputs(), min_size=1, max_size=4), st.booleans())
def test_no_exception_escapes_feed_and_every_byte_is_accounted(inputs, signed):
    h = Harness(signed)
    for data in inputs:
        h.feed_checked(data)
    h.still_works()


@settings(max_examples=100, deadline=None)
@given(st.binary(min_size=0, max_size=300))
def test_random_bytes_after_a_frame_marker(tail):
    h = Harness(False)
    h.feed_checked(b"\xfd" + tail)
    h.still_works()


def test_every_golden_frame_truncated_at_every_length_is_dropped():
    h = Harness(False)
    for f in FRAMES:
        for n in range(1, len(f)):
            assert h.feed_checked(f[:n]) == []
    assert set(h.dec.rejections) <= {"truncated", "incomplete"}
    h.still_works()


def test_every_single_bit_flip_of_a_frame_is_caught():
    """CRC-16 catches all single-bit errors; flips in the signature need a key."""
    frame = FRAMES[3]
    h = Harness(False)
    for i in range(len(frame) * 8):
        f = bytearray(frame)
        f[i // 8] ^= 1 << (i % 8)
        assert h.feed_checked(bytes(f)) == [], i
    h.still_works()


@pytest.mark.parametrize("entry", CORPUS, ids=[e["name"] for e in CORPUS])
def test_corpus_replays_with_the_recorded_outcome(entry):
    h = Harness(entry["signed"])
    out = h.feed_checked(bytes.fromhex(entry["hex"]))
    assert len(out) == entry["values"]
    assert dict(h.dec.rejections) == entry["rejections"]
    h.still_works()
