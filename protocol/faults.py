"""Faulty links: seeded loss, delay, duplication, reordering and outages on the bus.

The paper assumes every transmitted cell arrives; radios do not. A
:class:`FaultyBus` wraps a publisher's bus and applies a :class:`LinkModel` per
link (a radio link is a key: the supporter's cells to seeker k, seeker k's
requests and acks). Time is the simulation step, passed in with
:meth:`FaultyBus.set_step`; nothing reads a clock. Every draw comes from a
generator seeded by (seed, link key), and the publishes on one key happen in
the same order in-process and across processes, so a faulty run is as
reproducible as a clean one.

Semantics of one frame published on a faulty link at step k:

* inside an outage window ``FROM <= k <= TO``: lost;
* else lost with probability ``loss``;
* else delivered at step ``k + delay`` (held until :meth:`set_step` reaches it;
  ``delay`` 0 delivers at once);
* with probability ``reorder`` it is held back one more step, so a frame sent
  after it overtakes it;
* with probability ``dup`` it is delivered twice.

Control traffic (the lockstep clock, step reports, final reports) is simulation
infrastructure, not the radio: it is never faulted.
"""
from __future__ import annotations

import hashlib
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from protocol import keys
from protocol.bus import Bus, Subscription
from protocol.errors import ConfigError

FAULTABLE_KINDS = ("cells", "request", "ack")
"""Key kinds that travel over the radio (everything else is control traffic)."""


