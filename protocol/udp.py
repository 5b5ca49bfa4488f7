"""A UDP MAVLink endpoint named by a mavutil-style URL.

``udpin:HOST:PORT`` binds HOST:PORT and answers every peer that has sent it a valid frame
(port 0 binds a free port: read :attr:`UdpEndpoint.url` for the real one);
``udpout:HOST:PORT`` sends to HOST:PORT from a free local port and hears the
answers. One datagram carries one or more whole MAVLink frames. Hosts are
loopback only unless ``allow_any_interface`` is given.
"""
from __future__ import annotations

import ipaddress
import select
import socket
from dataclasses import dataclass

from protocol.errors import UserError

MAX_DATAGRAM = 65535
MAX_PEERS = 16
"""udpin: peers answered at most; a new one replaces the one accepted from longest ago."""


@dataclass(frozen=True)
class UdpUrl:
    mode: str  # "udpin" or "udpout"
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.mode}:{self.host}:{self.port}"


def parse_link_url(url: str, *, modes: tuple[str, ...] = ("udpin", "udpout"), what: str = "link",
                   allow_any_interface: bool = False) -> tuple[str, str, int]:
    """``MODE:HOST:PORT`` (pymavlink's URL form) -> (mode, host, port), MODE one of ``modes``; IPv4,
    loopback unless ``allow_any_interface``; a UserError naming the URL (called ``what``) otherwise."""
    parts = str(url).split(":")
    if len(parts) != 3 or parts[0] not in modes:
        forms = ", ".join(f"{m}:HOST:PORT" for m in modes[:-1]) + f" or {modes[-1]}:HOST:PORT"
        raise UserError(f"{what} {url!r}: expected {forms}")
    mode, host, port_s = parts
    try:
        port = int(port_s)
    except ValueError:
        raise UserError(f"{what} {url!r}: port {port_s!r} is not a number") from None
    if not 0 <= port <= 65535 or (mode != "udpin" and port == 0):
        raise UserError(f"{what} {url!r}: port {port} is out of range")
    try:
        addr = ipaddress.ip_address(host if host != "localhost" else "127.0.0.1")
    except ValueError:
        raise UserError(f"{what} {url!r}: host {host!r} is not an IP address") from None
    if addr.version != 4:
        raise UserError(f"{what} {url!r}: only IPv4 addresses are supported")
    if not addr.is_loopback and not allow_any_interface:
        raise UserError(f"{what} {url!r}: {host} is not a loopback address "
                        "(pass --allow-any-interface to use other interfaces)")
    if mode != "udpin" and addr.is_unspecified:
        raise UserError(f"{what} {url!r}: cannot send to {host}")
    return mode, str(addr), port


def parse_udp_url(url: str, *, allow_any_interface: bool = False) -> UdpUrl:
    """``udpin:HOST:PORT`` / ``udpout:HOST:PORT`` -> :class:`UdpUrl`; UserError naming the URL."""
    return UdpUrl(*parse_link_url(url, allow_any_interface=allow_any_interface))


class UdpEndpoint:
    """One UDP socket speaking to the peer(s) of one link URL.

    A ``udpin`` endpoint answers the ``max_peers`` peers that most recently sent
    a frame its owner accepted (:meth:`add_peer`): a flood of datagrams from spoofed or ever-new source ports cannot
    grow the list (nor the traffic every broadcast sends) without bound.
    """

    def __init__(self, url: str | UdpUrl, *, allow_any_interface: bool = False, max_peers: int = MAX_PEERS) -> None:
        self.spec = url if isinstance(url, UdpUrl) else parse_udp_url(url, allow_any_interface=allow_any_interface)
        self.max_peers = max(1, int(max_peers))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.peers: list[tuple[str, int]] = []
        try:
            if self.spec.mode == "udpin":
                self.sock.bind((self.spec.host, self.spec.port))
            else:
                self.sock.bind(("127.0.0.1" if ipaddress.ip_address(self.spec.host).is_loopback else "0.0.0.0", 0))
                self.peers.append((self.spec.host, self.spec.port))
        except OSError as exc:
            self.sock.close()
            raise UserError(f"link {self.spec}: cannot bind: {exc.strerror or exc}") from None
        self.sock.setblocking(False)

    @property
    def url(self) -> str:
        """The URL with the real bound port (udpin) or the destination (udpout)."""
        if self.spec.mode == "udpin":
            return f"udpin:{self.spec.host}:{self.sock.getsockname()[1]}"
        return str(self.spec)

    @property
    def local_port(self) -> int:
        return self.sock.getsockname()[1]

    def fileno(self) -> int:
        return self.sock.fileno()

    def send(self, data: bytes) -> None:
        """Send one datagram to every known peer (udpin: those :meth:`add_peer` registered)."""
        for peer in self.peers:
            try:
                self.sock.sendto(data, peer)
            except (BlockingIOError, ConnectionRefusedError, OSError):
                pass  # UDP: a peer that is gone or a full buffer loses the datagram

    def send_to(self, data: bytes, peer: tuple[str, int]) -> None:
        try:
            self.sock.sendto(data, peer)
        except (BlockingIOError, ConnectionRefusedError, OSError):
            pass

    def recv(self) -> tuple[bytes, tuple[str, int]] | None:
        """One pending datagram and its sender, or None (non-blocking)."""
        try:
            data, addr = self.sock.recvfrom(MAX_DATAGRAM)
        except (BlockingIOError, ConnectionRefusedError, InterruptedError):
            return None
        return data, addr

    def add_peer(self, addr: tuple[str, int]) -> None:
        """Answer ``addr`` from now on (udpin; udpout keeps its one destination).

        Call it only once a datagram from ``addr`` held a frame that passed every
        check (CRC, signature, replay): :meth:`recv` registers nobody, so junk or
        unsigned datagrams from ever-new ports cannot evict a real peer.
        """
        if self.spec.mode != "udpin" or (self.peers and self.peers[-1] == addr):
            return
        if addr in self.peers:
            self.peers.remove(addr)
        self.peers.append(addr)  # most recent last
        del self.peers[:-self.max_peers]

    def wait(self, timeout_s: float) -> bool:
        """Whether a datagram is ready within ``timeout_s`` seconds."""
        r, _, _ = select.select([self.sock], [], [], max(0.0, timeout_s))
        return bool(r)

    def close(self) -> None:
        self.sock.close()
