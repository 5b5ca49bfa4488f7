"""The one place every flysend process builds its ``zenoh.Config``.

Defaults are safe for one machine: peer mode, multicast scouting off, explicit
``tcp/127.0.0.1:PORT`` endpoints, and a refusal to listen on every interface
(``0.0.0.0``, ``[::]``) unless that is asked for explicitly. Zenoh's own
defaults would listen on ``tcp/[::]:0`` and scout by multicast.

Topologies:

* **peer**: one process listens on ``tcp/127.0.0.1:PORT``, the others connect
  to it. With gossip off, two peers that both connect to a third do not hear
  each other, so either connect every pair, turn ``gossip`` on, or use a router.
* **client** + **router**: every process is a client connecting to one router;
  a Python session in router mode stands in for ``zenohd``. Use this across
  hosts (the router then listens on a host address, never all interfaces by
  default).

Every command line gets the same flags from :func:`add_zenoh_args` and turns
them into a :class:`ZenohEndpoint` with :func:`endpoint_from_args`.

Across hosts, ``--zenoh-tls-dir`` switches every link to mutual TLS with the
process's own certificate, and a router's ``--zenoh-acl`` loads access-control
rules (:mod:`protocol.zenoh_security`, docs/security.md).
"""
from __future__ import annotations

import argparse
import json
import re
import socket
from dataclasses import dataclass

from protocol.errors import ConfigError

ZENOH_VERSION = "1.10.2"
"""The one Zenoh version of the project: the router image of docker-compose.yml
(``eclipse/zenoh:<this>``), the eclipse-zenoh the flysend image installs (build arg) and
pyproject's pin all derive from or are checked against it (tests/test_compose.py)."""

MODES = ("peer", "client", "router")
DEFAULT_ROUTER_PORT = 7447
DEFAULT_CONNECT_TIMEOUT_S = 30.0
"""How long a process that connects (client, or peer with ``--zenoh-connect``) keeps retrying
before it gives up: long enough for a router or a listening peer that starts after it (a
container scheduled first, a process started in parallel), short enough to fail clearly."""
CONNECT_RETRY = {"period_init_ms": 50, "period_max_ms": 500, "period_increase_factor": 2}
"""Zenoh's connection retry while :data:`DEFAULT_CONNECT_TIMEOUT_S` runs: 50 ms, 100 ms, ... 500 ms."""
_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream")
_ANY_HOSTS = {"0.0.0.0", "[::]", "::", "*", ""}
_HOSTPORT = re.compile(r"(?P<host>\[[0-9A-Fa-f:.]*\]|[^:\[\]/]*):(?P<port>\d+)\Z")


def tcp_endpoint(port: int, host: str = "127.0.0.1") -> str:
    """``tcp/<host>:<port>`` (IPv6 hosts get brackets)."""
    if ":" in host and not host.startswith("["):
        host = f"[{host}]"
    return f"tcp/{host}:{int(port)}"


def tls_endpoint(port: int, host: str = "127.0.0.1") -> str:
    """``tls/<host>:<port>`` (IPv6 hosts get brackets)."""
    return "tls/" + tcp_endpoint(port, host).split("/", 1)[1]


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (bind to port 0)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _check_endpoint(endpoint: str, *, listen: bool, allow_all_interfaces: bool) -> str:
    what = "--zenoh-listen" if listen else "--zenoh-connect"
    if not isinstance(endpoint, str) or "/" not in endpoint:
        raise ConfigError(f"{what} {endpoint!r}: expected <protocol>/<address>, e.g. tcp/127.0.0.1:7447")
    proto, address = endpoint.split("/", 1)
    address = address.split("?", 1)[0].split("#", 1)[0]
    if proto not in _PROTOCOLS:
        raise ConfigError(f"{what} {endpoint!r}: unknown protocol {proto!r} (one of {', '.join(_PROTOCOLS)})")
    if proto == "unixsock-stream":
        if not address:
            raise ConfigError(f"{what} {endpoint!r}: missing socket path")
        return endpoint
    m = _HOSTPORT.match(address)
    if not m:
        raise ConfigError(f"{what} {endpoint!r}: expected <host>:<port>")
    host, port = m.group("host"), int(m.group("port"))
    if port > 65535 or (port == 0 and not listen):
        raise ConfigError(f"{what} {endpoint!r}: port {port} out of range")
    if host in _ANY_HOSTS:
        if not listen:
            raise ConfigError(f"{what} {endpoint!r}: cannot connect to the wildcard address {host!r}")
        if not allow_all_interfaces:
            raise ConfigError(
                f"{what} {endpoint!r} would listen on every network interface; "
                "give a specific address (e.g. tcp/127.0.0.1:7447) or allow it explicitly "
                "(--zenoh-allow-all-interfaces)"
            )
    return endpoint