@dataclass(frozen=True)
class LinkModel:
    loss: float = 0.0
    delay: int = 0
    dup: float = 0.0
    reorder: float = 0.0
    outages: tuple[tuple[int, int], ...] = ()

    def __post_init__(self) -> None:
        for name in ("loss", "dup", "reorder"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not 0.0 <= v <= 1.0:
                raise ConfigError(f"links.{name}: must be a probability in [0, 1] (got {v!r})")
        if not isinstance(self.delay, int) or isinstance(self.delay, bool) or self.delay < 0:
            raise ConfigError(f"links.delay: must be an integer number of steps >= 0 (got {self.delay!r})")
        for w in self.outages:
            if len(w) != 2 or not all(isinstance(v, int) and v >= 0 for v in w) or w[0] > w[1]:
                raise ConfigError(f"links.outages: each window is FROM:TO with 0 <= FROM <= TO (got {w!r})")

    @property
    def perfect(self) -> bool:
        return not (self.loss or self.delay or self.dup or self.reorder or self.outages)

    def in_outage(self, step: int) -> bool:
        return any(a <= step <= b for a, b in self.outages)


PERFECT = LinkModel()


def parse_outage(text: str) -> tuple[int, int]:
    """``FROM:TO`` (steps, inclusive) -> (FROM, TO); ConfigError naming --outage."""
    try:
        a, b = (int(v) for v in text.split(":"))
    except ValueError:
        raise ConfigError(f"--outage: expected FROM:TO in steps, got {text!r}") from None
    if not 0 <= a <= b:
        raise ConfigError(f"--outage: need 0 <= FROM <= TO, got {text!r}")
    return a, b


@dataclass
class LinkPlan:
    """The link models of a run: a default for every radio link, and overrides per link.

    ``overrides`` maps a link name to a model: ``cells/K`` (supporter -> seeker
    K), ``request/K`` and ``ack/K`` (seeker K -> supporter), or a kind alone
    (``cells``) for every link of that kind.
    """

    default: LinkModel = PERFECT
    overrides: dict[str, LinkModel] = field(default_factory=dict)
    seed: int = 0

    def model_for(self, key: str) -> LinkModel:
        kind, ident = keys.parse_key(key)
        if kind not in FAULTABLE_KINDS:
            return PERFECT
        return self.overrides.get(f"{kind}/{ident}") or self.overrides.get(kind) or self.default

    @property
    def perfect(self) -> bool:
        return self.default.perfect and all(m.perfect for m in self.overrides.values())

    def to_json(self) -> dict:
        def one(m: LinkModel) -> dict:
            return {"loss": m.loss, "delay": m.delay, "dup": m.dup, "reorder": m.reorder,
                    "outages": [list(w) for w in m.outages]}

        return {"default": one(self.default), "overrides": {k: one(v) for k, v in self.overrides.items()},
                "seed": self.seed}


def link_plan_from_mapping(data: Mapping | None, where: str = "links") -> LinkPlan:
    """The ``links:`` section of a config: ``{loss, delay, dup, reorder, outages: ["10:20"], seed, per_link: {...}}``."""
    if data is None:
        return LinkPlan()
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: must be a mapping")
    allowed = {"loss", "delay", "dup", "reorder", "outages", "seed", "per_link"}
    bad = sorted(set(data) - allowed)
    if bad:
        raise ConfigError(f"{where}: unknown key {bad[0]!r} (known: {', '.join(sorted(allowed))})")

    def model(d: Mapping, w: str) -> LinkModel:
        extra = sorted(set(d) - {"loss", "delay", "dup", "reorder", "outages"})
        if extra:
            raise ConfigError(f"{w}: unknown key {extra[0]!r}")
        outs = d.get("outages") or []
        if not isinstance(outs, list):
            raise ConfigError(f"{w}.outages: must be a list of 'FROM:TO' strings")
        try:
            return LinkModel(d.get("loss", 0.0), d.get("delay", 0), d.get("dup", 0.0), d.get("reorder", 0.0),
                             tuple(parse_outage(str(o)) for o in outs))
        except ConfigError as exc:
            raise ConfigError(f"{w}: {exc}") from None

    seed = data.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ConfigError(f"{where}.seed: must be an integer >= 0 (got {seed!r})")
    overrides = {}
    per = data.get("per_link") or {}
    if not isinstance(per, Mapping):
        raise ConfigError(f"{where}.per_link: must map link names (cells/1, request/2, ack) to models")
    for name, d in per.items():
        kind = str(name).split("/")[0]
        if kind not in FAULTABLE_KINDS or not isinstance(d, Mapping):
            raise ConfigError(f"{where}.per_link: {name!r} is not a link (cells/K, request/K, ack/K or a kind)")
        overrides[str(name)] = model(d, f"{where}.per_link.{name}")
    return LinkPlan(model({k: v for k, v in data.items() if k not in ("seed", "per_link")}, where), overrides, seed)


def _rng(seed: int, key: str) -> np.random.Generator:
    # The run id is not part of the stream: the same link of two runs fails alike.
    kind, ident = keys.parse_key(key)
    digest = hashlib.sha256(f"{kind}/{ident}".encode()).digest()
    return np.random.default_rng([seed, int.from_bytes(digest[:8], "little")])


class FaultyBus(Bus):
    """A publisher's view of the radio: applies the link models, then publishes on the real bus."""

    def __init__(self, bus: Bus, plan: LinkPlan) -> None:
        self.bus = bus
        self.plan = plan
        self.step = 0
        self._lock = threading.Lock()
        self._rngs: dict[str, np.random.Generator] = {}
        self._held: list[tuple[int, int, str, bytes]] = []  # (due step, order, key, frame)
        self._order = 0
        self.frames_sent = 0
        self.frames_lost = 0
        self.frames_duplicated = 0
        self.frames_delayed = 0
        self.frames_reordered = 0

    def set_step(self, step: int) -> None:
        """The simulation reached ``step``: deliver every held frame that is due."""
        with self._lock:
            self.step = step
            due = sorted(h for h in self._held if h[0] <= step)
            self._held = [h for h in self._held if h[0] > step]
        for _, _, key, frame in due:
            self.bus.publish(key, frame)

    def publish(self, key: str, frame: bytes) -> None:
        model = self.plan.model_for(key)
        if model.perfect:
            if keys.parse_key(key)[0] in FAULTABLE_KINDS:
                self.frames_sent += 1
            self.bus.publish(key, frame)
            return
        with self._lock:
            rng = self._rngs.get(key)
            if rng is None:
                rng = self._rngs[key] = _rng(self.plan.seed, key)
            self.frames_sent += 1
            # Always draw the same four numbers per frame, so one fault never shifts the others' draws.
            u_loss, u_reorder, u_dup, _ = rng.random(4)
            if model.in_outage(self.step) or u_loss < model.loss:
                self.frames_lost += 1
                return
            due = self.step + model.delay
            if u_reorder < model.reorder:
                due += 1
                self.frames_reordered += 1
            copies = 2 if u_dup < model.dup else 1
            if copies == 2:
                self.frames_duplicated += 1
            if due <= self.step:
                now = [(key, frame)] * copies
            else:
                self.frames_delayed += 1
                now = []
                for _ in range(copies):
                    self._order += 1
                    self._held.append((due, self._order, key, frame))
        for k, f in now:
            self.bus.publish(k, f)

    def stats(self) -> dict:
        return {"frames_sent": self.frames_sent, "frames_lost": self.frames_lost,
                "frames_duplicated": self.frames_duplicated, "frames_delayed": self.frames_delayed,
                "frames_reordered": self.frames_reordered, "frames_held": len(self._held)}

    _COUNTERS = ("frames_sent", "frames_lost", "frames_duplicated", "frames_delayed", "frames_reordered")

    def state(self) -> dict:
        """Everything a restarted radio needs to continue exactly: the step, each link's random
        generator, the frames held back and the counters (a picklable dict)."""
        with self._lock:
            return {"step": self.step, "rngs": dict(self._rngs), "held": list(self._held), "order": self._order,
                    "counters": {k: getattr(self, k) for k in self._COUNTERS}}

    def restore(self, st: dict) -> None:
        """Put the radio back in the :meth:`state` it had."""
        with self._lock:
            self.step, self._rngs, self._held, self._order = st["step"], dict(st["rngs"]), list(st["held"]), st["order"]
            for k, v in st["counters"].items():
                setattr(self, k, v)

    def subscribe(self, keyexpr: str | Sequence[str]) -> Subscription:
        return self.bus.subscribe(keyexpr)

    def wait_for_subscribers(self, key: str, count: int = 1, timeout: float = 10.0) -> None:
        self.bus.wait_for_subscribers(key, count, timeout)

    def close(self) -> None:
        self.bus.close()
