"""What the wire log's decoded JSON channels cost: one in-process terrain32 MILP₁ run with
wire.mcap, with and without the decoded twins (best of N), and the decoder's frames per second.

    .venv/bin/python bench/bench_wirelog.py [--repeat 5]
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path
from unittest import mock

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import protocol.wirelog as wirelog  # noqa: E402
from protocol.mavlink_json import FrameDecoder  # noqa: E402
from services.runtime.config import load_config  # noqa: E402
from services.runtime.runs import run_one  # noqa: E402


def best_run(sc, decode: bool, repeat: int) -> float:
    init = wirelog.WireLogWriter.__init__

    def patched(self, *a, **k):
        init(self, *a, **{**k, "decode_mavlink": decode})

    times = []
    with mock.patch.object(wirelog.WireLogWriter, "__init__", patched):
        for _ in range(repeat):
            with tempfile.TemporaryDirectory() as d:
                t = time.perf_counter()
                run_one(sc, "milp1", 27, sc.team, None, Path(d))
                times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    sc = load_config(Path(__file__).resolve().parent.parent / "configs" / "terrain32.yaml")
    best_run(sc, True, 1)  # warm-up: parses the dialect XMLs once
    off, on = best_run(sc, False, args.repeat), best_run(sc, True, args.repeat)
    with tempfile.TemporaryDirectory() as d:
        run_one(sc, "milp1", 27, sc.team, None, Path(d))
        from protocol.wirelog_read import read_log

        frames = [r.data for r in read_log(Path(d) / "wire.mcap").records if r.encoding == "mavlink2"]
    dec = FrameDecoder()
    t = time.perf_counter()
    for f in frames * 5:
        dec.decode(f)
    rate = 5 * len(frames) / (time.perf_counter() - t)
    print(f"terrain32 MILP1 run with wire.mcap: {off:.3f} s without decoded twins, {on:.3f} s with "
          f"({len(frames)} frames); FrameDecoder {rate:,.0f} frames/s")


if __name__ == "__main__":
    main()
