"""Agent endpoints on the bus: values in, MAVLink 2 frames on the wire, values out.

An endpoint pairs one agent's :class:`~protocol.codec.Codec` (its sysid, its
sequence numbers) with the :class:`~protocol.codec.Decoder` for what it
receives and the bus subscriptions it needs. The in-process simulator puts all
endpoints on one :class:`~protocol.bus.MemoryBus`; each agent process holds its
own endpoint on a Zenoh bus. Either way the same bytes are published on the
same keys.
"""
from __future__ import annotations

from collections.abc import Callable

from protocol import keys
from protocol.budget import BudgetGate
from protocol.bus import Bus
from protocol.cells import CellCodec
from protocol.codec import Codec, Decoder
from protocol.dialect import flysend
from protocol.ids import COMPANION_COMPID, SUPPORTER_AGENT, agent_sysid
from protocol.messages import CellsAck, MapCells, PathRequest
from protocol.signing import SigningConfig

RejectHook = Callable[[str, str, bytes], None]
"""on_reject(key, reason, frame)"""


class _Endpoint:
    def __init__(self, agent: int, cell_codec: CellCodec, map_size: tuple[int, int], *,
                 signing: SigningConfig | None = None, on_reject: RejectHook | None = None) -> None:
        self.agent = agent
        self.codec = Codec(flysend, agent_sysid(agent), COMPANION_COMPID, cell_codec=cell_codec, signing=signing)
        self._on_reject = on_reject
        self._key = ""
        self.decoder = Decoder(flysend, cell_codec=cell_codec, map_size=map_size, signing=signing,
                               on_reject=self._rejected)

    def _rejected(self, reason: str, frame: bytes) -> None:
        if self._on_reject is not None:
            self._on_reject(self._key, reason, frame)

    def _feed(self, key: str, frame: bytes) -> list:
        self._key = key
        return self.decoder.feed(frame)


class SeekerEndpoint(_Endpoint):
    """Seeker k: publishes its path requests, receives the map cells addressed to it."""

    def __init__(self, bus: Bus, run: str, seeker: int, cell_codec: CellCodec, map_size: tuple[int, int],
                 *, listen: bool = True, **kw) -> None:
        super().__init__(seeker, cell_codec, map_size, **kw)
        self.bus = bus
        self.run = run
        self.request_key = keys.request_key(run, seeker)
        self.cells_key = keys.cells_key(run, seeker)
        self.ack_key = keys.ack_key(run, seeker)
        self.cells_sub = bus.subscribe(self.cells_key) if listen else None

    def send_request(self, req: PathRequest) -> None:
        for frame in self.codec.encode(req):
            self.bus.publish(self.request_key, frame)

    def send_ack(self, ack: CellsAck) -> None:
        for frame in self.codec.encode(ack):
            self.bus.publish(self.ack_key, frame)

    def poll_cells(self) -> list[MapCells]:
        out = []
        for key, frame in self.cells_sub.drain():
            out.extend(self.decode_cells(key, frame))
        return out

    def decode_cells(self, key: str, frame: bytes) -> list[MapCells]:
        """The map-cell values a frame on this seeker's cells key completes."""
        return [v for v in self._feed(key, frame) if isinstance(v, MapCells) and v.seeker == self.agent]


class SupporterEndpoint(_Endpoint):
    """The supporter: receives every seeker's requests, sends map cells through the budget gate."""

    def __init__(self, bus: Bus, run: str, cell_codec: CellCodec, map_size: tuple[int, int], *,
                 budget_bits: int | None, period_steps: int = 1, listen: bool = True, **kw) -> None:
        super().__init__(SUPPORTER_AGENT, cell_codec, map_size, **kw)
        self.run = run
        self.gate = BudgetGate(bus, budget_bits, cell_codec.b0, period_steps)
        self.requests_sub = bus.subscribe([keys.all_requests(run), keys.all_acks(run)]) if listen else None
        self.acks: list[CellsAck] = []

    def poll_requests(self, step: int) -> dict[int, PathRequest]:
        """The requests that arrived, the newest per seeker (none from after ``step``)."""
        out: dict[int, PathRequest] = {}
        for key, frame in self.requests_sub.drain():
            if keys.parse_key(key)[0] == "ack":
                self.acks.extend(self.decode_acks(key, frame))
                continue
            for v in self.decode_requests(key, frame, step):
                if v.seeker not in out or v.step >= out[v.seeker].step:
                    out[v.seeker] = v
        return out

    def take_acks(self) -> list[CellsAck]:
        """Acks gathered by :meth:`poll_requests` (in arrival order)."""
        out, self.acks = self.acks, []
        return out

    def decode_acks(self, key: str, frame: bytes) -> list[CellsAck]:
        """Acks a frame completes; one counts only on its own seeker's key."""
        _, sid = keys.parse_key(key)
        return [v for v in self._feed(key, frame) if isinstance(v, CellsAck) and v.seeker == sid]

    def decode_requests(self, key: str, frame: bytes, step: int) -> list[PathRequest]:
        """Requests a frame completes; one counts only on its own seeker's key and up to ``step``."""
        _, sid = keys.parse_key(key)
        return [v for v in self._feed(key, frame)
                if isinstance(v, PathRequest) and v.seeker == sid and v.step <= step]

    def send_cells(self, msg: MapCells) -> None:
        # All parts of a message or none: the budget never cuts a message short.
        self.gate.publish_many(keys.cells_key(self.run, msg.seeker), self.codec.encode(msg))


