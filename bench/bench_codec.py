"""Throughput of the cell codec and the frame codec (prints a table).

    .venv/bin/python bench/bench_codec.py [--seconds 0.5]
"""
from __future__ import annotations

import argparse
import random
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from protocol.cells import CellCodec  # noqa: E402
from protocol.codec import Codec, Decoder  # noqa: E402
from protocol.dialect import flysend  # noqa: E402
from protocol.messages import MapCells, PathRequest, SensorPatch, StepTick  # noqa: E402
from protocol.signing import SigningConfig  # noqa: E402


def rate(fn, seconds: float) -> float:
    """Calls per second of ``fn`` over about ``seconds`` of wall time."""
    n, start = 0, time.perf_counter()
    while True:
        fn()
        n += 1
        elapsed = time.perf_counter() - start
        if elapsed >= seconds:
            return n / elapsed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=0.5, help="time per row")
    args = parser.parse_args(argv)
    rng = random.Random(1)
    rows = []

    for occ, coord, b0 in ((7, 5, 17), (7, 6, 19), (7, 9, 25)):
        cc = CellCodec(occ, coord, b0)
        for n in (10, 225, 10_000):
            cells = [(rng.randrange(101), rng.randrange(2**coord), rng.randrange(2**coord)) for _ in range(n)]
            data = cc.pack(cells)
            rows.append((f"CellCodec.pack   b0={b0:<2} n={n}", rate(lambda: cc.pack(cells), args.seconds) * n, "cells/s"))
            rows.append((f"CellCodec.unpack b0={b0:<2} n={n}", rate(lambda: cc.unpack(data, n), args.seconds) * n, "cells/s"))

    cc = CellCodec(7, 5)
    values = {
        "StepTick": StepTick(5),
        "MapCells 27 cells (B=27*17 bits)": MapCells(1, 5, 17, tuple((rng.randrange(101), rng.randrange(32), rng.randrange(32)) for _ in range(27)), 1),
        "MapCells 225 cells (2 frames)": MapCells(1, 5, 17, tuple((rng.randrange(101), rng.randrange(32), rng.randrange(32)) for _ in range(225)), 1),
        "PathRequest 13 way-points": PathRequest(1, 5, 0.5, (31, 31), tuple((i, i) for i in range(13))),
        "SensorPatch 15x15": SensorPatch(0, 5, 0, 0, 15, 15, tuple(rng.randrange(101) for _ in range(225))),
    }
    for signed in (False, True):
        sc = SigningConfig(bytes(32), 0, lambda: 1) if signed else None
        tag = " signed" if signed else ""
        for name, value in values.items():
            enc = Codec(flysend, 1, 1, cell_codec=cc, signing=sc)
            frames = enc.encode(value)
            nf = len(frames)
            rows.append((f"encode {name}{tag}", rate(lambda: enc.encode(value), args.seconds) * nf, "frames/s"))
            # replay protection would reject the repeated frames: decode the
            # signed frames with a keyless decoder (signature not verified)
            dec = Decoder(flysend, cell_codec=cc, map_size=(32, 32))
            rows.append((f"decode {name}{tag}", rate(lambda: [dec.feed(f) for f in frames], args.seconds) * nf, "frames/s"))

    width = max(len(r[0]) for r in rows)
    print(f"{'benchmark':<{width}}  {'rate':>12}  unit")
    print("-" * (width + 22))
    for name, r, unit in rows:
        print(f"{name:<{width}}  {r:>12,.0f}  {unit}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
