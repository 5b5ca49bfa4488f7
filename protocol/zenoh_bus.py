"""The bus over Eclipse Zenoh (eclipse-zenoh 1.x): same frames, same keys as :class:`MemoryBus`.

Publishers are declared once per key and cached, RELIABLE with congestion
control BLOCK: map data must never be dropped silently, so a slow subscriber
slows the publisher down instead. Zenoh calls subscription callbacks on its own
threads; they only append to the :class:`~protocol.bus.Subscription` queue.

Counting subscribers: a Zenoh publisher's matching status only says whether
*some* subscriber matches. So that a publisher can wait for ``count`` of them,
every subscription made through a :class:`ZenohBus` also declares a liveliness
token ``flysend_bus/sub/<token>/<keyexpr>`` (see :mod:`protocol.keys`), and
:meth:`ZenohBus.wait_for_subscribers` counts the subscriptions whose tokens intersect
the key (a subscription to several expressions counts once).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import heapq
import itertools
import re
import threading
import uuid

import zenoh

from protocol import keys
from protocol.bus import Bus, BusClosed, BusTimeout, Subscription
from protocol.errors import UserError
from protocol.zenoh_config import ZenohEndpoint


def _one_line(exc: Exception) -> str:
    # Zenoh appends " at <rust source path>" to its messages; users need only the reason.
    return str(exc).split(" at /", 1)[0].strip().splitlines()[0] if str(exc).strip() else type(exc).__name__


_OPEN: set[ZenohBus] = set()  # strong refs: an unclosed bus stays reachable for the exit hook


def _close_open_buses() -> None:
    for bus in list(_OPEN):
        bus.close()


# zenoh-python runs Python callbacks on a non-daemon thread that lives until
# the subscriber is undeclared, so a process that forgets close() would hang at
# exit (eclipse-zenoh/zenoh-python#434). threading's own exit hooks run before
# non-daemon threads are joined; plain atexit runs too late.
getattr(threading, "_register_atexit", lambda f: None)(_close_open_buses)


_NAME_RE = re.compile(r"[A-Za-z0-9_]+\Z")
_NAME_SEP = "-n-"
"""A named bus's token ids are ``<name>-n-<random>-<seq>``; an unnamed one's ``<random>-<seq>``."""


def token_owner(token_id: str) -> str | None:
    """The bus name inside a subscription token id (None: an unnamed bus)."""
    name, sep, _ = token_id.partition(_NAME_SEP)
    return name if sep else None


class ZenohOpenError(UserError):
    """The Zenoh session could not be opened (e.g. no router at the connect endpoint)."""


class ZenohBus(Bus):
    """A :class:`~protocol.bus.Bus` on one Zenoh session.

    ``ZenohBus(ZenohEndpoint.peer_listening(port))`` and
    ``ZenohBus(ZenohEndpoint.peer_connecting(port))`` make two loopback peers;
    use it as a context manager so the session is closed.
    """

    def __init__(self, endpoint: ZenohEndpoint | None = None, *, config: zenoh.Config | None = None,
                 name: str | None = None):
        self.endpoint = endpoint if endpoint is not None else ZenohEndpoint()
        if name is not None and not _NAME_RE.match(name):
            raise ValueError(f"bus name {name!r} must match [A-Za-z0-9_]+")
        self.name = name
        """Who holds this session (``clock``, ``supporter``, ``seekerK``): every subscription
        token carries it, so :meth:`wait_for_subscribers` can wait for named consumers."""
        try:
            self._session = zenoh.open(config if config is not None else self.endpoint.to_config())
        except zenoh.ZError as exc:
            reason = _one_line(exc)
            e = self.endpoint
            if e.connect_timeout_s is not None and "Unable to connect" in reason:
                raise ZenohOpenError(
                    f"cannot open Zenoh session ({e.describe()}): nothing answered at {', '.join(e.connect)} "
                    f"within {e.connect_timeout_s:g} s (retried with backoff); is the router running?"
                ) from exc
            raise ZenohOpenError(f"cannot open Zenoh session ({e.describe()}): {reason}") from exc
        self._lock = threading.Lock()
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._subs: dict[Subscription, list[tuple[object, object]]] = {}
        self._token_base = (f"{name}{_NAME_SEP}" if name else "") + uuid.uuid4().hex[:16]
        self._token_seq = itertools.count()
        # Ids of closed subscriptions, reused (smallest first): Zenoh keeps routing state for every
        # distinct key expression a session ever declared, in every session of the mesh, so a fresh
        # token key per subscription grew each process by ~2.8 MB per run of 21 sessions (see
        # docs/security.md, "Memory over many runs"). Reused ids keep the set of keys bounded.
        self._free_token_ids: list[int] = []
        self.reuse_token_ids = True
        """False: a fresh id per subscription, as before (``flysend bench-load --fresh-token-ids``
        shows the growth that caused)."""
        self._token_ids: dict[Subscription, int] = {}
        self._closed = False
        _OPEN.add(self)

    @property
    def session(self) -> zenoh.Session:
        """The underlying session (for diagnostics; do not close it directly)."""
        return self._session

    def _publisher(self, key: str) -> zenoh.Publisher:
        pub = self._pubs.get(key)
        if pub is None:
            keys.check_key(key)
            with self._lock:
                if self._closed:
                    raise BusClosed("publish on a closed ZenohBus")
                pub = self._pubs.get(key)
                if pub is None:
                    pub = self._session.declare_publisher(
                        key,
                        congestion_control=zenoh.CongestionControl.BLOCK,
                        reliability=zenoh.Reliability.RELIABLE,
                    )
                    self._pubs[key] = pub
        return pub

    def release(self, prefix: str) -> int:
        """Undeclare the cached publishers of keys under ``prefix`` (a finished run's ``flysend/<run>/``).

        A long-lived session that serves run after run would otherwise keep every
        run's publishers declared, in this process and in its peers' routing tables.
        Returns how many were released.
        """
        with self._lock:
            gone = [k for k in self._pubs if k.startswith(prefix)]
            pubs = [self._pubs.pop(k) for k in gone]
        for pub in pubs:
            try:
                pub.undeclare()
            except zenoh.ZError:
                pass
        return len(pubs)

    def publish(self, key: str, frame: bytes) -> None:
        if self._closed:
            raise BusClosed("publish on a closed ZenohBus")
        self._publisher(key).put(bytes(frame))

    def subscribe(self, keyexpr: str | Sequence[str]) -> Subscription:
        sub = Subscription(keyexpr, on_close=self._unsubscribe)
        deliver = sub._deliver

        def on_sample(sample: zenoh.Sample) -> None:
            deliver(str(sample.key_expr), sample.payload.to_bytes())

        def on_sample_unless_earlier(earlier: tuple[str, ...]):
            # Overlapping expressions (``a/*`` and ``a/b``) are two Zenoh
            # subscribers; deliver each frame once, like MemoryBus does.
            def cb(sample: zenoh.Sample) -> None:
                key = str(sample.key_expr)
                if not any(keys.key_matches(e, key) for e in earlier):
                    deliver(key, sample.payload.to_bytes())
            return cb

        with self._lock:
            if self._closed:
                raise BusClosed("subscribe on a closed ZenohBus")
            entries = []
            # One id for all expressions of this subscription: it counts once.
            reuse = self._free_token_ids and self.reuse_token_ids
            n = heapq.heappop(self._free_token_ids) if reuse else next(self._token_seq)
            self._token_ids[sub] = n
            token_id = f"{self._token_base}-{n}"
            for i, expr in enumerate(sub.keyexprs):
                earlier = tuple(e for e in sub.keyexprs[:i] if zenoh.KeyExpr(e).intersects(zenoh.KeyExpr(expr)))
                cb = on_sample_unless_earlier(earlier) if earlier else on_sample
                # zenoh-python runs each subscriber's callback on its own Python
                # thread (indirect), which loses the order between the
                # expressions of one subscription. With several expressions the
                # callback runs on the Zenoh thread that received the sample
                # instead (it only enqueues): ordered, but ~2x slower.
                handler = zenoh.handlers.Callback(cb, indirect=len(sub.keyexprs) == 1)
                zsub = self._session.declare_subscriber(expr, handler)
                # Declared after the subscriber, so whoever sees the token can already reach it.
                token = self._session.liveliness().declare_token(keys.subscription_token_key(token_id, expr))
                entries.append((zsub, token))
            self._subs[sub] = entries
        return sub

    def _unsubscribe(self, sub: Subscription) -> None:
        with self._lock:
            entries = self._subs.pop(sub, None)
        for zsub, token in entries or ():
            try:
                token.undeclare()
                zsub.undeclare()
            except zenoh.ZError:
                pass  # the session is already closed; nothing left to undeclare
        with self._lock:
            n = self._token_ids.pop(sub, None)
            if n is not None:  # free only once undeclared: a live id is never declared twice
                heapq.heappush(self._free_token_ids, n)

    def wait_for_subscribers(self, key: str, count: int = 1, timeout: float = 10.0, *,
                             names: Mapping[str, int] | None = None) -> None:
        """Block until ``count`` subscriptions (in any process, this one included) match ``key``.

        ``count == 1`` uses only the publisher's matching status, so any Zenoh
        subscriber counts; larger counts also need that many flysend
        subscription tokens. ``names`` ({bus name: subscriptions}) instead waits
        for the subscriptions of the named buses (see ``ZenohBus(name=...)``):
        subscribers of other sessions — a foreign process listening on
        ``flysend/**`` — neither count nor stand in for a missing one.
        Raises :class:`~protocol.bus.BusTimeout`.
        """
        if names is not None:
            names = {n: int(c) for n, c in names.items() if int(c) > 0}
            if not names:
                return
        elif count <= 0:
            return
        pub = self._publisher(key)
        cond = threading.Condition()
        state = {"matching": False}
        tokens: set[str] = set()

        def on_matching(status: zenoh.MatchingStatus) -> None:
            with cond:
                state["matching"] = status.matching
                cond.notify_all()

        def on_token(sample: zenoh.Sample) -> None:
            with cond:
                name = str(sample.key_expr)
                if sample.kind == zenoh.SampleKind.PUT:
                    tokens.add(name)
                else:
                    tokens.discard(name)
                cond.notify_all()

        def seen() -> dict[str | None, int]:
            out: dict[str | None, int] = {}
            for tid in {keys.token_of(t) for t in tokens}:
                owner = token_owner(tid)
                out[owner] = out.get(owner, 0) + 1
            return out

        def ready() -> bool:
            if self._closed:
                return True
            if not state["matching"]:
                return False
            if names is not None:
                have = seen()
                return all(have.get(n, 0) >= c for n, c in names.items())
            return count == 1 or sum(seen().values()) >= count

        listener = pub.declare_matching_listener(on_matching)
        token_sub = None
        try:
            if count > 1 or names is not None:
                token_sub = self._session.liveliness().declare_subscriber(
                    keys.subscription_token_query(key), on_token, history=True
                )
            with cond:
                state["matching"] = state["matching"] or pub.matching_status.matching
                ok = cond.wait_for(ready, timeout)
                have = seen()
        finally:
            listener.undeclare()
            if token_sub is not None:
                token_sub.undeclare()
        if self._closed:
            raise BusClosed("wait_for_subscribers on a closed ZenohBus")
        if not ok:
            if names is not None:
                missing = ", ".join(f"{n}" + (f" x{c - have.get(n, 0)}" if c - have.get(n, 0) > 1 else "")
                                    for n, c in names.items() if have.get(n, 0) < c)
                raise BusTimeout(f"no subscription of {missing} on {key!r} after {timeout} s")
            raise BusTimeout(
                f"fewer than {count} subscribers on {key!r} after {timeout} s "
                f"(matching={state['matching']}, flysend subscriptions seen={sum(have.values())})"
            )

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            subs = list(self._subs)
            pubs, self._pubs = list(self._pubs.values()), {}
        _OPEN.discard(self)
        for sub in subs:
            sub.close()
        for pub in pubs:
            try:
                pub.undeclare()
            except zenoh.ZError:
                pass
        self._session.close()
