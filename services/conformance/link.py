"""A MAVLink 2 connection for the conformance checker: pymavlink URL forms, common.xml, optional signing.

``udpin:HOST:PORT`` listens and answers the last peer heard; ``udpout:HOST:PORT``
sends to HOST:PORT; ``tcp:HOST:PORT`` connects to a TCP server (a PX4 or
ArduPilot SITL's usual forms). Hosts are loopback only unless
``allow_any_interface``. Frames are parsed with pymavlink's stock
``dialects.v20.common`` — the checker sees a vehicle as any third-party ground
station would; messages outside common.xml are counted and ignored.
"""
from __future__ import annotations

import ipaddress
import select
import socket
import time
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common

from protocol.errors import UserError
from protocol.udp import parse_link_url

SIGNING_EPOCH = 1420070400  # 2015-01-01 00:00 UTC, the MAVLink signing epoch


def signing_now() -> int:
    """The signing timestamp of the wall clock now (10 us ticks since 2015-01-01)."""
    return int((time.time() - SIGNING_EPOCH) * 100_000)


def parse_url(url: str, *, allow_any_interface: bool = False) -> tuple[str, str, int]:
    """``udpin|udpout|tcp:HOST:PORT`` -> (mode, host, port); UserError naming the URL."""
    return parse_link_url(url, modes=("udpin", "udpout", "tcp"), what="vehicle URL",
                          allow_any_interface=allow_any_interface)


class Transport:
    """Bytes to and from the vehicle over one socket."""

    def __init__(self, url: str, *, allow_any_interface: bool = False) -> None:
        self.url = url
        self.mode, host, port = parse_url(url, allow_any_interface=allow_any_interface)
        self.peer: tuple[str, int] | None = None
        try:
            if self.mode == "tcp":
                self.sock = socket.create_connection((host, port), timeout=5.0)
                self.sock.setblocking(False)
            else:
                self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                if self.mode == "udpin":
                    self.sock.bind((host, port))
                else:
                    self.sock.bind(("127.0.0.1" if ipaddress.ip_address(host).is_loopback else "0.0.0.0", 0))
                    self.peer = (host, port)
                self.sock.setblocking(False)
        except OSError as exc:
            raise UserError(f"vehicle URL {url!r}: {exc.strerror or exc}") from None

    def send(self, data: bytes) -> None:
        try:
            if self.mode == "tcp":
                self.sock.sendall(data)
            elif self.peer is not None:
                self.sock.sendto(data, self.peer)
        except (BlockingIOError, ConnectionRefusedError):
            pass  # UDP: nobody listening (yet); TCP: the checker's pump notices a dead peer

    def recv(self, timeout_s: float) -> list[bytes]:
        ready, _, _ = select.select([self.sock], [], [], max(0.0, timeout_s))
        out: list[bytes] = []
        if not ready:
            return out
        while True:
            try:
                if self.mode == "tcp":
                    data = self.sock.recv(65536)
                    if not data:
                        raise ConnectionError("the vehicle closed the TCP connection")
                else:
                    data, addr = self.sock.recvfrom(65535)
                    if self.mode == "udpin":
                        self.peer = addr
            except (BlockingIOError, ConnectionRefusedError):
                return out
            out.append(data)

    def close(self) -> None:
        self.sock.close()


class Connection:
    """One ground station (sysid/compid) on a :class:`Transport`: packs, parses, keeps every message seen.

    :attr:`history` holds ``(t, msg)`` for every common.xml message from any
    source; :meth:`pump` receives until a predicate holds and sends this
    station's HEARTBEAT once a second (the heartbeat service's "connected").
    """

    def __init__(self, transport: Transport, *, key: bytes | None = None, sysid: int = 245,
                 compid: int = 190, link_id: int = 1) -> None:
        self.t = transport
        self.sysid, self.compid = sysid, compid
        self.key = key
        self.mav = self.packer(sysid, compid, key, link_id)
        self.parser = common.MAVLink(None)
        self.parser.robust_parsing = True
        self.unsigned_in = 0
        """Frames from the vehicle that arrived unsigned while a key is set."""
        if key is not None:
            self.parser.signing.secret_key = key
            self.parser.signing.allow_unsigned_callback = self._unsigned
        self.history: list[tuple[float, Any]] = []
        self.bad = 0
        self.listeners: list[Callable[[Any, float], None]] = []
        self._last_hb = -1e9
        self.sent_frames: list[bytes] = []

    @staticmethod
    def packer(sysid: int, compid: int, key: bytes | None, link_id: int = 1) -> Any:
        mav = common.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        if key is not None:
            mav.signing.secret_key = key
            mav.signing.sign_outgoing = True
            mav.signing.link_id = link_id
            mav.signing.timestamp = signing_now()
        return mav

    def _unsigned(self, mav: Any, msg_id: int) -> bool:
        self.unsigned_in += 1
        return True  # recorded (the signing checks judge it), still parsed

    def send(self, msg: Any, mav: Any | None = None) -> bytes:
        buf = msg.pack(mav or self.mav)
        self.t.send(buf)
        if mav is None:
            self.sent_frames.append(buf)
            del self.sent_frames[:-64]
        return buf

    def send_raw(self, buf: bytes) -> None:
        self.t.send(buf)

    def heartbeat(self) -> None:
        self._last_hb = time.monotonic()
        self.send(common.MAVLink_heartbeat_message(common.MAV_TYPE_GCS, common.MAV_AUTOPILOT_INVALID, 0, 0,
                                                   common.MAV_STATE_ACTIVE, 3))

    def pump(self, timeout_s: float, until: Callable[[], bool] | None = None,
             tick: Callable[[float], None] | None = None) -> bool:
        """Receive for up to ``timeout_s``; True as soon as ``until()`` holds (checked after each message)."""
        end = time.monotonic() + timeout_s
        while True:
            now = time.monotonic()
            if until is not None and until():
                return True
            if now >= end:
                return False
            if now - self._last_hb >= 1.0:
                self.heartbeat()
            if tick is not None:
                tick(now)
            for data in self.t.recv(min(end - now, 0.05)):
                self._feed(data)

    def _feed(self, data: bytes) -> None:
        try:
            msgs = self.parser.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - a malformed frame is the vehicle's fault, counted
            self.bad += 1
            return
        now = time.monotonic()
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self.bad += 1
                continue
            self.history.append((now, m))
            for f in list(self.listeners):
                f(m, now)

    def close(self) -> None:
        self.t.close()
