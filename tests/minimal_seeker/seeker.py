"""A minimal flysend seeker written from docs/protocol.md alone: pymavlink, zenoh and the standard library.

    python tests/minimal_seeker/seeker.py RUN_FILE

RUN_FILE is the JSON run description of docs/protocol.md §1 (what `flysend conformance agent` passes
as ``{run_file}``). It plans by breadth-first search on what it knows (unknown cells are free), asks
for cells along its path, merges what the supporter sends, and drives its UGV one cell per step.
Nothing here imports flysend: the dialect is generated from protocol/dialect/flysend.xml with mavgen.
"""
from __future__ import annotations

import hashlib
import hmac
import importlib.util
import json
import os
import queue
import shutil
import socket
import sys
import tempfile
import time
import uuid
from collections import deque
from pathlib import Path

import zenoh
from pymavlink.generator import mavgen

HERE = Path(__file__).resolve().parent
XML = HERE.parents[1] / "protocol" / "dialect" / "flysend.xml"
COMPANION = 191
SIGNING_EPOCH = 1420070400
RUNNING, FINISHED = 0, 1
OK, ARRIVED, FAILED, REQUESTED, READY, SENT = 0, 1, 2, 3, 6, 7
POSITION_ONLY = 0b110111111000
WP_PER_FRAME, CELL_BYTES, PATCH_PER_FRAME = 57, 244, 242


def wall_ticks() -> int:
    """Now as a signing timestamp: 10 us units since 2015-01-01 00:00 UTC (§8)."""
    return int((time.time() - SIGNING_EPOCH) * 100_000)


class Receiver:
    """What §3 and §8 let through: whole MAVLink 2 frames and, with a key, only those whose signature is
    right (checked first, so a forged frame cannot move the replay state), at most 60 s ahead of our
    clock, newer than the last accepted of their stream (link id, system, component), and a new stream
    at most 60 s behind. One Receiver per key (§8: replay state per key)."""

    def __init__(self, key: bytes | None) -> None:
        self.key, self.last = key, {}

    def frames(self, data: bytes) -> list[bytes]:
        out, i = [], 0
        while i + 12 <= len(data) and data[i] == 0xFD:
            n = 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
            frame, i = bytes(data[i:i + n]), i + n
            if len(frame) == n and (self.key is None or self.signed_ok(frame)):
                out.append(frame)
        return out

    def signed_ok(self, f: bytes) -> bool:
        if not f[2] & 1 or hashlib.sha256(self.key + f[:-6]).digest()[:6] != f[-6:]:
            return False
        ts, stream, now = int.from_bytes(f[-12:-6], "little"), (f[-13], f[5], f[6]), wall_ticks()
        last = self.last.get(stream)
        if ts > now + 6_000_000 or (last is not None and ts <= last) or (last is None and ts + 6_000_000 < now):
            return False
        self.last[stream] = ts
        return True


def load_dialect(tmp: Path):
    """mavgen flysend.xml (beside pymavlink's standard XMLs, for its <include>) and import the module (§3)."""
    import pymavlink

    std = Path(pymavlink.__file__).resolve().parent / "dialects" / "v20"
    for x in std.glob("*.xml"):
        os.symlink(x, tmp / x.name)
    os.remove(tmp / "flysend.xml") if (tmp / "flysend.xml").exists() else None
    shutil.copyfile(XML, tmp / "flysend.xml")
    out = tmp / "flysend_dialect.py"
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()):
        mavgen.mavgen(mavgen.Opts(str(out), wire_protocol="2.0", language="Python3"), [str(tmp / "flysend.xml")])
    spec = importlib.util.spec_from_file_location("flysend_dialect", out)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def pack(mav, msg) -> bytes:
    """Encode (and, with a key, sign: the timestamp never behind the wall clock, §8)."""
    if mav.signing.sign_outgoing:
        mav.signing.timestamp = max(mav.signing.timestamp, wall_ticks())
    return msg.pack(mav)


def parse(receiver: Receiver, parser, data: bytes) -> list:
    """The messages of the frames ``receiver`` lets through (a malformed frame is dropped, §3)."""
    out = []
    for frame in receiver.frames(data):
        try:
            out.append(parser.decode(bytearray(frame)))
        except Exception:  # noqa: BLE001 - a bad frame (CRC, length, unknown id) is dropped
            pass
    return out