@dataclass(frozen=True)
class ZenohEndpoint:
    """How one process joins the Zenoh network.

    ``listen`` and ``connect`` are Zenoh endpoints (``tcp/127.0.0.1:7447``).
    A router with no ``listen`` listens on ``tcp/127.0.0.1:7447``; a client
    with no ``connect`` connects there. A peer with neither is alone (useful
    for a single process). ``config_file`` (a Zenoh JSON5 file, e.g. for TLS or
    authentication) is loaded first and then overridden by the fields here.

    ``tls_dir`` (certificates of :mod:`protocol.certs`) turns on mutual TLS as
    identity ``tls_name`` (default ``router`` for a router; required
    otherwise): only ``tls/`` endpoints are then accepted, and the defaults
    become ``tls/127.0.0.1:7447``. ``acl_file`` (a router only) holds the
    access-control rules (``python -m protocol.zenoh_security acl``).

    ``connect_timeout_s``: keep retrying ``connect`` with backoff
    (:data:`CONNECT_RETRY`) for this long, then fail (:class:`protocol.zenoh_bus.ZenohOpenError`,
    one line naming the endpoints). None (the library default): Zenoh's own behaviour, a
    client fails at once. Every command line defaults to :data:`DEFAULT_CONNECT_TIMEOUT_S`,
    so a process started before its router or listening peer waits for it.
    """

    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    gossip: bool = False
    allow_all_interfaces: bool = False
    config_file: str | None = None
    tls_dir: str | None = None
    tls_name: str | None = None
    acl_file: str | None = None
    connect_timeout_s: float | None = None

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"--zenoh-mode {self.mode!r}: expected one of {', '.join(MODES)}")
        if isinstance(self.listen, str) or isinstance(self.connect, str):
            raise ConfigError("zenoh listen/connect must be lists of endpoints, not one string")
        listen = tuple(self.listen)
        connect = tuple(self.connect)
        tls = self.tls_dir is not None
        default = tls_endpoint(DEFAULT_ROUTER_PORT) if tls else tcp_endpoint(DEFAULT_ROUTER_PORT)
        if self.mode == "client":
            if listen:
                raise ConfigError("--zenoh-listen: a client does not listen; use peer or router mode")
            if not connect:
                connect = (default,)
        if self.mode == "router" and not listen:
            listen = (default,)
        for e in listen:
            _check_endpoint(e, listen=True, allow_all_interfaces=self.allow_all_interfaces)
        for e in connect:
            _check_endpoint(e, listen=False, allow_all_interfaces=self.allow_all_interfaces)
        if tls:
            for flag, eps in (("--zenoh-listen", listen), ("--zenoh-connect", connect)):
                for e in eps:
                    if not e.startswith("tls/"):
                        raise ConfigError(f"{flag} {e!r}: with --zenoh-tls-dir every endpoint must be tls/<host>:<port>")
            if self.tls_name is None:
                if self.mode != "router":
                    raise ConfigError("--zenoh-tls-dir needs --zenoh-tls-name (the certificate to present, "
                                      "e.g. seeker1, supporter, clock)")
                object.__setattr__(self, "tls_name", "router")
        elif self.tls_name is not None:
            raise ConfigError("--zenoh-tls-name needs --zenoh-tls-dir (where the certificates are)")
        if self.acl_file is not None and self.mode != "router":
            raise ConfigError("--zenoh-acl: access-control rules are enforced by the router; use --zenoh-mode router")
        if self.connect_timeout_s is not None:
            try:
                timeout = float(self.connect_timeout_s)
            except (TypeError, ValueError):
                raise ConfigError(f"--zenoh-connect-timeout-s {self.connect_timeout_s!r}: "
                                  "expected a number of seconds") from None
            if not 0 < timeout < float("inf"):
                raise ConfigError(f"--zenoh-connect-timeout-s {self.connect_timeout_s!r}: "
                                  "must be a positive finite number")
            object.__setattr__(self, "connect_timeout_s", timeout)
        object.__setattr__(self, "listen", listen)
        object.__setattr__(self, "connect", connect)
        object.__setattr__(self, "gossip", bool(self.gossip))

    @classmethod
    def tls_router(cls, port: int, tls_dir: str, **kw) -> ZenohEndpoint:
        """A mutual-TLS router listening on loopback ``port`` (add ``acl_file=…`` for access control)."""
        return cls(mode="router", listen=(tls_endpoint(port),), tls_dir=str(tls_dir), **kw)

    @classmethod
    def tls_client(cls, port: int, tls_dir: str, name: str, **kw) -> ZenohEndpoint:
        """A client of the loopback mutual-TLS router on ``port``, presenting certificate ``name``."""
        return cls(mode="client", connect=(tls_endpoint(port),), tls_dir=str(tls_dir), tls_name=name, **kw)

    @classmethod
    def peer_listening(cls, port: int, **kw) -> ZenohEndpoint:
        """A loopback peer listening on ``port``."""
        return cls(mode="peer", listen=(tcp_endpoint(port),), **kw)

    @classmethod
    def peer_connecting(cls, port: int, **kw) -> ZenohEndpoint:
        """A loopback peer connecting to a peer or router on ``port``."""
        return cls(mode="peer", connect=(tcp_endpoint(port),), **kw)

    @classmethod
    def router(cls, port: int = DEFAULT_ROUTER_PORT, **kw) -> ZenohEndpoint:
        """A router listening on loopback ``port``."""
        return cls(mode="router", listen=(tcp_endpoint(port),), **kw)

    @classmethod
    def client(cls, port: int = DEFAULT_ROUTER_PORT, **kw) -> ZenohEndpoint:
        """A client of the loopback router on ``port``."""
        return cls(mode="client", connect=(tcp_endpoint(port),), **kw)

    def config_items(self) -> dict[str, object]:
        """The Zenoh config entries this endpoint sets (path -> JSON value).

        With TLS this checks that the certificate files exist; with an ACL it
        reads the rules file (both raise :class:`ConfigError`).
        """
        items: dict[str, object] = {
            "mode": self.mode,
            "scouting/multicast/enabled": False,
            # Without multicast there is nothing to wait for; Zenoh's default
            # delay makes opening a router take 0.5 s.
            "scouting/delay": 0,
            "scouting/gossip/enabled": self.gossip,
            "listen/endpoints": list(self.listen),
            "connect/endpoints": list(self.connect),
        }
        if self.connect and self.connect_timeout_s is not None:
            # Retry with backoff until connected, for at most connect_timeout_s; then zenoh.open
            # fails (ZenohBus turns that into one line naming the endpoints). Without this a
            # client gives up at once and a peer opens alone and stays alone.
            items["connect/timeout_ms"] = int(round(self.connect_timeout_s * 1000))
            items["connect/exit_on_failure"] = True
            items["connect/retry"] = dict(CONNECT_RETRY)
        if self.tls_dir is not None or self.acl_file is not None:
            from protocol import zenoh_security

            if self.tls_dir is not None:
                items.update(zenoh_security.tls_items(self.tls_dir, self.tls_name, listens=self.mode != "client"))
            if self.acl_file is not None:
                items["access_control"] = zenoh_security.load_acl(self.acl_file)
        return items

    def to_config(self):
        """A fresh ``zenoh.Config`` for this endpoint."""
        import zenoh

        if self.config_file:
            try:
                config = zenoh.Config.from_file(self.config_file)
            except Exception as exc:  # zenoh raises its own ZError for IO and syntax
                reason = (str(exc).split(" at /", 1)[0].strip().splitlines() or [type(exc).__name__])[0]
                raise ConfigError(f"--zenoh-config {self.config_file}: {reason}") from exc
        else:
            config = zenoh.Config()
        for path, value in self.config_items().items():
            config.insert_json5(path, json.dumps(value))
        return config

    def describe(self) -> str:
        """One line for logs: mode and endpoints."""
        parts = [self.mode]
        if self.listen:
            parts.append("listen " + ",".join(self.listen))
        if self.connect:
            parts.append("connect " + ",".join(self.connect))
        if self.gossip:
            parts.append("gossip")
        if self.tls_dir is not None:
            parts.append(f"mtls as {self.tls_name}")
        if self.acl_file is not None:
            parts.append(f"acl {self.acl_file}")
        return " ".join(parts)


