"""The shared Zenoh configuration: safe loopback defaults, the same flags everywhere."""
from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys

import pytest

from protocol import keys
from protocol.errors import ConfigError, UserError
from protocol.zenoh_bus import ZenohBus, ZenohOpenError
from protocol.zenoh_config import (
    DEFAULT_CONNECT_TIMEOUT_S,
    ZenohEndpoint,
    add_zenoh_args,
    endpoint_from_args,
    free_tcp_port,
    tcp_endpoint,
)


def cfg(endpoint: ZenohEndpoint, path: str):
    return json.loads(endpoint.to_config().get_json(path))


def test_default_is_a_lonely_peer_that_listens_nowhere_and_never_scouts():
    e = ZenohEndpoint()
    assert (e.mode, e.listen, e.connect, e.gossip) == ("peer", (), (), False)
    assert cfg(e, "mode") == "peer"
    assert cfg(e, "listen/endpoints") == []  # not Zenoh's default tcp/[::]:0
    assert cfg(e, "scouting/multicast/enabled") is False
    assert cfg(e, "scouting/gossip/enabled") is False


def test_router_and_client_default_to_loopback_7447():
    assert ZenohEndpoint(mode="router").listen == ("tcp/127.0.0.1:7447",)
    assert ZenohEndpoint(mode="client").connect == ("tcp/127.0.0.1:7447",)
    c = ZenohEndpoint.client(9000)
    assert cfg(c, "mode") == "client" and cfg(c, "connect/endpoints") == ["tcp/127.0.0.1:9000"]
    assert cfg(c, "scouting/multicast/enabled") is False


def test_endpoints_reach_the_config():
    e = ZenohEndpoint(mode="peer", listen=("tcp/127.0.0.1:7001",), connect=("tcp/127.0.0.1:7002", "tcp/[::1]:7003"),
                      gossip=True)
    assert cfg(e, "listen/endpoints") == ["tcp/127.0.0.1:7001"]
    assert cfg(e, "connect/endpoints") == ["tcp/127.0.0.1:7002", "tcp/[::1]:7003"]
    assert cfg(e, "scouting/gossip/enabled") is True
    assert e.describe() == "peer listen tcp/127.0.0.1:7001 connect tcp/127.0.0.1:7002,tcp/[::1]:7003 gossip"
    assert tcp_endpoint(5, "::1") == "tcp/[::1]:5"


@pytest.mark.parametrize("listen", ["tcp/0.0.0.0:7447", "tcp/[::]:7447", "udp/0.0.0.0:1", "tcp/:7447"])
def test_listening_on_every_interface_needs_explicit_consent(listen):
    with pytest.raises(ConfigError, match="every network interface"):
        ZenohEndpoint(mode="router", listen=(listen,))
    e = ZenohEndpoint(mode="router", listen=(listen,), allow_all_interfaces=True)
    assert e.listen == (listen,)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(mode="server"), "--zenoh-mode"),
        (dict(mode="client", listen=("tcp/127.0.0.1:1",)), "does not listen"),
        (dict(listen=("127.0.0.1:7447",)), "<protocol>/<address>"),
        (dict(listen=("http/127.0.0.1:80",)), "unknown protocol"),
        (dict(listen=("tcp/127.0.0.1",)), "<host>:<port>"),
        (dict(listen=("tcp/127.0.0.1:70000",)), "out of range"),
        (dict(connect=("tcp/127.0.0.1:0",)), "out of range"),
        (dict(connect=("tcp/0.0.0.0:7447",)), "wildcard"),
        (dict(listen="tcp/127.0.0.1:7447"), "lists of endpoints"),
    ],
)
def test_bad_endpoints_are_config_errors_naming_the_flag(kw, match):
    with pytest.raises(ConfigError, match=match) as info:
        ZenohEndpoint(**kw)
    assert isinstance(info.value, UserError) and "\n" not in str(info.value)


def test_flags_round_trip():
    p = argparse.ArgumentParser()
    add_zenoh_args(p)
    # every command line retries its connections for DEFAULT_CONNECT_TIMEOUT_S (the library: Zenoh's own default)
    assert endpoint_from_args(p.parse_args([])) == ZenohEndpoint(connect_timeout_s=DEFAULT_CONNECT_TIMEOUT_S)
    assert endpoint_from_args(p.parse_args(["--zenoh-connect-timeout-s", "2.5"])).connect_timeout_s == 2.5
    ns = p.parse_args(["--zenoh-mode", "peer", "--zenoh-listen", "tcp/127.0.0.1:7001",
                       "--zenoh-connect", "tcp/127.0.0.1:7002", "--zenoh-connect", "tcp/127.0.0.1:7003",
                       "--zenoh-gossip"])
    assert endpoint_from_args(ns) == ZenohEndpoint(
        listen=("tcp/127.0.0.1:7001",), connect=("tcp/127.0.0.1:7002", "tcp/127.0.0.1:7003"), gossip=True,
        connect_timeout_s=DEFAULT_CONNECT_TIMEOUT_S)
    ns = p.parse_args(["--zenoh-mode", "router", "--zenoh-listen", "tcp/0.0.0.0:7447"])
    with pytest.raises(ConfigError):
        endpoint_from_args(ns)
    ns = p.parse_args(["--zenoh-mode", "router", "--zenoh-listen", "tcp/0.0.0.0:7447", "--zenoh-allow-all-interfaces"])
    assert endpoint_from_args(ns).listen == ("tcp/0.0.0.0:7447",)
    with pytest.raises(SystemExit):
        p.parse_args(["--zenoh-mode", "server"])
    q = argparse.ArgumentParser()
    add_zenoh_args(q, default_mode="client")
    assert endpoint_from_args(q.parse_args([])).connect == ("tcp/127.0.0.1:7447",)