class ClockEndpoint:
    """The lockstep clock's side: publish ticks, collect every agent's step reports and final reports."""

    def __init__(self, bus: Bus, run: str, cell_codec: CellCodec, map_size: tuple[int, int], **kw) -> None:
        from protocol.ids import CLOCK_SYSID

        self.bus = bus
        self.run = run
        self.codec = Codec(flysend, CLOCK_SYSID, COMPANION_COMPID, cell_codec=cell_codec, signing=kw.get("signing"))
        self.decoder = Decoder(flysend, cell_codec=cell_codec, map_size=map_size, signing=kw.get("signing"))
        self.done_sub = bus.subscribe(keys.all_done(run))
        self.report_sub = bus.subscribe(keys.all_reports(run))
        self.signing = kw.get("signing")
        self.report_rejections = 0
        self.tick_key = keys.tick_key(run)

    def tick(self, step: int, state=None) -> None:
        from protocol.messages import RunState, StepTick

        for frame in self.codec.encode(StepTick(step, RunState.RUNNING if state is None else state)):
            self.bus.publish(self.tick_key, frame)

    def next_done(self, timeout: float):
        """The next StepDone value from any agent (raises BusTimeout)."""
        from protocol.messages import StepDone

        while True:
            key, frame = self.done_sub.get(timeout)
            for v in self.decoder.feed(frame):
                if isinstance(v, StepDone) and keys.parse_key(key)[1] == v.agent:
                    return v

    def next_report(self, timeout: float) -> tuple[int, dict]:
        """The next valid final report ``(agent, report)``; anything else is dropped and counted.

        Reports are JSON, not MAVLink, so they are checked here: a JSON object
        whose ``agent`` is the key's, and — with a signing key — inside an
        HMAC-SHA256 envelope made with that key (see :func:`seal_report`).
        """
        while True:
            key, payload = self.report_sub.get(timeout)
            agent = keys.parse_key(key)[1]
            report = open_report(payload, self.run, agent, self.signing)
            if report is None:
                self.report_rejections += 1
                continue
            return agent, report


class AgentClock:
    """An agent's side of the lockstep clock: report steps and the final report.

    Ticks arrive in the agent's own inbox (see ``services.processes.agents``).
    """

    def __init__(self, bus: Bus, run: str, agent: int, codec: Codec, decoder: Decoder) -> None:
        self.bus = bus
        self.run = run
        self.agent = agent
        self.codec = codec
        self.decoder = decoder
        self.done_key = keys.done_key(run, agent)

    def done(self, step: int, status=None) -> None:
        from protocol.messages import StepDone, StepStatus

        msg = StepDone(self.agent, step, StepStatus.OK if status is None else status)
        for frame in self.codec.encode(msg):
            self.bus.publish(self.done_key, frame)

    def report(self, payload: bytes) -> None:
        self.bus.publish(keys.report_key(self.run, self.agent), seal_report(payload, self.run, self.agent,
                                                                             self.codec.signing))


def _report_mac(key: bytes, run: str, agent: int, body: bytes) -> str:
    import hashlib
    import hmac

    return hmac.new(bytes(key), f"{run}/{agent}/".encode() + body, hashlib.sha256).hexdigest()


def seal_report(payload: bytes, run: str, agent: int, signing: SigningConfig | None) -> bytes:
    """A final report for the bus: as it is, or with a signing key in an HMAC envelope."""
    if signing is None:
        return payload
    import json

    return json.dumps({"body": payload.decode(), "mac": _report_mac(signing.key, run, agent, payload)}).encode()


def open_report(payload: bytes, run: str, agent: int | None, signing: SigningConfig | None) -> dict | None:
    """The report in ``payload`` if it is valid (see :meth:`ClockEndpoint.next_report`), else None."""
    import hmac
    import json

    try:
        doc = json.loads(payload)
        if signing is not None:
            if not isinstance(doc, dict) or set(doc) != {"body", "mac"} or not isinstance(doc["body"], str):
                return None
            body = doc["body"].encode()
            if not hmac.compare_digest(str(doc["mac"]), _report_mac(signing.key, run, agent, body)):
                return None
            doc = json.loads(body)
    except (ValueError, UnicodeError, TypeError):
        return None
    if not isinstance(doc, dict) or doc.get("agent") != agent:
        return None
    return doc