def add_zenoh_args(parser: argparse.ArgumentParser, *, default_mode: str = "peer") -> None:
    """Add the shared ``--zenoh-*`` flags to ``parser``."""
    g = parser.add_argument_group("zenoh", "how this process joins the Zenoh bus")
    g.add_argument("--zenoh-mode", choices=MODES, default=default_mode,
                   help=f"session mode (default {default_mode})")
    g.add_argument("--zenoh-listen", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("--zenoh-connect", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("--zenoh-connect-timeout-s", type=float, default=DEFAULT_CONNECT_TIMEOUT_S, metavar="S",
                   help="keep retrying --zenoh-connect (with backoff) for S seconds before failing "
                        "(default %(default)g)")
    g.add_argument("--zenoh-gossip", action="store_true",
                   help="let peers discover each other through the peers they connect to")
    g.add_argument("--zenoh-allow-all-interfaces", action="store_true",
                   help="allow listening on 0.0.0.0 / [::] (every network interface)")
    g.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="Zenoh JSON5 config file loaded first (TLS, auth); the flags above override it")
    g.add_argument("--zenoh-tls-dir", default=None, metavar="DIR",
                   help="mutual TLS on every link with the certificates in DIR (python -m protocol.certs); "
                        "endpoints must then be tls/HOST:PORT")
    g.add_argument("--zenoh-tls-name", default=None, metavar="NAME",
                   help="which certificate of --zenoh-tls-dir to present: clock, supporter, seeker<k> "
                        "(default for a router: router)")
    g.add_argument("--zenoh-acl", default=None, metavar="FILE",
                   help="router only: access-control rules (python -m protocol.zenoh_security acl)")


def endpoint_from_args(ns: argparse.Namespace, *, tls_name: str | None = None) -> ZenohEndpoint:
    """The :class:`ZenohEndpoint` described by the flags of :func:`add_zenoh_args`.

    ``tls_name``: the certificate name to use with ``--zenoh-tls-dir`` when
    ``--zenoh-tls-name`` is not given (a service knows who it is).
    """
    tls_dir = getattr(ns, "zenoh_tls_dir", None)
    name = getattr(ns, "zenoh_tls_name", None) or (tls_name if tls_dir is not None else None)
    return ZenohEndpoint(
        mode=ns.zenoh_mode,
        listen=tuple(ns.zenoh_listen or ()),
        connect=tuple(ns.zenoh_connect or ()),
        gossip=ns.zenoh_gossip,
        allow_all_interfaces=ns.zenoh_allow_all_interfaces,
        config_file=ns.zenoh_config,
        tls_dir=tls_dir,
        tls_name=name,
        acl_file=getattr(ns, "zenoh_acl", None),
        connect_timeout_s=getattr(ns, "zenoh_connect_timeout_s", None),
    )
