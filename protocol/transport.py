"""The in-process transport: every agent's endpoint on one deterministic MemoryBus.

It gives the simulator (``services.core.simulator``) the same frames on the same
keys as the multi-process run, and records them: a subscription to
``flysend/<run>/**`` sees every frame, which :meth:`BusTransport.recorded`
hands out step by step for the wire log.
"""
from __future__ import annotations

from protocol import keys
from protocol.bus import MemoryBus
from protocol.cells import CellCodec
from protocol.endpoints import SeekerEndpoint, SupporterEndpoint
from protocol.faults import FaultyBus, LinkPlan
from protocol.messages import CellsAck, MapCells, PathRequest


class BusTransport:
    def __init__(self, run: str, seekers: list[int], cell_codec: CellCodec, map_size: tuple[int, int], *,
                 budget_bits: int | None, period_steps: int = 1, signing=None, on_reject=None,
                 links: LinkPlan | None = None) -> None:
        self.run = run
        self.bus = MemoryBus()
        self.recorder = self.bus.subscribe(keys.all_keys(run))
        kw = {"signing": signing, "on_reject": on_reject}
        # Each agent publishes through its own radio (the link models), as in separate processes.
        plan = links or LinkPlan()
        self.radios = [FaultyBus(self.bus, plan) for _ in range(len(seekers) + 1)]
        self.supporter = SupporterEndpoint(self.radios[0], run, cell_codec, map_size, budget_bits=budget_bits,
                                           period_steps=period_steps, **kw)
        self.seekers = {sid: SeekerEndpoint(self.radios[i], run, sid, cell_codec, map_size, **kw)
                        for i, sid in enumerate(seekers, 1)}

    # -- services.core.simulator.Transport ------------------------------------
    def send_request(self, req: PathRequest) -> None:
        self.seekers[req.seeker].send_request(req)

    def collect_requests(self, step: int) -> dict[int, PathRequest]:
        return self.supporter.poll_requests(step)

    def send_cells(self, msg: MapCells) -> None:
        self.supporter.send_cells(msg)

    def collect_cells(self, seeker: int, step: int) -> list[MapCells]:
        return self.seekers[seeker].poll_cells()

    def send_ack(self, ack: CellsAck) -> None:
        self.seekers[ack.seeker].send_ack(ack)

    def collect_acks(self, step: int) -> list[CellsAck]:
        return self.supporter.take_acks()

    def set_step(self, step: int) -> None:
        """Deliver the frames the links held back until ``step``."""
        for radio in self.radios:
            radio.set_step(step)

    def link_stats(self) -> dict:
        out: dict[str, int] = {}
        for radio in self.radios:
            for k, v in radio.stats().items():
                out[k] = out.get(k, 0) + v
        return out

    # -- accounting ------------------------------------------------------
    def recorded(self) -> list[tuple[str, bytes]]:
        """Every frame published since the last call, in publish order."""
        return self.recorder.drain()

    def stats(self) -> dict:
        st = self.supporter.gate.stats()
        rej = {}
        for ep in [self.supporter, *self.seekers.values()]:
            for k, v in ep.decoder.rejections.items():
                rej[k] = rej.get(k, 0) + v
        st["rejections"] = rej
        return st

    def close(self) -> None:
        self.bus.close()


class _NullBus:
    """Swallows frames (the counting transport meters them, nobody receives them)."""

    def publish(self, key: str, frame: bytes) -> None:
        pass

    def subscribe(self, keyexpr):  # pragma: no cover - never used
        raise NotImplementedError

    def wait_for_subscribers(self, key: str, count: int = 1, timeout: float = 10.0) -> None:
        pass

    def close(self) -> None:
        pass


class DirectTransport:
    """Hands the value objects over unchanged (no bytes)."""

    def __init__(self) -> None:
        self._requests: dict[int, PathRequest] = {}
        self._cells: dict[int, list[MapCells]] = {}
        self._acks: list[CellsAck] = []

    def send_request(self, req: PathRequest) -> None:
        self._requests[req.seeker] = req

    def collect_requests(self, step: int) -> dict[int, PathRequest]:
        out, self._requests = self._requests, {}
        return out

    def send_cells(self, msg: MapCells) -> None:
        self._cells.setdefault(msg.seeker, []).append(msg)

    def collect_cells(self, seeker: int, step: int) -> list[MapCells]:
        return self._cells.pop(seeker, [])

    def send_ack(self, ack: CellsAck) -> None:
        self._acks.append(ack)

    def collect_acks(self, step: int) -> list[CellsAck]:
        out, self._acks = self._acks, []
        return out

    def set_step(self, step: int) -> None:
        pass


class CountingTransport(DirectTransport):
    """For sweeps on perfect links: values handed over directly, map cells still metered as frames.

    Every map-cell message is encoded by the supporter's real codec and goes
    through the real budget gate (which refuses an over-budget message), so
    ``wire_bytes``, ``bits_sent`` and ``max_bits_per_period`` are those of a
    :class:`BusTransport` run; nothing is decoded, which is where the time goes.
    Results equal a BusTransport run's on a perfect link (tests compare).
    """

    def __init__(self, run: str, seekers: list[int], cell_codec: CellCodec, map_size: tuple[int, int], *,
                 budget_bits: int | None, period_steps: int = 1, **_ignored) -> None:
        from protocol.budget import BudgetGate
        from protocol.codec import Codec
        from protocol.dialect import flysend
        from protocol.ids import COMPANION_COMPID, SUPPORTER_AGENT, agent_sysid

        super().__init__()
        self.run = run
        self.codec = Codec(flysend, agent_sysid(SUPPORTER_AGENT), COMPANION_COMPID, cell_codec=cell_codec)
        self.gate = BudgetGate(_NullBus(), budget_bits, cell_codec.b0, period_steps)

    def send_cells(self, msg: MapCells) -> None:
        self.gate.publish_many(keys.cells_key(self.run, msg.seeker), self.codec.encode(msg))
        super().send_cells(msg)

    def recorded(self) -> list[tuple[str, bytes]]:
        return []

    def stats(self) -> dict:
        st = self.gate.stats()
        st["rejections"] = {}
        return st

    def link_stats(self) -> dict:
        return {}

    def close(self) -> None:
        pass
