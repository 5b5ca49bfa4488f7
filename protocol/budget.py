"""The supporter's bandwidth gate: at most B bits of map data per period T.

The paper (Section III-B) lets the supporter send at most ``B / b0`` cells per
communication instance, every ``T`` steps, where one cell ``(o, x, y)`` costs
``b0`` bits; eq. (15) shares that ``B`` among all seekers. :class:`BudgetGate`
enforces it on the wire: it wraps the supporter's :class:`~protocol.bus.Bus`
and refuses, whole, any map-cell frame that would push the period's total
(over all seekers) above ``B``. It never truncates a frame and never drops one
silently: a refusal raises :class:`BudgetExceeded` to the caller.

Besides the paper's bits (cells x b0) it counts the real wire bytes
(``len(frame)``: MAVLink header, payload, CRC and signature) per key.
"""
from __future__ import annotations

import threading
from collections import defaultdict
from typing import Callable

from protocol import keys
from protocol.bus import Bus, Subscription
from protocol.errors import ConfigError

Header = tuple[int, int, int, int, int]
"""``(seeker, step, seq, b0, count)`` of one map-cell frame."""

HeaderFn = Callable[[bytes], "Header | None"]


class BudgetExceeded(Exception):
    """A map-cell frame was refused: it would exceed the period's budget.

    Not a :class:`~protocol.errors.UserError`: it tells the supporter's code
    that its allocation (eq. (15)) overran ``B``, which is a bug to surface.
    """

    def __init__(self, period: int, used: int, asked: int, budget: int, seeker: int | None = None):
        self.period, self.used, self.asked, self.budget, self.seeker = period, used, asked, budget, seeker
        super().__init__(
            f"bandwidth budget exceeded in period {period}: {used} bits already sent + "
            f"{asked} bits asked (seeker {seeker}) > budget {budget} bits; frame not sent"
        )


def _default_header_fn() -> HeaderFn:
    from protocol.codec import map_cells_header  # the codec owns the frame layout

    return map_cells_header


