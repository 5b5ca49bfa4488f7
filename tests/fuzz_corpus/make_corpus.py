"""Write tests/fuzz_corpus/corpus.json: mutated and random frames with their outcome.

Deterministic (fixed seed) mutations of the golden frames: bit flips,
truncations, splices, junk around frames. The outcome recorded for each entry
(values decoded, rejection counts) is what tests/test_codec_fuzz.py replays;
regenerate only for an intended format change:

    .venv/bin/python tests/fuzz_corpus/make_corpus.py
"""
from __future__ import annotations

import json
import random
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent.parent))

from protocol.cells import CellCodec  # noqa: E402
from protocol.codec import Decoder  # noqa: E402
from protocol.dialect import flysend  # noqa: E402
from protocol.signing import SigningConfig  # noqa: E402

GOLDEN = HERE.parent / "golden" / "vectors.json"
KEY = bytes(range(32))


def decoder(signed: bool) -> Decoder:
    sc = SigningConfig(KEY, 0, lambda: 0) if signed else None
    return Decoder(flysend, cell_codec=CellCodec(7, 5), map_size=(32, 32), signing=sc)


def outcome(data: bytes, signed: bool) -> dict:
    dec = decoder(signed)
    out = dec.feed(data)
    return {"values": len(out), "rejections": dict(sorted(dec.rejections.items()))}


def corpus() -> list[dict]:
    rng = random.Random(20240601)
    vecs = [v for v in json.loads(GOLDEN.read_text()) if v["cell_codec"] == [7, 5, 17]]
    frames = [bytes.fromhex(h) for v in vecs for h in v["frames"]]
    entries = []

    def add(name, data, signed=False):
        entries.append({"name": name, "signed": signed, "hex": data.hex(), **outcome(data, signed)})

    for i in range(12):
        f = bytearray(rng.choice(frames))
        for _ in range(rng.randint(1, 3)):
            pos = rng.randrange(len(f))
            f[pos] ^= 1 << rng.randrange(8)
        add(f"bitflip_{i}", bytes(f))
    for i in range(8):
        f = rng.choice(frames)
        add(f"truncate_{i}", f[: rng.randrange(len(f))])
    for i in range(8):
        a, b = rng.choice(frames), rng.choice(frames)
        add(f"splice_{i}", a[: rng.randrange(1, len(a))] + b[rng.randrange(len(b)) :])
    for i in range(4):
        add(f"junk_around_{i}", bytes(rng.randrange(256) for _ in range(rng.randint(1, 12)))
            + rng.choice(frames) + bytes(rng.randrange(256) for _ in range(rng.randint(0, 5))))
    for i in range(4):
        add(f"random_{i}", bytes([0xFD]) + bytes(rng.randrange(256) for _ in range(rng.randint(0, 300))))
    signed = [bytes.fromhex(h) for v in vecs if v["signing"] for h in v["frames"]]
    for i in range(4):
        f = bytearray(rng.choice(signed))
        pos = len(f) - rng.randint(1, 13)
        f[pos] ^= 1 << rng.randrange(8)
        add(f"signature_flip_{i}", bytes(f), signed=True)
    add("unsigned_to_signed_decoder", frames[0], signed=True)
    add("golden_concat", b"".join(frames[:6]))
    return entries


def main() -> None:
    path = HERE / "corpus.json"
    path.write_text(json.dumps(corpus(), indent=1) + "\n", encoding="utf-8")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
