"""Bounded fuzzing of the byte-level inputs: the codec ``Decoder``, the vehicle's ``VehicleFramer``, the ``MissionServer``.

    python fuzz/fuzz_decoders.py [--seconds 10] [--seed 1] [--corpus fuzz/corpus] [--atheris]
    python fuzz/fuzz_decoders.py --write-corpus     # regenerate fuzz/corpus/ (an intended format change only)

Inputs are mutations of the committed corpus (``fuzz/corpus/*.bin``, one
datagram each: real frames of every message a companion, a ground station or
the vehicle sends): bit flips, byte sets, inserts, deletes, truncations,
splices, duplicates, and payload mutations with the CRC recomputed so that
they reach the message handlers. Each input goes to

* a ``Decoder`` without and with signing (every byte accounted for, only
  documented rejection reasons),
* a UAV and a UGV ``VehicleFramer`` without and with signing (the vehicle stays
  on the map, the UGV off obstacles, a signed vehicle accepts nothing),
* a ``MissionServer`` (whatever pymavlink parses out of it).

Any exception or broken invariant prints the input (hex) and exits 1. Plain
``random`` with a fixed seed is the default; ``--atheris`` uses atheris
(coverage-guided) if it is installed.
"""
from __future__ import annotations

import argparse
import random
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

import numpy as np  # noqa: E402

from protocol.cells import CellCodec  # noqa: E402
from protocol.codec import REJECTION_REASONS, Codec, Decoder  # noqa: E402
from protocol.dialect import flysend  # noqa: E402
from protocol.geo import CellFrame  # noqa: E402
from protocol.messages import CellsAck, MapCells, PathRequest, SensorPatch, StepDone, StepStatus, StepTick  # noqa: E402
from protocol.mission import FRAME_GLOBAL_RELATIVE_ALT_INT, MissionItem, MissionServer  # noqa: E402
from protocol.signing import SigningConfig  # noqa: E402
from sim_vehicles.vehicle import SimVehicle, VehicleFramer  # noqa: E402
from sim_vehicles.world import World  # noqa: E402

CORPUS = HERE / "corpus"
KEY = bytes(range(1, 33))
"""The key of the corpus's signed frames and of the signed decoder."""
VEHICLE_KEY = bytes(range(101, 133))
"""The signed vehicles' key: no input is signed with it, so they must accept nothing."""
W, H = 12, 10
OBSTACLES = [(3, 4)] + [(6, y) for y in range(2, 8)]
UAV_SYSID, UGV_SYSID = 1, 2
RESET_EVERY = 300
"""Fresh targets every this many inputs: state stays small and varied."""


def world() -> World:
    occ = np.zeros((H, W), dtype=np.int16)
    for x, y in OBSTACLES:
        occ[y, x] = 100
    occ[0, 11] = 40
    return World(occ, phi_obs=50)


def cell_frame() -> CellFrame:
    return CellFrame(W, H, 2.0, (-3.0, 1.0), home_lat_deg=47.397742, home_lon_deg=8.545594, home_alt_m=488.0)


def vehicle(kind: str) -> SimVehicle:
    if kind == "uav":
        return SimVehicle("uav", UAV_SYSID, world(), (4, 4), 5, cell_frame(), agent=0)
    return SimVehicle("ugv", UGV_SYSID, world(), (2, 4), 3, cell_frame(), agent=1)


# -- the corpus ------------------------------------------------------------------

