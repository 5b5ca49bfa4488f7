"""One contract, every bus: MemoryBus, two Zenoh peers, and a Zenoh router with clients.

Each test gets a ``net``: ``net.pub`` is the bus that publishes and
``net.sub_bus()`` gives a bus that subscribes (the same MemoryBus; a new Zenoh
peer connecting to the publisher; a new Zenoh client of the router). Zenoh
runs on 127.0.0.1 on a free port; nothing waits with sleep.
"""
from __future__ import annotations

import queue
import random
import threading

import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import keys
from protocol.bus import Bus, BusClosed, BusTimeout, MemoryBus
from protocol.zenoh_bus import ZenohBus
from protocol.zenoh_config import ZenohEndpoint, free_tcp_port, tcp_endpoint

GET = 5.0  # generous per-frame timeout; a passing test never waits this long


class Net:
    def __init__(self, kind: str, port: int):
        self.kind = kind
        self._port = port
        self._buses: list[Bus] = []
        if kind == "memory":
            self.pub = self._keep(MemoryBus())
        elif kind == "zenoh-peer":
            # Gossip lets the peers that connect to this one also find each other.
            self.pub = self._keep(ZenohBus(ZenohEndpoint.peer_listening(port, gossip=True)))
        elif kind == "zenoh-router":
            self.router = self._keep(ZenohBus(ZenohEndpoint.router(port)))
            self.pub = self._keep(ZenohBus(ZenohEndpoint.client(port)))
        else:
            raise AssertionError(kind)

    def _keep(self, bus: Bus) -> Bus:
        self._buses.append(bus)
        return bus

    def sub_bus(self) -> Bus:
        if self.kind == "memory":
            return self.pub
        if self.kind == "zenoh-peer":
            # Listening too, so that gossip can connect the peers to each other.
            return self._keep(ZenohBus(ZenohEndpoint(
                mode="peer", listen=(tcp_endpoint(free_tcp_port()),),
                connect=(tcp_endpoint(self._port),), gossip=True,
            )))
        return self._keep(ZenohBus(ZenohEndpoint.client(self._port)))

    def pub_bus(self) -> Bus:
        """Another publishing bus (a second process, for Zenoh)."""
        return self.sub_bus()

    def close(self) -> None:
        for bus in reversed(self._buses):
            bus.close()


@pytest.fixture(params=["memory", "zenoh-peer", "zenoh-router"])
def net(request, free_port):
    n = Net(request.param, free_port)
    yield n
    n.close()


@pytest.fixture(params=["memory", "zenoh-peer"])
def net2(request, free_port):
    """The heavier tests: memory and peer-to-peer only."""
    n = Net(request.param, free_port)
    yield n
    n.close()


def receive(sub, n: int) -> list[tuple[str, bytes]]:
    return [sub.get(timeout=GET) for _ in range(n)]


def test_frames_out_equal_frames_in_up_to_mavlink_max(net, run_id):
    sub = net.sub_bus().subscribe(keys.cells_key(run_id, 1))
    key = keys.cells_key(run_id, 1)
    net.pub.wait_for_subscribers(key)
    rng = random.Random(7)
    frames = [rng.randbytes(n) for n in range(1, 281)] + [bytes(280), b"\xff" * 280, b"\xfd\x00"]
    for f in frames:
        net.pub.publish(key, f)
    assert receive(sub, len(frames)) == [(key, f) for f in frames]


def test_wildcards_match_like_zenoh(net, run_id):
    exprs = [
        keys.all_keys(run_id),
        keys.all_requests(run_id),
        keys.all_done(run_id),
        f"flysend/{run_id}/seeker/*/*",
        f"flysend/{run_id}/**/tx",
        keys.cells_key(run_id, 1),
    ]
    published = [
        keys.request_key(run_id, 0), keys.request_key(run_id, 12), keys.cells_key(run_id, 1),
        keys.cells_key(run_id, 2), keys.ack_key(run_id, 1), keys.tick_key(run_id),
        keys.done_key(run_id, 0), keys.done_key(run_id, 7), keys.vehicle_tx_key(run_id, 1),
        keys.vehicle_rx_key(run_id, 1), keys.sensor_key(run_id, 3),
        keys.request_key(run_id + "x", 0),  # another run: matches nothing here
    ]
    bus = net.sub_bus()
    subs = [bus.subscribe(e) for e in exprs]
    for k in published:
        n = sum(keys.key_matches(e, k) for e in exprs)
        if n:
            net.pub.wait_for_subscribers(k, count=n)
    # Everything goes out twice; one bus keeps publish order, so once a
    # subscription has the second round, a stray first-round frame would have
    # shown up in front of it.
    for rnd in (0, 1):
        for i, k in enumerate(published):
            net.pub.publish(k, bytes([rnd, i]))
    for e, sub in zip(exprs, subs):
        expected = [(k, bytes([rnd, i])) for rnd in (0, 1) for i, k in enumerate(published) if keys.key_matches(e, k)]
        assert expected, e
        assert receive(sub, len(expected)) == expected, e
        assert sub.drain() == []


