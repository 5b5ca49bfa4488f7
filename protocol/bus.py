"""The message bus between agents: one interface, two implementations.

A bus carries opaque frames (MAVLink 2 bytes) on keys built by
:mod:`protocol.keys`. :class:`MemoryBus` (here) serves the in-process
simulator; :class:`protocol.zenoh_bus.ZenohBus` carries the same frames on the
same keys between processes and hosts. Both pass the contract suite in
``tests/test_bus_contract.py``.

Semantics both implementations keep:

* ``publish(key, frame)`` sends to every open subscription whose key
  expression matches ``key`` (Zenoh semantics for ``*`` and ``**``); frames
  from one bus arrive in the order it published them, across keys; nothing is
  dropped. Frames from different buses (processes) have no common order.
* ``subscribe(keyexpr)`` returns a :class:`Subscription`, a thread-safe queue
  of ``(key, frame)`` pairs; given several key expressions it receives each
  frame once, even where they overlap. Frames published before the subscription was
  matched are not delivered: publishers that must not lose their first frames
  call :meth:`Bus.wait_for_subscribers` first.
* ``close()`` (or leaving the ``with`` block) closes every subscription.
"""
from __future__ import annotations

from collections.abc import Sequence

import queue
import threading
from abc import ABC, abstractmethod
from time import monotonic
from typing import Callable

from protocol import keys

Received = tuple[str, bytes]
"""What a subscription yields: the concrete key and the frame."""


class BusTimeout(TimeoutError, queue.Empty):
    """Nothing arrived in time (both a ``TimeoutError`` and a ``queue.Empty``)."""


class BusClosed(RuntimeError):
    """The subscription or bus is closed and has nothing left to give."""


_CLOSED = object()  # queued by close() to wake blocked readers


class Subscription:
    """A thread-safe FIFO of ``(key, frame)`` pairs for one key expression.

    Producers (the bus, possibly on a foreign thread) call :meth:`_deliver`;
    consumers call :meth:`get` or :meth:`drain`. Closing wakes blocked readers;
    frames queued before the close can still be read, after which :meth:`get`
    raises :class:`BusClosed`.
    """

    def __init__(self, keyexpr: str | Sequence[str], on_close: Callable[[Subscription], None] | None = None):
        # Several key expressions may feed one queue, so that one agent can
        # wait on all of its inputs at once in arrival order.
        exprs = (keyexpr,) if isinstance(keyexpr, str) else tuple(keyexpr)
        if not exprs:
            raise ValueError("a subscription needs at least one key expression")
        self.keyexprs = tuple(keys.check_keyexpr(k) for k in exprs)
        self.keyexpr = self.keyexprs[0] if len(self.keyexprs) == 1 else "|".join(self.keyexprs)
        # SimpleQueue: C-implemented, so a Zenoh callback thread hands over a
        # frame in well under a microsecond.
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._closed = False
        self._exhausted = False  # a reader has reached the close marker
        self._on_close = on_close

    @property
    def closed(self) -> bool:
        return self._closed

    def matches(self, key: str) -> bool:
        """Whether a frame published on ``key`` reaches this subscription."""
        return any(keys.key_matches(k, key) for k in self.keyexprs)

    def _deliver(self, key: str, frame: bytes) -> None:
        if not self._closed:
            self._q.put((key, frame))

    def _hit_close_marker(self) -> BusClosed:
        self._exhausted = True
        self._q.put(_CLOSED)  # for any other blocked reader
        return BusClosed(f"subscription to {self.keyexpr!r} is closed")

    def get(self, timeout: float | None = None) -> Received:
        """The next ``(key, frame)``; block up to ``timeout`` s (None: forever).

        Raises :class:`BusTimeout` on timeout, :class:`BusClosed` once closed
        and empty.
        """
        if self._exhausted:
            raise BusClosed(f"subscription to {self.keyexpr!r} is closed")
        try:
            item = self._q.get(timeout=timeout) if timeout is None or timeout > 0 else self._q.get_nowait()
        except queue.Empty:
            raise BusTimeout(f"nothing on {self.keyexpr!r} within {timeout} s") from None
        if item is _CLOSED:
            raise self._hit_close_marker()
        return item

    def drain(self) -> list[Received]:
        """Everything queued now, oldest first, without blocking."""
        out: list[Received] = []
        if self._exhausted:
            return out
        get = self._q.get_nowait
        while True:
            try:
                item = get()
            except queue.Empty:
                return out
            if item is _CLOSED:
                self._hit_close_marker()
                return out
            out.append(item)

    def __len__(self) -> int:
        """Frames queued now (approximate while a producer is delivering)."""
        return 0 if self._exhausted else max(0, self._q.qsize() - self._closed)

    def close(self) -> None:
        """Stop receiving. Idempotent; wakes any blocked :meth:`get`."""
        if self._closed:
            return
        self._closed = True
        self._q.put(_CLOSED)
        if self._on_close is not None:
            self._on_close(self)

    def __enter__(self) -> Subscription:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else f"{len(self)} queued"
        return f"<Subscription {self.keyexpr!r} {state}>"