def test_config_file_is_loaded_then_overridden(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "router", scouting: { multicast: { enabled: true } }, queries_default_timeout: 1234 }')
    e = ZenohEndpoint(mode="peer", config_file=str(f))
    assert cfg(e, "mode") == "peer" and cfg(e, "scouting/multicast/enabled") is False
    assert cfg(e, "queries_default_timeout") == 1234
    with pytest.raises(ConfigError, match="--zenoh-config"):
        ZenohEndpoint(config_file=str(tmp_path / "missing.json5")).to_config()


def test_free_tcp_port_is_bindable_on_loopback():
    port = free_tcp_port()
    assert 0 < port < 65536
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))


def test_a_client_without_a_router_is_a_user_error():
    with pytest.raises(ZenohOpenError, match="cannot open Zenoh session") as info:
        ZenohBus(ZenohEndpoint.client(free_tcp_port()))
    assert isinstance(info.value, UserError)


def test_a_client_started_before_its_router_connects_once_the_router_is_up(run_id):
    """docker-compose starts containers in any order: a client retries with backoff until the router listens."""
    import threading

    port = free_tcp_port()
    # Stand in for "no router yet" with a plain socket that takes the client's first attempt and drops it:
    # proof that the client was already trying before the router existed (no sleeps).
    stand_in = socket.create_server(("127.0.0.1", port))
    got: dict = {}

    def client() -> None:
        try:
            got["bus"] = ZenohBus(ZenohEndpoint.client(port, connect_timeout_s=20))
        except Exception as exc:  # reported below
            got["error"] = exc

    t = threading.Thread(target=client)
    t.start()
    stand_in.settimeout(20)
    conn, _ = stand_in.accept()
    conn.close()
    stand_in.close()
    with ZenohBus(ZenohEndpoint.router(port)) as router:
        t.join(30)
        assert not t.is_alive() and "error" not in got, got
        with got["bus"] as c:
            sub = router.subscribe(keys.all_keys(run_id))
            c.wait_for_subscribers(keys.tick_key(run_id), 1, 10)
            c.publish(keys.tick_key(run_id), b"late")
            assert sub.get(10) == (keys.tick_key(run_id), b"late")


def test_a_client_gives_up_after_its_connect_timeout_with_one_line():
    port = free_tcp_port()
    with pytest.raises(ZenohOpenError) as info:
        ZenohBus(ZenohEndpoint.client(port, connect_timeout_s=0.3))
    msg = str(info.value)
    assert "\n" not in msg and f"tcp/127.0.0.1:{port}" in msg and "within 0.3 s" in msg, msg
    for bad in (0, -1, float("inf"), "soon"):
        with pytest.raises(ConfigError, match="--zenoh-connect-timeout-s"):
            ZenohEndpoint.client(port, connect_timeout_s=bad)


def test_a_service_without_its_router_exits_with_one_line_after_the_timeout(tmp_path):
    port = free_tcp_port()
    done = subprocess.run([sys.executable, "-m", "services.commands.cli", "service", "clock",
                           "--config", "configs/terrain32.yaml", "--framework", "milp1", "--out", str(tmp_path),
                           "--zenoh-mode", "client", "--zenoh-connect", f"tcp/127.0.0.1:{port}",
                           "--zenoh-connect-timeout-s", "0.3"], capture_output=True, text=True, timeout=60)
    assert done.returncode != 0
    assert done.stderr.count("\n") == 1 and "within 0.3 s" in done.stderr and "Traceback" not in done.stderr, \
        done.stderr


def test_a_listening_peer_listens_on_loopback_only(run_id):
    port = free_tcp_port()
    with ZenohBus(ZenohEndpoint.peer_listening(port)) as a:
        links = []
        with ZenohBus(ZenohEndpoint.peer_connecting(port)) as b:
            sub = a.subscribe(keys.all_keys(run_id))
            b.wait_for_subscribers(keys.tick_key(run_id))
            b.publish(keys.tick_key(run_id), b"t")
            assert sub.get(5) == (keys.tick_key(run_id), b"t")
            links = [(str(link.src), str(link.dst)) for link in a.session.info.links()]
        assert links and all("127.0.0.1" in src and "127.0.0.1" in dst for src, dst in links)


def test_a_process_that_forgets_close_still_exits():
    # zenoh-python keeps a non-daemon thread per callback subscriber; the bus
    # closes itself at interpreter exit so the process does not hang.
    script = (
        "from protocol.zenoh_bus import ZenohBus\n"
        "from protocol.zenoh_config import ZenohEndpoint\n"
        "bus = ZenohBus(ZenohEndpoint())\n"
        "sub = bus.subscribe(['flysend/x/clock/tick', 'flysend/x/**'])\n"
        "one = bus.subscribe('flysend/x/clock/tick')\n"
        "bus.publish('flysend/x/clock/tick', b't')\n"
        "assert one.get(5) == ('flysend/x/clock/tick', b't')\n"
        "print('ok')\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=30)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "ok"