def test_one_subscription_on_several_expressions_gets_each_frame_once(net, run_id):
    exprs = [keys.all_requests(run_id), keys.request_key(run_id, 1), keys.tick_key(run_id), keys.all_keys(run_id)]
    sub = net.sub_bus().subscribe(exprs)
    assert sub.keyexprs == tuple(exprs)
    published = [keys.request_key(run_id, 1), keys.tick_key(run_id), keys.request_key(run_id, 2),
                 keys.cells_key(run_id, 0), keys.request_key(run_id + "x", 1)]
    for k in published[:4]:
        net.pub.wait_for_subscribers(k)
    for i, k in enumerate(published * 3):
        net.pub.publish(k, i.to_bytes(2, "big"))
    expected = [(k, i.to_bytes(2, "big")) for i, k in enumerate(published * 3) if sub.matches(k)]
    assert len(expected) == 12
    assert receive(sub, len(expected)) == expected
    net.pub.publish(keys.tick_key(run_id), b"end")  # nothing doubled is still in flight
    assert sub.get(GET) == (keys.tick_key(run_id), b"end")
    assert sub.drain() == []
    with pytest.raises(ValueError):
        net.sub_bus().subscribe([])


def test_one_bus_keeps_publish_order_across_keys(net, run_id):
    sub = net.sub_bus().subscribe(keys.all_keys(run_id))
    ks = [keys.cells_key(run_id, s) for s in range(3)] + [keys.tick_key(run_id)]
    for k in ks:
        net.pub.wait_for_subscribers(k)
    rng = random.Random(3)
    sent = [(rng.choice(ks), i.to_bytes(4, "big")) for i in range(2000)]
    for k, f in sent:
        net.pub.publish(k, f)
    assert receive(sub, len(sent)) == sent


