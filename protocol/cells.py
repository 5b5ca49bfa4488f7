"""The b0-bit cell codec: map cells ``(o, x, y)`` packed at exactly b0 bits each.

The paper (Section III-C) charges every transmitted cell's information
``(o_p, x, y)`` ``b0`` bits, so at most ``B / b0`` cells fit one period. This
module makes that accounting literal on the wire: a cell is the big-endian
bit string ``o | x | y | zero padding`` of exactly ``b0`` bits and cells follow
each other in one MSB-first bit stream, the last byte padded with zero bits.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .messages import CellValue

MAX_VALUE_BITS = 64
"""``occ_bits + 2 * coord_bits`` must fit one uint64 (padding may go beyond)."""


def cell_bits(width: int, height: int, phi_max: int = 100) -> tuple[int, int, int]:
    """Bits to send one cell of a ``width`` x ``height`` map: ``(occ, coord, b0)``.

    ``occ = ceil(log2(phi_max + 1))`` (7 for occupancy 0..100),
    ``coord = ceil(log2(max(width, height)))`` (5 on 32 x 32) and
    ``b0 = occ + 2 * coord`` (17 on 32 x 32), the ``b0`` of the paper's
    bandwidth accounting (``B / b0`` cells per period).
    """
    for name, value, low in (("width", width, 1), ("height", height, 1), ("phi_max", phi_max, 0)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise ValueError(f"cell_bits: {name}={value!r} must be an integer >= {low}")
    occ = int(phi_max).bit_length()  # == ceil(log2(phi_max + 1))
    coord = (int(max(width, height)) - 1).bit_length()  # == ceil(log2(max(W, H)))
    return occ, coord, occ + 2 * coord


class CellCodec:
    """Packs cells ``(o, x, y)`` into a bit stream at exactly ``b0`` bits each.

    ``b0`` defaults to ``occ_bits + 2 * coord_bits``; a larger ``b0`` pads each
    cell with zero bits after ``y``. Bit-exact: ``len(pack(c)) ==
    ceil(len(c) * b0 / 8)`` and ``unpack(pack(c), len(c)) == c``.
    """

    __slots__ = ("occ_bits", "coord_bits", "b0", "_value_bits", "_weights", "_shifts")

    def __init__(self, occ_bits: int, coord_bits: int, b0: int | None = None) -> None:
        for name, value in (("occ_bits", occ_bits), ("coord_bits", coord_bits)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
                raise ValueError(f"CellCodec: {name}={value!r} must be an integer >= 0")
        value_bits = int(occ_bits) + 2 * int(coord_bits)
        if value_bits > MAX_VALUE_BITS:
            raise ValueError(f"CellCodec: occ_bits + 2*coord_bits = {value_bits} exceeds {MAX_VALUE_BITS}")
        if b0 is None:
            b0 = value_bits
        if isinstance(b0, bool) or not isinstance(b0, (int, np.integer)) or b0 < value_bits or b0 < 1:
            raise ValueError(
                f"CellCodec: b0={b0!r} must be an integer >= max(1, occ_bits + 2*coord_bits) = {max(1, value_bits)}"
            )
        self.occ_bits = int(occ_bits)
        self.coord_bits = int(coord_bits)
        self.b0 = int(b0)
        self._value_bits = value_bits
        # Bit j of a cell's value (MSB first) carries weight 2**(value_bits-1-j).
        self._shifts = np.arange(value_bits - 1, -1, -1, dtype=np.uint64)
        self._weights = np.left_shift(np.uint64(1), self._shifts)

    @classmethod
    def for_map(cls, width: int, height: int, phi_max: int = 100, b0: int | None = None) -> "CellCodec":
        """The codec for a ``width`` x ``height`` map (see :func:`cell_bits`)."""
        occ, coord, _ = cell_bits(width, height, phi_max)
        return cls(occ, coord, b0)

    def __repr__(self) -> str:
        return f"CellCodec(occ_bits={self.occ_bits}, coord_bits={self.coord_bits}, b0={self.b0})"

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, CellCodec):
            return NotImplemented
        return (self.occ_bits, self.coord_bits, self.b0) == (other.occ_bits, other.coord_bits, other.b0)

    def __hash__(self) -> int:
        return hash((self.occ_bits, self.coord_bits, self.b0))

    def packed_len(self, count: int) -> int:
        """Bytes that ``count`` cells occupy: ``ceil(count * b0 / 8)``."""
        return (count * self.b0 + 7) // 8

    def cells_in(self, nbytes: int) -> int:
        """How many whole cells ``nbytes`` bytes hold: ``floor(8 * nbytes / b0)``."""
        return (8 * nbytes) // self.b0

    def pack(self, cells: Sequence[CellValue]) -> bytes:
        """Cells ``(o, x, y)`` as an MSB-first bit stream of ``b0`` bits each."""
        n = len(cells)
        if n == 0:
            return b""
        arr = self._as_array(cells)
        occ_max, coord_max = 1 << self.occ_bits, 1 << self.coord_bits
        for col, field, limit, bits in ((0, "occupancy o", occ_max, self.occ_bits),
                                        (1, "x", coord_max, self.coord_bits),
                                        (2, "y", coord_max, self.coord_bits)):
            column = arr[:, col]
            bad = np.flatnonzero((column < 0) | (column >= limit))
            if bad.size:
                i = int(bad[0])
                value = int(column[i])
                why = "is negative" if value < 0 else f"does not fit in {bits} bits"
                raise ValueError(f"cell {i}: {field}={value} {why}")
        u = arr.astype(np.uint64)
        c = np.uint64(self.coord_bits)
        values = (u[:, 0] << (c + c)) | (u[:, 1] << c) | u[:, 2]
        bits = ((values[:, None] >> self._shifts[None, :]) & np.uint64(1)).astype(np.uint8)
        pad = self.b0 - self._value_bits
        if pad:
            bits = np.concatenate([bits, np.zeros((n, pad), dtype=np.uint8)], axis=1)
        return np.packbits(bits.reshape(-1)).tobytes()

    def unpack(self, data: bytes | bytearray | memoryview, count: int) -> list[CellValue]:
        """The first ``count`` cells of ``data`` (bytes after them are ignored)."""
        if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 0:
            raise ValueError(f"unpack: count={count!r} must be an integer >= 0")
        need = self.packed_len(int(count))
        if len(data) < need:
            raise ValueError(f"unpack: data has {len(data)} bytes, {count} cells of {self.b0} bits need {need}")
        if count == 0:
            return []
        raw = np.frombuffer(bytes(data[:need]), dtype=np.uint8)
        bits = np.unpackbits(raw, count=count * self.b0).reshape(count, self.b0)[:, : self._value_bits]
        values = bits.astype(np.uint64) @ self._weights if self._value_bits else np.zeros(count, np.uint64)
        c = np.uint64(self.coord_bits)
        mask = (np.uint64(1) << c) - np.uint64(1)
        y = values & mask
        x = (values >> c) & mask
        o = values >> (c + c)
        return list(zip(o.tolist(), x.tolist(), y.tolist()))

    @staticmethod
    def _as_array(cells: Sequence[CellValue]) -> np.ndarray:
        try:
            arr = np.asarray(cells)
        except (ValueError, OverflowError) as exc:
            raise ValueError(f"cells must be (o, x, y) integer triples: {exc}") from None
        if arr.ndim != 2 or arr.shape[1] != 3:
            raise ValueError(f"cells must be (o, x, y) integer triples, got an array of shape {arr.shape}")
        if arr.dtype.kind == "O":
            # Python ints beyond int64: find the first offender for a useful message.
            for i, cell in enumerate(cells):
                for field, v in zip(("occupancy o", "x", "y"), cell):
                    if not isinstance(v, (int, np.integer)) or isinstance(v, bool):
                        raise ValueError(f"cell {i}: {field}={v!r} is not an integer")
                    if v < 0:
                        raise ValueError(f"cell {i}: {field}={v} is negative")
                    if v >= 1 << 63:
                        raise ValueError(f"cell {i}: {field}={v} does not fit")
        if arr.dtype.kind not in "iu":
            raise ValueError(f"cells must be (o, x, y) integer triples, got dtype {arr.dtype}")
        if arr.dtype.kind == "u" and arr.size and int(arr.max()) > np.iinfo(np.int64).max:
            i = int(np.argmax(arr.max(axis=1)))
            raise ValueError(f"cell {i}: value {int(arr[i].max())} does not fit")
        return arr.astype(np.int64)
