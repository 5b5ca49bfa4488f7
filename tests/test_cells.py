"""The b0-bit cell codec: bit-exact against a string-of-bits oracle."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.cells import CellCodec, cell_bits


def oracle_pack(cells, occ, coord, b0) -> bytes:
    """The paper's b0 bits per cell, spelled out as a string of '0'/'1'."""
    bits = "".join(
        format(o, f"0{occ}b")[-occ:] * (occ > 0)
        + (format(x, f"0{coord}b") if coord else "")
        + (format(y, f"0{coord}b") if coord else "")
        + "0" * (b0 - occ - 2 * coord)
        for o, x, y in cells
    )
    bits += "0" * (-len(bits) % 8)
    return bytes(int(bits[i : i + 8], 2) for i in range(0, len(bits), 8))


@st.composite
def codec_and_cells(draw):
    occ = draw(st.integers(0, 10))
    coord = draw(st.integers(0, 16))
    b0 = max(1, occ + 2 * coord) + draw(st.integers(0, 9))
    cells = draw(
        st.lists(
            st.tuples(st.integers(0, 2**occ - 1), st.integers(0, 2**coord - 1), st.integers(0, 2**coord - 1)),
            max_size=300,
        )
    )
    return CellCodec(occ, coord, b0), cells


@pytest.mark.parametrize(
    "w, h, phi, expected",
    [
        (32, 32, 100, (7, 5, 17)),
        (64, 64, 100, (7, 6, 19)),
        (33, 10, 100, (7, 6, 19)),
        (1, 1, 100, (7, 0, 7)),
        (2, 1, 1, (1, 1, 3)),
        (400, 200, 255, (8, 9, 26)),
        (1024, 1024, 127, (7, 10, 27)),
    ],
)
def test_cell_bits_hand_checked(w, h, phi, expected):
    assert cell_bits(w, h, phi) == expected


@given(st.integers(1, 5000), st.integers(1, 5000), st.integers(0, 1000))
def test_cell_bits_is_ceil_log2(w, h, phi):
    occ, coord, b0 = cell_bits(w, h, phi)
    assert 2**occ >= phi + 1 and (occ == 0 or 2 ** (occ - 1) < phi + 1)
    assert 2**coord >= max(w, h) and (coord == 0 or 2 ** (coord - 1) < max(w, h))
    assert b0 == occ + 2 * coord
    if phi + 1 > 1:
        assert occ == math.ceil(math.log2(phi + 1))


@pytest.mark.parametrize("args", [(0, 5), (32, 0), (32, 32, -1), (2.5, 3), (True, 3)])
def test_cell_bits_refuses_bad_sizes(args):
    with pytest.raises(ValueError, match="cell_bits"):
        cell_bits(*args)


def test_hand_checked_pack():
    c = CellCodec(7, 5)
    cells = [(100, 31, 0), (0, 0, 0), (55, 17, 3)]
    # 1100100 11111 00000 | 17 zeros | 0110111 10001 00011 | 6 pad bits
    assert c.pack(cells) == bytes.fromhex("c9f000001bc460")
    assert c.unpack(bytes.fromhex("c9f000001bc460"), 3) == cells
    # b0 = 19 pads each cell with two zero bits after y
    assert CellCodec(7, 5, 19).pack([(1, 1, 1)]) == bytes([0b00000010, 0b00010000, 0b10000000])


@settings(max_examples=200, deadline=None)
@given(codec_and_cells())
def test_pack_matches_the_oracle_and_roundtrips(args):
    codec, cells = args
    data = codec.pack(cells)
    assert data == oracle_pack(cells, codec.occ_bits, codec.coord_bits, codec.b0)
    assert len(data) == math.ceil(len(cells) * codec.b0 / 8) == codec.packed_len(len(cells))
    assert codec.unpack(data, len(cells)) == [tuple(c) for c in cells]
    # trailing bytes beyond the cells are ignored
    assert codec.unpack(data + b"\xff\xff", len(cells)) == [tuple(c) for c in cells]


@settings(max_examples=100, deadline=None)
@given(codec_and_cells(), st.data())
def test_prefix_unpacks_to_prefix(args, data):
    codec, cells = args
    k = data.draw(st.integers(0, len(cells)))
    assert codec.unpack(codec.pack(cells), k) == [tuple(c) for c in cells[:k]]


def test_numpy_input_is_accepted():
    c = CellCodec(7, 5)
    arr = np.array([[1, 2, 3], [100, 31, 31]], dtype=np.int32)
    assert c.unpack(c.pack(arr), 2) == [(1, 2, 3), (100, 31, 31)]


def test_cells_in_and_packed_len():
    c = CellCodec(7, 5)
    assert c.cells_in(244) == 114 and c.packed_len(114) <= 244 < c.packed_len(115)
    assert CellCodec.for_map(64, 64) == CellCodec(7, 6, 19)
    assert CellCodec.for_map(32, 32, b0=20).b0 == 20


@pytest.mark.parametrize(
    "cells, match",
    [
        ([(128, 0, 0)], "cell 0: occupancy o=128 does not fit in 7 bits"),
        ([(0, 0, 0), (0, 32, 0)], "cell 1: x=32 does not fit in 5 bits"),
        ([(0, 0, -1)], "cell 0: y=-1 is negative"),
        ([(-5, 0, 0)], "cell 0: occupancy o=-5 is negative"),
        ([(0, 2**80, 0)], "cell 0: x=.* does not fit"),
        ([(0.5, 1, 1)], "integer"),
        ([(1, 2)], "triples"),
    ],
)
def test_pack_refuses_values_that_do_not_fit(cells, match):
    with pytest.raises(ValueError, match=match) as exc:
        CellCodec(7, 5).pack(cells)
    assert "\n" not in str(exc.value)


def test_unpack_refuses_short_data_and_bad_counts():
    c = CellCodec(7, 5)
    with pytest.raises(ValueError, match="data has 6 bytes, 3 cells of 17 bits need 7"):
        c.unpack(b"\0" * 6, 3)
    with pytest.raises(ValueError, match="count"):
        c.unpack(b"", -1)
    assert c.pack([]) == b"" and c.unpack(b"", 0) == []


@pytest.mark.parametrize("args", [(7, 5, 16), (-1, 5), (40, 20), (7, 5, 0), (0, 0, 0)])
def test_codec_refuses_bad_widths(args):
    with pytest.raises(ValueError, match="CellCodec"):
        CellCodec(*args)