def test_each_publisher_keeps_its_order(net, run_id):
    sub = net.sub_bus().subscribe(f"flysend/{run_id}/seeker/*/cells")
    pubs = [net.pub, net.pub_bus()]
    k = [keys.cells_key(run_id, 0), keys.cells_key(run_id, 1)]
    for p, key in zip(pubs, k):
        p.wait_for_subscribers(key)
    n = 1500

    def send(p, key, tag):
        for i in range(n):
            p.publish(key, bytes([tag]) + i.to_bytes(4, "big"))

    threads = [threading.Thread(target=send, args=(p, key, t)) for t, (p, key) in enumerate(zip(pubs, k))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(GET)
    got = receive(sub, 2 * n)
    for tag in (0, 1):
        mine = [f for key, f in got if f[0] == tag]
        assert all(key == k[tag] for key, f in got if f[0] == tag)
        assert [int.from_bytes(f[1:], "big") for f in mine] == list(range(n))


def test_ten_thousand_frames_no_loss(net, run_id):
    key = keys.vehicle_tx_key(run_id, 1)
    sub = net.sub_bus().subscribe(key)
    net.pub.wait_for_subscribers(key)
    n = 10_000
    for i in range(n):
        net.pub.publish(key, i.to_bytes(4, "big") * 63 + b"\x01\x02\x03")  # 255 bytes
    got = receive(sub, n)
    assert [int.from_bytes(f[:4], "big") for _, f in got] == list(range(n))
    assert all(len(f) == 255 for _, f in got)
    assert sub.drain() == []


def test_closed_subscription_stops_receiving(net, run_id):
    key = keys.ack_key(run_id, 4)
    bus = net.sub_bus()
    gone, kept = bus.subscribe(key), bus.subscribe(keys.all_keys(run_id))
    net.pub.wait_for_subscribers(key, count=2)
    net.pub.publish(key, b"before")
    assert gone.get(GET) == (key, b"before")
    gone.close()
    gone.close()  # idempotent
    for i in range(50):
        net.pub.publish(key, bytes([i]))
    assert receive(kept, 51) == [(key, b"before")] + [(key, bytes([i])) for i in range(50)]
    assert gone.drain() == []
    with pytest.raises(BusClosed):
        gone.get(timeout=0)


def test_close_wakes_a_blocked_get(net, run_id):
    sub = net.sub_bus().subscribe(keys.tick_key(run_id))
    raised = []

    def reader():
        try:
            sub.get()
        except BusClosed as exc:
            raised.append(exc)

    t = threading.Thread(target=reader)
    t.start()
    sub.close()
    t.join(GET)
    assert not t.is_alive() and len(raised) == 1


def test_get_times_out_and_drain_returns_in_order(net, run_id):
    key = keys.sensor_key(run_id, 2)
    sub = net.sub_bus().subscribe(key)
    with pytest.raises(BusTimeout) as info:
        sub.get(timeout=0.05)
    assert isinstance(info.value, TimeoutError) and isinstance(info.value, queue.Empty)
    net.pub.wait_for_subscribers(key)
    for i in range(20):
        net.pub.publish(key, bytes([i]))
    first = sub.get(GET)  # wait for the stream, then take the rest at once
    rest = receive(sub, 19)
    assert [f for _, f in [first] + rest] == [bytes([i]) for i in range(20)]
    assert sub.drain() == []


def test_drain_takes_everything_queued(net2, run_id):
    key = keys.sensor_key(run_id, 5)
    sub = net2.sub_bus().subscribe(key)
    net2.pub.wait_for_subscribers(key)
    for i in range(30):
        net2.pub.publish(key, bytes([i]))
    net2.pub.publish(key, b"end")
    got = []
    while not got or got[-1][1] != b"end":
        got.append(sub.get(GET))
        got.extend(sub.drain())
    assert [f for _, f in got] == [bytes([i]) for i in range(30)] + [b"end"]


def test_wait_for_subscribers_times_out_without_one(net, run_id):
    with pytest.raises(BusTimeout):
        net.pub.wait_for_subscribers(keys.cells_key(run_id, 9), timeout=0.2)


def test_wait_for_subscribers_then_first_frame_arrives(net, run_id):
    key = keys.request_key(run_id, 3)
    sub = net.sub_bus().subscribe(keys.all_requests(run_id))
    net.pub.wait_for_subscribers(key, count=1, timeout=GET)
    net.pub.publish(key, b"first")
    assert sub.get(GET) == (key, b"first")


def test_wait_for_two_subscribers(net, run_id):
    key = keys.cells_key(run_id, 2)
    a = net.sub_bus().subscribe(key)
    with pytest.raises(BusTimeout):
        net.pub.wait_for_subscribers(key, count=2, timeout=0.3)
    b = net.sub_bus().subscribe(f"flysend/{run_id}/**")
    net.pub.wait_for_subscribers(key, count=2, timeout=GET)
    net.pub.publish(key, b"both")
    assert a.get(GET) == (key, b"both")
    assert b.get(GET) == (key, b"both")


def test_a_subscription_to_several_expressions_counts_once(net, run_id):
    key = keys.request_key(run_id, 1)
    net.sub_bus().subscribe([keys.all_requests(run_id), key, keys.all_keys(run_id)])
    net.pub.wait_for_subscribers(key, count=1, timeout=GET)
    with pytest.raises(BusTimeout):
        net.pub.wait_for_subscribers(key, count=2, timeout=0.3)


def test_wait_for_subscribers_wakes_when_one_appears(net2, run_id):
    key = keys.done_key(run_id, 1)
    bus = net2.sub_bus()
    errors, done = [], threading.Event()

    def waiter():
        try:
            net2.pub.wait_for_subscribers(key, timeout=GET)
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)
        done.set()

    t = threading.Thread(target=waiter)
    t.start()
    sub = bus.subscribe(keys.all_done(run_id))
    assert done.wait(GET) and not errors
    t.join(GET)
    net2.pub.publish(key, b"x")
    assert sub.get(GET) == (key, b"x")


def test_bad_keys_are_refused(net, run_id):
    with pytest.raises(ValueError):
        net.pub.publish(f"flysend/{run_id}/seeker/*/cells", b"x")
    with pytest.raises(ValueError):
        net.pub.publish(f"flysend/{run_id}//cells", b"x")
    with pytest.raises(ValueError):
        net.sub_bus().subscribe(f"flysend/{run_id}/seeker/1*")