class Seeker:
    def __init__(self, run: dict, d) -> None:
        self.run, self.d = run, d
        self.k = int(run["agent"])
        self.sysid = 1 + self.k
        me = run["seekers"][str(self.k)]
        self.goal = tuple(me["goal"])
        self.pos = tuple(me["start"])
        m, c = run["map"], run["cells"]
        self.w, self.h = m["width"], m["height"]
        self.res, (self.ox, self.oy) = m["resolution_m"], m["origin_xy_m"]
        self.b0, self.occ_bits, self.coord_bits = c["b0"], c["occ_bits"], c["coord_bits"]
        self.phi_obs = c["phi_obs"]
        self.milp = run["policy"] == "milp"
        self.belief = [[-1] * self.w for _ in range(self.h)]  # -1 unknown, else occupancy
        self.received_seqs: set[int] = set()
        self.acked = (None, 0)
        self.trajectory = [self.pos]
        self.cells_received = 0
        key_file = run.get("signing_key_file")
        self.key = bytes.fromhex(Path(key_file).read_text().strip()) if key_file else None
        pre = f"flysend/{run['run']}"
        self.keys = {"tick": f"{pre}/clock/tick", "done": f"{pre}/clock/done/{self.k}", "sup_done": f"{pre}/clock/done/0",
                     "request": f"{pre}/seeker/{self.k}/request", "cells": f"{pre}/seeker/{self.k}/cells",
                     "ack": f"{pre}/seeker/{self.k}/ack", "report": f"{pre}/report/{self.k}"}
        # Bus: one packer (signing timestamps from the wall clock, §8); per key a Receiver (its replay
        # window, §8) and a parser. pymavlink parses only what the Receiver let through: its own check
        # would record a wrongly signed frame's timestamp before it checks the signature.
        self.bus_out = d.MAVLink(None, srcSystem=self.sysid, srcComponent=COMPANION)
        self.bus_in = {}
        # Vehicle link: the same ids, wall-clock signing timestamps (§7, §8).
        self.veh_out = d.MAVLink(None, srcSystem=self.sysid, srcComponent=COMPANION)
        self.veh_in = (Receiver(self.key), d.MAVLink(None))
        if self.key is not None:
            for mav in (self.bus_out, self.veh_out):
                mav.signing.secret_key, mav.signing.sign_outgoing = self.key, True
                mav.signing.link_id, mav.signing.timestamp = 0, wall_ticks()
        self.inbox: queue.Queue = queue.Queue()
        self.parts: dict = {}

    # -- bus ----------------------------------------------------------------------------------

    def open_bus(self) -> None:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps("client"))
        conf.insert_json5("connect/endpoints", json.dumps([self.run["zenoh_connect"]]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(conf)
        self.pubs = {}
        token_id = f"seeker{self.k}-n-{uuid.uuid4().hex}"  # named, one id for the whole subscription (§2)
        self.subs, self.tokens = [], []
        for expr in (self.keys["cells"], self.keys["sup_done"], self.keys["tick"]):  # the tick last
            self.subs.append(self.session.declare_subscriber(
                expr, lambda s: self.inbox.put((str(s.key_expr), s.payload.to_bytes()))))
            self.tokens.append(self.session.liveliness().declare_token(f"flysend_bus/sub/{token_id}/{expr}"))

    def publish(self, name: str, payload: bytes) -> None:
        if name not in self.pubs:
            self.pubs[name] = self.session.declare_publisher(self.keys[name], reliability=zenoh.Reliability.RELIABLE,
                                                             congestion_control=zenoh.CongestionControl.BLOCK)
        self.pubs[name].put(payload)

    def send_bus(self, name: str, msg) -> None:
        self.publish(name, pack(self.bus_out, msg))

    def bus_messages(self, key: str, frame: bytes) -> list:
        if key not in self.bus_in:
            self.bus_in[key] = (Receiver(self.key), self.d.MAVLink(None))
        return parse(*self.bus_in[key], frame)

    # -- vehicle ------------------------------------------------------------------------------

    def open_vehicle(self) -> None:
        _, host, port = self.run["vehicle"].split(":")
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.vaddr = (host, int(port))
        self.last_hb = 0.0
        self.vpos = None
        self.patch: dict = {}
        self.echo = None
        arm = lambda: self.d.MAVLink_command_long_message(self.sysid, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)  # noqa: E731
        acked = []
        self.vehicle_until(lambda m: m.get_type() == "COMMAND_ACK" and m.command == 400 and m.result == 0
                           and not acked.append(m), arm, "arming")

    def send_vehicle(self, msg) -> None:
        self.sock.sendto(pack(self.veh_out, msg), self.vaddr)

    def vehicle_until(self, done, make, what: str, timeout_s: float = 30.0) -> None:
        """Send ``make()`` (again every 0.5 s) until a message from the vehicle satisfies ``done``."""
        end = time.monotonic() + timeout_s
        next_send = 0.0
        while time.monotonic() < end:
            now = time.monotonic()
            if now - self.last_hb >= 1.0:
                self.last_hb = now
                self.send_vehicle(self.d.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3))
            if now >= next_send:
                self.send_vehicle(make())
                next_send = now + 0.5
            self.sock.settimeout(0.05)
            try:
                data = self.sock.recv(65535)
            except socket.timeout:
                continue
            for m in parse(*self.veh_in, data):
                if m.get_srcSystem() != self.sysid or m.get_srcComponent() != 1:
                    continue
                self.on_vehicle(m)
                if done(m):
                    return
        raise SystemExit(f"seeker {self.k}: no answer from the vehicle ({what})")

    def on_vehicle(self, m) -> None:
        t = m.get_type()
        if t == "LOCAL_POSITION_NED":
            self.vpos = self.cell_of(m.x, m.y)
        elif t == "FLYSEND_SENSOR_PATCH":
            self.patch.setdefault(m.step, {})[m.part] = m
        elif t == "POSITION_TARGET_LOCAL_NED":
            self.echo = self.cell_of(m.x, m.y)

    def cell_of(self, north: float, east: float):
        return int((east - self.ox) // self.res), int((north - self.oy) // self.res)

    def observe(self, k: int) -> None:
        self.patch.pop(k, None)

        def complete(m) -> bool:
            parts = self.patch.get(k, {})
            return bool(parts) and len(parts) == next(iter(parts.values())).part_count

        self.vehicle_until(complete, lambda: self.d.MAVLink_flysend_step_message(k, RUNNING), f"step {k}")
        parts = self.patch.pop(k)
        first = parts[0]
        values = [v for i in range(first.part_count) for v in parts[i].values][: first.width * first.height]
        for j in range(first.height):
            for i in range(first.width):
                self.belief[first.y0 + j][first.x0 + i] = values[j * first.width + i]
        if self.vpos is not None:
            self.pos = self.vpos
            if self.trajectory[-1] != self.pos:
                self.trajectory.append(self.pos)

    def move(self, cell) -> bool:
        north = self.oy + (cell[1] + 0.5) * self.res
        east = self.ox + (cell[0] + 0.5) * self.res
        self.echo = None
        self.vehicle_until(lambda m: m.get_type() == "POSITION_TARGET_LOCAL_NED",
                           lambda: self.d.MAVLink_set_position_target_local_ned_message(
                               0, self.sysid, 1, 1, POSITION_ONLY, north, east, 0, 0, 0, 0, 0, 0, 0, 0, 0),
                           "move")
        return self.echo == tuple(cell)

    # -- the map --------------------------------------------------------------------------------

    def blocked(self, c) -> bool:
        return self.belief[c[1]][c[0]] >= self.phi_obs

    def plan(self):
        """Breadth-first search, 4-connected, unknown cells free; the path from pos to goal, or None."""
        prev = {self.pos: None}
        q = deque([self.pos])
        while q:
            c = q.popleft()
            if c == self.goal:
                path = []
                while c is not None:
                    path.append(c)
                    c = prev[c]
                return path[::-1]
            for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                n = (c[0] + dx, c[1] + dy)
                if 0 <= n[0] < self.w and 0 <= n[1] < self.h and n not in prev and not self.blocked(n):
                    prev[n] = c
                    q.append(n)
        return None

    def unpack_cells(self, data: bytes, count: int) -> list[tuple[int, int, int]]:
        """§4.2: count cells of b0 bits, MSB first: o | x | y | padding."""
        bits = int.from_bytes(bytes(data), "big")
        total = len(data) * 8
        out = []
        for i in range(count):
            v = (bits >> (total - (i + 1) * self.b0)) & ((1 << self.b0) - 1)
            v >>= self.b0 - self.occ_bits - 2 * self.coord_bits
            y = v & ((1 << self.coord_bits) - 1)
            x = (v >> self.coord_bits) & ((1 << self.coord_bits) - 1)
            o = v >> (2 * self.coord_bits)
            out.append((o, x, y))
        return out

    def on_cells(self, m) -> None:
        key = (m.step, m.seq)
        got = self.parts.setdefault(key, {})
        got[m.part] = m
        if len(got) < m.part_count:
            return
        del self.parts[key]
        cells = [c for i in range(m.part_count) for c in self.unpack_cells(got[i].data, got[i].count)]
        if not cells or m.seq in self.received_seqs:
            return  # nothing, or a duplicate (§9)
        self.received_seqs.add(m.seq)
        for o, x, y in cells:
            if 0 <= x < self.w and 0 <= y < self.h:
                self.belief[y][x] = o
                self.cells_received += 1

    # -- one step (§5) ---------------------------------------------------------------------------

    def done(self, k: int, status: int) -> None:
        self.send_bus("done", self.d.MAVLink_flysend_step_done_message(self.k, k, status))

    def send_ack(self) -> None:
        if not self.milp or not self.received_seqs:
            return
        newest = max(self.received_seqs)
        if self.acked == (newest, len(self.received_seqs)):
            return
        bitmap = sum(1 << i for i in range(32) if (newest - 1 - i) % 65536 in self.received_seqs)
        self.acked = (newest, len(self.received_seqs))
        self.send_bus("ack", self.d.MAVLink_flysend_cells_ack_message(self.k, newest, bitmap))

    def send_request(self, k: int, path) -> None:
        wps = path[1:] or [self.pos]
        eps = sum(1 for c in path if self.belief[c[1]][c[0]] < 0) / len(path)
        chunks = [wps[i:i + WP_PER_FRAME] for i in range(0, len(wps), WP_PER_FRAME)]
        for i, ch in enumerate(chunks):
            xs = [c[0] for c in ch] + [0] * (WP_PER_FRAME - len(ch))
            ys = [c[1] for c in ch] + [0] * (WP_PER_FRAME - len(ch))
            self.send_bus("request", self.d.MAVLink_flysend_path_request_message(
                self.k, k, eps, self.goal[0], self.goal[1], i, len(chunks), len(ch), self.pos[0], self.pos[1], xs, ys))

    def run_steps(self) -> None:
        last = (-1, None)
        request = None
        while True:
            key, frame = self.inbox.get(timeout=60)
            if key != self.keys["tick"]:
                for m in self.bus_messages(key, frame):
                    if m.get_type() == "FLYSEND_MAP_CELLS" and m.seeker == self.k:
                        self.on_cells(m)
                continue
            for tick in [m for m in self.bus_messages(key, frame) if m.get_type() == "FLYSEND_STEP"]:
                if tick.state != RUNNING:
                    return self.report()
                k = tick.step
                if k <= last[0]:  # a repeated tick: a peer restarted (§5)
                    if k == last[0]:
                        if last[1] == OK and request is not None:  # a supporter redoing step k needs them
                            self.acked = (None, 0)
                            self.send_ack()
                            self.send_request(k, request)
                            self.done(k, REQUESTED)
                        self.done(*last)
                    continue
                self.observe(k)
                path = self.plan()
                if self.pos == self.goal or path is None:
                    last = (k, ARRIVED if self.pos == self.goal else FAILED)
                    self.done(*last)
                    continue
                self.send_ack()
                self.send_request(k, path)
                self.done(k, REQUESTED)
                request = path
                self.wait_supporter(k, request)
                path = self.plan()
                if path is not None and len(path) > 1 and not self.move(path[1]):
                    self.belief[path[1][1]][path[1][0]] = 100  # refused: an obstacle
                last = (k, OK)
                self.done(k, OK)

    def wait_supporter(self, k: int, path) -> None:
        """Merge map cells until the supporter's FLYSEND_STEP_DONE(0, k, OK) (§5, step 4)."""
        while True:
            key, frame = self.inbox.get(timeout=60)
            for m in self.bus_messages(key, frame):
                t = m.get_type()
                if t == "FLYSEND_MAP_CELLS" and key == self.keys["cells"] and m.seeker == self.k:
                    self.on_cells(m)
                elif t == "FLYSEND_STEP_DONE" and key == self.keys["sup_done"] and m.agent == 0 and m.step == k \
                        and m.status in (SENT, OK):
                    return
                elif t == "FLYSEND_STEP" and m.step == k and m.state == RUNNING:
                    self.acked = (None, 0)
                    self.send_ack()
                    self.send_request(k, path)
                    self.done(k, REQUESTED)

    def report(self) -> None:
        body = json.dumps({"agent": self.k, "start": list(self.trajectory[0]), "goal": list(self.goal),
                           "reached": self.pos == self.goal, "failed": False, "steps": len(self.trajectory) - 1,
                           "cells_received": self.cells_received, "trajectory": [list(c) for c in self.trajectory]})
        if self.key is not None:
            mac = hmac.new(self.key, f"{self.run['run']}/{self.k}/".encode() + body.encode(), hashlib.sha256).hexdigest()
            body = json.dumps({"body": body, "mac": mac})
        self.publish("report", body.encode())
        self.session.close()


def main(argv: list[str]) -> int:
    run = json.loads(Path(argv[0]).read_text())
    with tempfile.TemporaryDirectory(prefix="minimal-seeker-") as tmp:
        d = load_dialect(Path(tmp))
    s = Seeker(run, d)
    s.open_bus()
    s.open_vehicle()
    s.done(0, READY)  # subscribed (tick last); the clock starts on every agent's READY (§5)
    print(f"minimal seeker {s.k} ready", flush=True)
    s.run_steps()
    print(f"minimal seeker {s.k} done at {s.pos}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
