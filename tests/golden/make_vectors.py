"""Write tests/golden/vectors.json: frames (hex) paired with their decoded fields.

Golden vectors pin the wire format: regenerate ONLY for an intended format
change (and say so in the commit), never to make a failing test pass:

    .venv/bin/python tests/golden/make_vectors.py
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent.parent))

from protocol.cells import CellCodec  # noqa: E402
from protocol.codec import Codec  # noqa: E402
from protocol.dialect import flysend  # noqa: E402
from protocol.messages import (  # noqa: E402
    CellsAck,
    MapCells,
    PathRequest,
    RunState,
    SensorPatch,
    StepDone,
    StepStatus,
    StepTick,
)
from protocol.signing import SigningConfig  # noqa: E402


def value_to_json(v) -> dict:
    """A message value as JSON-able fields (tuples become lists, enums ints)."""
    d = {"type": type(v).__name__}
    for name in v.__slots__:
        x = getattr(v, name)
        if isinstance(x, tuple):
            x = [list(e) if isinstance(e, tuple) else e for e in x]
        elif isinstance(x, int):
            x = int(x)
        d[name] = x
    return d

TEST_KEY = bytes(range(32))
TEST_TIMESTAMP = 0x0123456789


def vectors() -> list[dict]:
    cc17 = (7, 5, 17)
    cc19 = (7, 6, 19)
    out = []

    def add(name, value, *, sysid=1, compid=1, cc=cc17, map_size=(32, 32), signing=None):
        sc = None
        if signing is not None:
            sc = SigningConfig(bytes.fromhex(signing["key"]), signing["link_id"], lambda: signing["timestamp"])
        codec = Codec(flysend, sysid, compid, cell_codec=CellCodec(*cc), signing=sc)
        if isinstance(value, flysend.MAVLink_message):
            frames = [codec.encode_mavlink(value)]
            vjson = {"mavpackettype": value.get_type(), **{k: getattr(value, k) for k in value.get_fieldnames()}}
        else:
            frames = codec.encode(value)
            vjson = value_to_json(value)
        out.append({
            "name": name,
            "sysid": sysid,
            "compid": compid,
            "cell_codec": list(cc),
            "map_size": list(map_size),
            "signing": signing,
            "value": vjson,
            "frames": [f.hex() for f in frames],
        })

    add("path_request_small", PathRequest(3, 12, 0.375, (30, 29), ((2, 3), (5, 3), (8, 4))), sysid=13)
    add("path_request_empty", PathRequest(1, 0, 0.0, (0, 0), ()), sysid=11)
    add("path_request_two_parts",
        PathRequest(2, 40, 1.0, (31, 31), tuple((i % 32, (3 * i) % 32) for i in range(70))), sysid=12)
    add("map_cells_hand_checked", MapCells(2, 7, 17, ((100, 31, 0), (0, 0, 0), (55, 17, 3)), seq=9))
    add("map_cells_empty", MapCells(1, 8, 17, (), seq=0))
    add("map_cells_fi_225_at_b0_19",
        MapCells(1, 99, 19, tuple(((7 * i) % 101, i % 15 + 20, i // 15 + 40) for i in range(225)), seq=65535),
        cc=cc19, map_size=(64, 64))
    add("sensor_patch_15x15", SensorPatch(0, 5, 3, 4, 15, 15, tuple((i * 37) % 101 for i in range(225))), sysid=1)
    add("sensor_patch_clipped_16x16_two_parts",
        SensorPatch(4, 6, 16, 16, 16, 16, tuple(100 if (i // 16 + i % 16) % 5 == 0 else 0 for i in range(256))), sysid=14)
    add("step_running", StepTick(17), sysid=250, compid=190)
    add("step_finished", StepTick(300, RunState.FINISHED), sysid=250, compid=190)
    add("step_done_arrived", StepDone(3, 299, StepStatus.ARRIVED), sysid=13)
    add("cells_ack", CellsAck(2, 65534, 0x80000001), sysid=12)
    add("heartbeat_standard", flysend.MAVLink_heartbeat_message(2, 0, 0, 0, 4, 3), sysid=1)
    add("map_cells_signed",
        MapCells(3, 21, 17, ((0, 1, 2), (100, 30, 31)), seq=4),
        signing={"key": TEST_KEY.hex(), "link_id": 7, "timestamp": TEST_TIMESTAMP})
    add("step_done_signed", StepDone(1, 21, StepStatus.OK), sysid=11,
        signing={"key": TEST_KEY.hex(), "link_id": 0, "timestamp": TEST_TIMESTAMP})
    return out


def main() -> None:
    path = HERE / "vectors.json"
    path.write_text(json.dumps(vectors(), indent=1) + "\n", encoding="utf-8")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