class Bus(ABC):
    """Publish/subscribe of frames on flysend keys (see the module docstring)."""

    @abstractmethod
    def publish(self, key: str, frame: bytes) -> None:
        """Send ``frame`` on the concrete ``key`` to every matching subscription."""

    @abstractmethod
    def subscribe(self, keyexpr: str | Sequence[str]) -> Subscription:
        """Receive every frame published from now on a key matching ``keyexpr``.

        A sequence of key expressions feeds one queue (arrival order kept).
        """

    @abstractmethod
    def wait_for_subscribers(self, key: str, count: int = 1, timeout: float = 10.0) -> None:
        """Block until ``count`` subscriptions match ``key``; :class:`BusTimeout` if not in time."""

    @abstractmethod
    def close(self) -> None:
        """Close every subscription and release the transport. Idempotent."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class MemoryBus(Bus):
    """A deterministic single-process bus.

    ``publish`` appends the frame to every matching subscription before it
    returns, in subscription order; there are no threads.
    """

    def __init__(self) -> None:
        self._subs: list[Subscription] = []
        self._lock = threading.Condition()
        self._closed = False

    def publish(self, key: str, frame: bytes) -> None:
        keys.check_key(key)
        frame = bytes(frame)
        with self._lock:
            if self._closed:
                raise BusClosed("publish on a closed MemoryBus")
            targets = [s for s in self._subs if s.matches(key)]
        for sub in targets:
            sub._deliver(key, frame)

    def subscribe(self, keyexpr: str | Sequence[str]) -> Subscription:
        sub = Subscription(keyexpr, on_close=self._forget)
        with self._lock:
            if self._closed:
                raise BusClosed("subscribe on a closed MemoryBus")
            self._subs.append(sub)
            self._lock.notify_all()
        return sub

    def _forget(self, sub: Subscription) -> None:
        with self._lock:
            if sub in self._subs:
                self._subs.remove(sub)

    def subscriber_count(self, key: str) -> int:
        """How many open subscriptions match ``key`` now."""
        keys.check_key(key)
        with self._lock:
            return sum(s.matches(key) for s in self._subs)

    def wait_for_subscribers(self, key: str, count: int = 1, timeout: float = 10.0) -> None:
        keys.check_key(key)
        deadline = monotonic() + timeout
        with self._lock:
            while True:
                if sum(s.matches(key) for s in self._subs) >= count:
                    return
                if self._closed:
                    raise BusClosed("wait_for_subscribers on a closed MemoryBus")
                left = deadline - monotonic()
                if left <= 0:
                    raise BusTimeout(f"fewer than {count} subscribers on {key!r} after {timeout} s")
                self._lock.wait(left)

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            subs, self._subs = self._subs, []
            self._lock.notify_all()
        for sub in subs:
            sub._on_close = None
            sub.close()