def seed_frames() -> dict[str, bytes]:
    """Real frames (name -> bytes) of what peers send a vehicle, and of what it sends."""
    d = flysend
    cc = CellCodec.for_map(W, H)
    frame = cell_frame()
    gcs = d.MAVLink(None, srcSystem=255, srcComponent=190)
    comp = Codec(d, UAV_SYSID, 191, cell_codec=cc)
    out: dict[str, bytes] = {}

    def pack(name: str, msg, mav=gcs) -> None:
        out[name] = bytes(msg.pack(mav))
        mav.seq = (mav.seq + 1) % 256

    north, east, _ = frame.cell_to_local_ned(7, 5)
    lat, lon = frame.cell_to_global_int(8, 2)
    item = MissionItem.waypoint(0, lat, lon, 10.0, frame=FRAME_GLOBAL_RELATIVE_ALT_INT)
    pack("heartbeat", d.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
    for cmd, p in [(400, 1), (400, 0), (300, 0), (176, 4), (224, 0), (246, 1), (512, 0), (510, 32),
                   (511, 32), (520, 1)]:
        pack(f"command_long_{cmd}_{p}", d.MAVLink_command_long_message(UAV_SYSID, 1, cmd, 0, p, 250000, 0, 0, 0, 0, 0))
    pack("command_int_300", d.MAVLink_command_int_message(UAV_SYSID, 1, 0, 300, 0, 0, 0, 0, 0, 0, 0, 0, 0))
    pack("set_position_target", d.MAVLink_set_position_target_local_ned_message(
        0, UAV_SYSID, 1, 1, 0b110111111000, north, east, 0, 0, 0, 0, 0, 0, 0, 0, 0))
    pack("set_position_target_offset", d.MAVLink_set_position_target_local_ned_message(
        0, UAV_SYSID, 1, 7, 0b110111111000, 2.0, 2.0, 0, 0, 0, 0, 0, 0, 0, 0, 0))
    pack("mission_count", d.MAVLink_mission_count_message(UAV_SYSID, 1, 1, 0))
    pack("mission_item_int", item.to_msg(d, UAV_SYSID, 1))
    pack("mission_item", d.MAVLink_mission_item_message(UAV_SYSID, 1, 0, 3, 16, 0, 1, 0, 0, 0, 0,
                                                        lat / 1e7, lon / 1e7, 10.0, 0))
    pack("mission_request_list", d.MAVLink_mission_request_list_message(UAV_SYSID, 1, 0))
    pack("mission_request_int", d.MAVLink_mission_request_int_message(UAV_SYSID, 1, 0, 0))
    pack("mission_ack", d.MAVLink_mission_ack_message(UAV_SYSID, 1, 0, 0))
    pack("mission_clear_all", d.MAVLink_mission_clear_all_message(UAV_SYSID, 1, 0))
    pack("mission_set_current", d.MAVLink_mission_set_current_message(UAV_SYSID, 1, 0))
    pack("param_request_list", d.MAVLink_param_request_list_message(UAV_SYSID, 1))
    pack("param_request_read", d.MAVLink_param_request_read_message(UAV_SYSID, 1, b"SYSID_THISMAV", -1))
    pack("param_set", d.MAVLink_param_set_message(UAV_SYSID, 1, b"FLYSEND_N_SENSE", 9.0, 6))
    pack("ftp_open", d.MAVLink_file_transfer_protocol_message(0, UAV_SYSID, 1, [0, 0, 0, 4] + [0] * 247))
    pack("timesync", d.MAVLink_timesync_message(0, 12345))
    for name, value in [("step", StepTick(3)), ("step_done", StepDone(1, 3, StepStatus.OK)),
                        ("cells_ack", CellsAck(1, 2, 3)),
                        ("path_request", PathRequest(1, 3, 0.5, (11, 9), tuple((x, 5) for x in range(3, 11)))),
                        ("map_cells", MapCells(1, 3, cc.b0, ((0, 5, 5), (100, 6, 4), (40, 11, 0)), 7)),
                        ("sensor_patch", SensorPatch(0, 3, 2, 2, 5, 5, tuple(range(25))))]:
        frames = comp.encode(value)
        out[name] = b"".join(frames)
    signed = Codec(d, UAV_SYSID, 191, cell_codec=cc, signing=SigningConfig(KEY, 0, lambda: 10**12))
    out["signed_step"] = signed.encode(StepTick(4))[0]
    out["signed_arm"] = signed.encode_mavlink(d.MAVLink_command_long_message(UAV_SYSID, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    # What the vehicle itself sends (its own frames echoed back by a router).
    v = vehicle("uav")
    out["vehicle_telemetry"] = b"".join(VehicleFramer(v).poll(100.0))
    out["mavlink1_heartbeat"] = bytes(d.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(gcs, force_mavlink1=True))
    out["two_frames"] = out["set_position_target"] + out["step"]
    return out


def load_corpus(directory: Path = CORPUS) -> list[bytes]:
    files = sorted(directory.glob("*.bin"))
    if not files:
        raise SystemExit(f"fuzz: no *.bin inputs in {directory} (run with --write-corpus)")
    return [f.read_bytes() for f in files]


def write_corpus(directory: Path = CORPUS) -> int:
    directory.mkdir(parents=True, exist_ok=True)
    frames = seed_frames()
    for name, data in frames.items():
        (directory / f"{name}.bin").write_bytes(data)
    return len(frames)


# -- mutation ----------------------------------------------------------------------

def fix_crc(data: bytearray) -> bytearray:
    """Recompute the CRC of the MAVLink 2 frame at the start of ``data`` (if its id is known)."""
    if len(data) < 12 or data[0] != 0xFD:
        return data
    plen = data[1]
    msgid = data[7] | (data[8] << 8) | (data[9] << 16)
    t = flysend.mavlink_map.get(msgid)
    if t is None or len(data) < 12 + plen:
        return data
    crc = flysend.x25crc(bytes(data[1 : 10 + plen]))
    crc.accumulate(bytes((t.crc_extra,)))
    data[10 + plen] = crc.crc & 0xFF
    data[11 + plen] = crc.crc >> 8
    return data


def mutate(rng: random.Random, corpus: list[bytes]) -> bytes:
    f = bytearray(rng.choice(corpus))
    crc_fix = rng.random() < 0.4  # payload mutations that reach the handlers
    for _ in range(rng.randint(1, 4)):
        op = rng.randrange(8)
        if not f:
            f = bytearray(rng.choice(corpus))
        pos = rng.randrange(len(f))
        if op == 0:
            f[pos] ^= 1 << rng.randrange(8)
        elif op == 1:
            f[pos] = rng.choice((0, 0xFF, 0x7F, 0x80, 0xFD, 0xFE, rng.randrange(256)))
        elif op == 2:
            f[pos:pos] = rng.randbytes(rng.randint(1, 8))
        elif op == 3:
            del f[pos : pos + rng.randint(1, 4)]
        elif op == 4:
            del f[pos:]
        elif op == 5:
            other = rng.choice(corpus)
            f = f[:pos] + other[rng.randrange(len(other) + 1):]
        elif op == 6:
            f += rng.choice(corpus)
        elif crc_fix and len(f) > 12:
            # A payload byte set to an extreme: NaN / inf floats, huge ints, -1.
            i = rng.randrange(10, max(11, min(len(f) - 2, 10 + f[1])))
            f[i : i + 4] = rng.choice((b"\x00\x00\xc0\x7f", b"\x00\x00\x80\x7f", b"\xff\xff\xff\xff",
                                       b"\xff\xff\xff\x7f", b"\x00\x00\x00\x80"))[: max(0, len(f) - i)]
    if crc_fix:
        f = fix_crc(f)
    return bytes(f)


# -- targets -------------------------------------------------------------------------

class Targets:
    """Every input goes to each of these; ``check`` raises AssertionError on a broken invariant."""

    def __init__(self) -> None:
        cc = CellCodec.for_map(W, H)
        self.rejected_bytes = {False: 0, True: 0}
        self.decoders = {
            signed: Decoder(flysend, cell_codec=cc, map_size=(W, H),
                            signing=SigningConfig(KEY, 0, lambda: 10**12) if signed else None,
                            on_reject=self._counter(signed))
            for signed in (False, True)}
        self.framers = [VehicleFramer(vehicle(kind), signing_key=VEHICLE_KEY if signed else None)
                        for kind in ("uav", "ugv") for signed in (False, True)]
        self.mission = MissionServer(flysend, UAV_SYSID, 1, capacity=64)
        self._parser = flysend.MAVLink(None)
        self._parser.robust_parsing = True
        self.now = 1000.0

    def _counter(self, signed: bool):
        def on_reject(reason: str, frame: bytes) -> None:
            if reason != "incomplete":
                self.rejected_bytes[signed] += len(frame)
        return on_reject

    def feed(self, data: bytes) -> None:
        self.now += 0.01
        for signed, dec in self.decoders.items():
            before = dec.accepted_bytes + self.rejected_bytes[signed]
            dec.feed(data)
            assert dec.accepted_bytes + self.rejected_bytes[signed] - before == len(data), "bytes unaccounted"
            assert set(dec.rejections) <= set(REJECTION_REASONS), dict(dec.rejections)
        for framer in self.framers:
            v = framer.vehicle
            accepted = framer.decoder.accepted
            framer.feed(data, self.now)
            framer.poll(self.now)
            assert v.world.inside(v.pos), f"{v.kind} left the map: {v.pos}"
            assert v.kind == "uav" or v.world.traversable(v.pos), f"ugv on an obstacle at {v.pos}"
            if framer.signing is not None:
                assert framer.decoder.accepted == accepted, "a signed vehicle accepted a frame without the key"
        try:
            msgs = self._parser.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - pymavlink's own parser may raise on junk: not ours to fuzz
            msgs = []
        for m in msgs:
            if m.get_type() != "BAD_DATA":
                self.mission.handle(m, self.now)
        self.mission.poll(self.now)
        assert len(self.mission.items()) <= 64


def run(seconds: float, seed: int, corpus: list[bytes], out=None) -> int:
    out = sys.stdout if out is None else out
    rng = random.Random(seed)
    deadline = time.monotonic() + seconds
    n = 0
    targets = Targets()
    inputs = iter(corpus)  # the unmutated corpus first
    while True:
        data = next(inputs, None)
        if data is None:
            if time.monotonic() >= deadline:
                break
            if n % RESET_EVERY == 0:
                targets = Targets()
            data = mutate(rng, corpus)
        try:
            targets.feed(data)
        except Exception as exc:  # noqa: BLE001 - the point: report anything
            print(f"fuzz: input {n} (seed {seed}) raised {type(exc).__name__}: {exc}", file=out)
            print(f"fuzz: input hex {data.hex()}", file=out)
            return 1
        n += 1
    rejected = sum(sum(d.rejections.values()) for d in targets.decoders.values())
    print(f"fuzz: {n} inputs in {seconds:g} s, no exception (last decoders: {rejected} rejections)", file=out)
    return 0


def run_atheris(seconds: float, corpus_dir: Path) -> int:
    import atheris  # optional: pip install atheris (not a project dependency)

    targets = [Targets()]

    def one_input(data: bytes) -> None:
        targets[0].feed(data)

    atheris.Setup([sys.argv[0], f"-max_total_time={int(seconds)}", str(corpus_dir)], one_input)
    atheris.Fuzz()
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=10.0, help="how long to fuzz (default 10)")
    p.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    p.add_argument("--corpus", type=Path, default=CORPUS, help="directory of *.bin inputs")
    p.add_argument("--atheris", action="store_true", help="coverage-guided with atheris, if installed")
    p.add_argument("--write-corpus", action="store_true", help="regenerate the corpus and exit")
    args = p.parse_args(argv)
    if args.write_corpus:
        print(f"fuzz: wrote {write_corpus(args.corpus)} inputs to {args.corpus}")
        return 0
    if args.atheris:
        try:
            return run_atheris(args.seconds, args.corpus)
        except ImportError:
            print("fuzz: atheris is not installed; using plain random mutation", file=sys.stderr)
    return run(args.seconds, args.seed, load_corpus(args.corpus))


if __name__ == "__main__":
    sys.exit(main())