class BudgetGate(Bus):
    """A :class:`~protocol.bus.Bus` that enforces ``budget_bits`` per period on map-cell keys.

    ``budget_bits=None`` means unbudgeted (the FI baseline): everything is sent
    and still counted. ``period_steps`` is the paper's ``T``; a frame made at
    step ``s`` (read from its header) belongs to period ``s // T``. Frames on
    other keys, and frames on a cells key that ``header_fn`` does not
    recognise (returns None), pass through and count only as wire bytes.
    Retransmissions are frames like any other and spend budget again.

    Subscribing, waiting and closing are delegated to the wrapped bus;
    closing the gate closes it.
    """

    def __init__(
        self,
        bus: Bus,
        budget_bits: int | None,
        b0: int,
        period_steps: int = 1,
        header_fn: HeaderFn | None = None,
    ):
        if budget_bits is not None and (isinstance(budget_bits, bool) or not isinstance(budget_bits, int) or budget_bits < 0):
            raise ConfigError(f"budget_bits must be a non-negative integer or None, got {budget_bits!r}")
        if isinstance(b0, bool) or not isinstance(b0, int) or b0 <= 0:
            raise ConfigError(f"b0 must be a positive integer (bits per cell), got {b0!r}")
        if isinstance(period_steps, bool) or not isinstance(period_steps, int) or period_steps <= 0:
            raise ConfigError(f"period_steps must be a positive integer, got {period_steps!r}")
        self.bus = bus
        self.budget_bits = budget_bits
        self.b0 = b0
        self.period_steps = period_steps
        self.header_fn = header_fn if header_fn is not None else _default_header_fn()
        self.refused = 0
        self._lock = threading.Lock()
        self._wire_by_key: dict[str, int] = defaultdict(int)
        self._frames = 0
        self._map_frames = 0
        self._cells = 0
        self._per_period: dict[int, dict[int, int]] = defaultdict(lambda: defaultdict(int))

    def period_of(self, step: int) -> int:
        """The budget period of step ``step`` (``step // T``)."""
        return step // self.period_steps

    def used(self, step: int) -> int:
        """Bits of map data already sent in the period of ``step``, over all seekers."""
        with self._lock:
            return sum(self._per_period.get(self.period_of(step), {}).values())

    def remaining(self, step: int) -> int | None:
        """Bits still allowed in the period of ``step``; None when unbudgeted."""
        if self.budget_bits is None:
            return None
        return self.budget_bits - self.used(step)

    def publish(self, key: str, frame: bytes) -> None:
        """Send ``frame``; on a cells key, refuse it with :class:`BudgetExceeded` if over budget."""
        self.publish_many(key, [frame])

    def publish_many(self, key: str, frames) -> None:
        """Send the frames of one message (e.g. a multi-part MapCells) all or none.

        The budget is checked for all of them together before any is sent, so
        a message is never cut short by the budget.
        """
        frames = [bytes(f) for f in frames]
        try:
            kind, ident = keys.parse_key(key)
        except ValueError:
            kind, ident = None, None
        headers = [self.header_fn(f) if kind == "cells" else None for f in frames]
        with self._lock:
            asked: dict[int, int] = defaultdict(int)  # period -> bits
            for header in headers:
                if header is not None:
                    seeker, step, _seq, frame_b0, count = header
                    if seeker != ident:
                        raise ValueError(f"map-cell frame for seeker {seeker} published on {key!r}")
                    if frame_b0 != self.b0:
                        raise ValueError(f"map-cell frame declares b0={frame_b0} but the budget counts b0={self.b0}")
                    if step < 0 or count < 0:
                        raise ValueError(f"map-cell frame with step={step}, count={count}")
                    asked[self.period_of(step)] += count * self.b0
            if self.budget_bits is not None:
                for period, bits in asked.items():
                    used = sum(self._per_period.get(period, {}).values())
                    if used + bits > self.budget_bits:
                        self.refused += 1
                        raise BudgetExceeded(period, used, bits, self.budget_bits, ident)
            # Publishing under the lock keeps check-and-account atomic across threads.
            for frame, header in zip(frames, headers):
                self.bus.publish(key, frame)
                self._frames += 1
                self._wire_by_key[key] += len(frame)
                if header is not None:
                    seeker, step, _seq, _b0, count = header
                    self._map_frames += 1
                    self._cells += count
                    self._per_period[self.period_of(step)][seeker] += count * self.b0

    def state(self) -> dict:
        """The gate's counters (refusals, wire bytes, frames, cells, bits per period and seeker), so a
        restarted sender keeps metering the same periods (a picklable dict)."""
        with self._lock:
            return {"refused": self.refused, "wire": dict(self._wire_by_key), "frames": self._frames,
                    "map_frames": self._map_frames, "cells": self._cells,
                    "per_period": {p: dict(v) for p, v in self._per_period.items()}}

    def restore(self, st: dict) -> None:
        """Put the gate's counters back as :meth:`state` saved them."""
        with self._lock:
            self.refused, self._frames, self._map_frames, self._cells = (st["refused"], st["frames"],
                                                                         st["map_frames"], st["cells"])
            self._wire_by_key = defaultdict(int, st["wire"])
            self._per_period = defaultdict(lambda: defaultdict(int))
            for period, by_seeker in st["per_period"].items():
                self._per_period[period].update(by_seeker)

    def stats(self) -> dict:
        """What went through the gate.

        ``wire_bytes`` / ``wire_bytes_by_key``: Σ len(frame) of sent frames;
        ``frames``: frames sent (all keys); ``map_frames``, ``cells_sent``,
        ``bits_sent`` (cells x b0): accepted map-cell frames; ``refused``;
        ``per_period``: {period: {seeker: bits}}; ``max_bits_per_period``: the
        largest per-period total over all seekers.
        """
        with self._lock:
            per_period = {p: dict(by_seeker) for p, by_seeker in sorted(self._per_period.items())}
            totals = [sum(v.values()) for v in per_period.values()]
            return {
                "budget_bits": self.budget_bits,
                "b0": self.b0,
                "period_steps": self.period_steps,
                "wire_bytes": sum(self._wire_by_key.values()),
                "wire_bytes_by_key": dict(self._wire_by_key),
                "frames": self._frames,
                "map_frames": self._map_frames,
                "cells_sent": self._cells,
                "bits_sent": self._cells * self.b0,
                "refused": self.refused,
                "max_bits_per_period": max(totals, default=0),
                "per_period": per_period,
            }

    def state_after(self, batches) -> dict:
        """The :meth:`state` the gate would have once ``batches`` (``[(key, frames)]``) were published.

        Raises :class:`BudgetExceeded` (and publishes nothing) if one would be refused. A
        supporter checkpoints this *before* sending (write-ahead), so a process killed between
        sending and its end-of-step checkpoint restarts with those bits already spent: the radio
        never carries a period's budget twice."""
        dry = BudgetGate(_Discard(), self.budget_bits, self.b0, self.period_steps, self.header_fn)
        dry.restore(self.state())
        for key, frames in batches:
            dry.publish_many(key, frames)
        return dry.state()

    def subscribe(self, keyexpr: str) -> Subscription:
        return self.bus.subscribe(keyexpr)

    def wait_for_subscribers(self, key: str, count: int = 1, timeout: float = 10.0) -> None:
        self.bus.wait_for_subscribers(key, count, timeout)

    def close(self) -> None:
        self.bus.close()


class _Discard(Bus):
    """A bus that drops every frame (the dry run of :meth:`BudgetGate.state_after`)."""

    def publish(self, key: str, frame: bytes) -> None:
        pass

    def subscribe(self, keyexpr: str) -> Subscription:  # pragma: no cover - never used
        raise NotImplementedError

    def wait_for_subscribers(self, key: str, count: int = 1, timeout: float = 10.0) -> None:  # pragma: no cover
        pass

    def close(self) -> None:
        pass