def test_closing_the_bus_closes_its_subscriptions(free_port, run_id):
    for bus in (MemoryBus(), ZenohBus(ZenohEndpoint())):
        with bus:
            sub = bus.subscribe(keys.all_keys(run_id))
        with pytest.raises(BusClosed):
            sub.get(timeout=GET)
        with pytest.raises(BusClosed):
            bus.publish(keys.tick_key(run_id), b"x")
        bus.close()  # idempotent


def test_memory_bus_delivers_synchronously_in_subscription_order(run_id):
    bus = MemoryBus()
    a, b = bus.subscribe(keys.all_keys(run_id)), bus.subscribe(keys.tick_key(run_id))
    assert bus.subscriber_count(keys.tick_key(run_id)) == 2
    bus.publish(keys.tick_key(run_id), b"1")
    assert a.drain() == [(keys.tick_key(run_id), b"1")] and b.drain() == [(keys.tick_key(run_id), b"1")]
    b.close()
    assert bus.subscriber_count(keys.tick_key(run_id)) == 1
    bus.wait_for_subscribers(keys.tick_key(run_id), count=1, timeout=0)


# --- key expressions -------------------------------------------------------

chunk = st.sampled_from(["flysend", "r1", "seeker", "0", "12", "cells", "a", "b"])
pattern_chunk = st.one_of(chunk, st.just("*"), st.just("**"))


@settings(max_examples=400, deadline=None)
@given(st.lists(pattern_chunk, min_size=1, max_size=6), st.lists(chunk, min_size=1, max_size=6))
def test_key_matches_agrees_with_zenoh(pattern, key):
    expr = str(zenoh.KeyExpr.autocanonize("/".join(pattern)))
    concrete = "/".join(key)
    assert keys.key_matches(expr, concrete) == zenoh.KeyExpr(expr).intersects(zenoh.KeyExpr(concrete))


@settings(max_examples=200, deadline=None)
@given(st.lists(pattern_chunk, min_size=1, max_size=6))
def test_keyexpr_validation_agrees_with_zenoh(pattern):
    expr = "/".join(pattern)
    try:
        zenoh.KeyExpr(expr)
    except zenoh.ZError:
        with pytest.raises(ValueError):
            keys.check_keyexpr(expr)
    else:
        assert keys.check_keyexpr(expr) == expr


@settings(max_examples=200, deadline=None)
@given(
    st.from_regex(r"[abcXYZ019][abcXYZ019_-]{0,11}", fullmatch=True),
    st.integers(0, 2**16),
    st.sampled_from(["request", "cells", "ack", "done", "tx", "rx", "sensor", "tick"]),
)
def test_parse_key_inverts_the_builders(run, ident, kind):
    build = {
        "request": keys.request_key, "cells": keys.cells_key, "ack": keys.ack_key,
        "done": keys.done_key, "tx": keys.vehicle_tx_key, "rx": keys.vehicle_rx_key,
        "sensor": keys.sensor_key,
    }
    key = keys.tick_key(run) if kind == "tick" else build[kind](run, ident)
    assert keys.parse_key(key) == (kind, None if kind == "tick" else ident)
    assert keys.run_of(key) == run
    assert keys.key_matches(keys.all_keys(run), key)
    zenoh.KeyExpr(key)  # a valid Zenoh key


def test_hand_checked_keys():
    assert keys.cells_key("demo", 2) == "flysend/demo/seeker/2/cells"
    assert keys.done_key("demo", 0) == "flysend/demo/clock/done/0"
    assert keys.parse_key("flysend/demo/clock/tick") == ("tick", None)
    assert keys.key_matches("flysend/demo/**", "flysend/demo")  # ** may be empty
    assert not keys.key_matches("flysend/demo/*", "flysend/demo")
    assert not keys.key_matches("flysend/demo/seeker/*/cells", "flysend/demo/seeker/1/ack")
    for bad in ["demo run", "a/b", "", "ü", "x*"]:
        with pytest.raises(ValueError):
            keys.run_prefix(bad)
    for bad in ["flysend/demo/seeker/x/cells", "flysend/demo/seeker/1", "other/demo/clock/tick", "flysend/demo/clock/tick/1"]:
        with pytest.raises(ValueError):
            keys.parse_key(bad)
    with pytest.raises(ValueError):
        keys.cells_key("demo", -1)
    assert keys.token_of(keys.subscription_token_key("abc-1", "flysend/demo/**")) == "abc-1"
