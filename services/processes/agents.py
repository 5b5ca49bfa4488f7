"""The agent services: thin process adapters around the same algorithm objects.

Each service owns one algorithm object (``services.core.seeker.Seeker`` or
``services.core.supporter.Supporter``), a vehicle link (``protocol.vehicle_link``)
and the bus, and runs the lockstep step of docs/hil.md — the step order of
``services.core.simulator``, so a multi-process run equals the in-process run
number for number. The clock service ticks, records the wire log and writes
``result.json``.

Wall-clock timeouts here are watchdogs only (a dead peer must not hang a run);
no algorithm reads the clock.
"""
from __future__ import annotations

import base64
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from protocol import keys
from protocol.bus import Bus, BusTimeout
from protocol.cells import CellCodec, cell_bits
from protocol.codec import Decoder
from protocol.dialect import flysend
from protocol.endpoints import AgentClock, ClockEndpoint, SeekerEndpoint, SupporterEndpoint, open_report
from protocol.faults import FaultyBus, LinkPlan
from protocol.ids import SUPPORTER_AGENT
from protocol.messages import CellsAck, PathRequest, RunState, StepDone, StepStatus, StepTick
from protocol.vehicle_link import VehicleLink, VehicleLinkError
from protocol.checkpoint import VEHICLE_RESUMED_TEXT, Checkpoint
from services.core.scenario import FRAMEWORKS, Scenario, Team, scenario_b0
from services.core.seeker import Seeker
from services.core.simulator import RunResult, SeekerResult
from services.core.supporter import Supporter, run_accounting

UAV_LOOKAHEAD = 8
"""Cells of the supporter's upcoming path loaded into the UAV's mission at once."""


class ServiceError(RuntimeError):
    """A service could not go on (a peer went silent, a vehicle disagreed)."""


@dataclass
class RunSpec:
    """What every process of one run agrees on."""

    sc: Scenario
    framework: str
    budget_cells: int
    team: Team
    trial: int | None
    run_id: str

    @property
    def policy(self) -> str:
        return FRAMEWORKS[self.framework][0]

    @property
    def exploration(self) -> str:
        return FRAMEWORKS[self.framework][1]

    @property
    def seeker_ids(self) -> list[int]:
        return list(range(1, len(self.team.seekers) + 1))

    @property
    def b0(self) -> int:
        return scenario_b0(self.sc)

    @property
    def budget_bits(self) -> int | None:
        return self.budget_cells * self.b0 if self.policy == "milp" else None

    @property
    def map_size(self) -> tuple[int, int]:
        return (self.sc.width, self.sc.height)

    @property
    def agents(self) -> list[int]:
        """Agents that take part in the lockstep (UI has no supporter)."""
        return ([] if self.policy == "none" else [SUPPORTER_AGENT]) + self.seeker_ids

    def cell_codec(self) -> CellCodec:
        occ_bits, coord_bits, _ = cell_bits(self.sc.width, self.sc.height, self.sc.params.phi_max)
        return CellCodec(occ_bits, coord_bits, self.b0)


def _pack(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a).tobytes()).decode()


def _unpack(s: str, dtype, shape) -> np.ndarray:
    return np.frombuffer(base64.b64decode(s), dtype=dtype).reshape(shape).copy()


_FROM_ENV = object()

CLOCK_NAME = "clock"
"""The clock's bus name (its step-report subscription and its recorder's tap)."""


def wait_for_named(bus: Bus, key: str, names: dict[str, int], timeout: float) -> None:
    """Wait until ``key`` reaches the named subscribers ({bus name: subscriptions}).

    On a named Zenoh bus (``flysend launch`` and compose name every session) only the
    named sessions' subscriptions count, so a foreign subscriber on ``flysend/**`` cannot
    stand in for a missing consumer; elsewhere (MemoryBus, unnamed buses in tests) the
    total is counted."""
    if getattr(bus, "name", None) is not None:
        bus.wait_for_subscribers(key, timeout=timeout, names=names)
    else:
        bus.wait_for_subscribers(key, sum(names.values()), timeout)


def process_name(agent: int, *, vehicle: bool = False) -> str:
    """The launch plan's name of an agent's service (``supporter``, ``seekerK``) or vehicle (``uav``, ``ugvK``)."""
    if agent == SUPPORTER_AGENT:
        return "uav" if vehicle else "supporter"
    return f"ugv{agent}" if vehicle else f"seeker{agent}"



class _Service:
    """What the supporter and seeker services share: inbox, watchdog, vehicle calls, checkpoints.

    Restarts (docs/hil.md, "Crashes"): at the end of every step, before
    reporting it, a service saves its whole state (``checkpoint``; by default
    the one ``flysend launch`` names in the environment). A restarted service
    loads it, waits for its consumers again and reports StepDone(j, RESUMED);
    the clock then re-publishes its current tick. A repeated tick of a step
    already reported is answered by reporting it again.
    """

    agent: int

    def __init__(self, spec: RunSpec, bus: Bus, link: VehicleLink, inputs: list[str], *, timeout_s: float = 60.0,
                 signing=None, checkpoint=_FROM_ENV) -> None:
        self.spec = spec
        self.bus = bus
        self.link = link
        self.timeout_s = timeout_s
        self.signing = signing
        self.checkpoint = Checkpoint.from_env(process_name(self.agent)) if checkpoint is _FROM_ENV else checkpoint
        self.last_done = -1
        """The last step reported done (OK, ARRIVED or FAILED)."""
        self.last_status: StepStatus | None = None
        self.observed = -1
        self.want: dict[str, dict[str, int]] = {}
        """Output key -> its consumers ({bus name: subscriptions}), waited for before the first publish."""
        self.checkpoint_s = 0.0
        """Wall time spent writing checkpoints (the overhead they add to a run)."""
        # One queue for every input, the tick included: once the clock sees
        # every agent's inbox on the tick key, no agent can miss a frame.
        self.inbox = bus.subscribe(inputs + [keys.tick_key(spec.run_id)])

    def _wait_consumers(self, want: dict[str, dict[str, int]]) -> None:
        """Before the first publish: wait until each output key reaches its consumers' inboxes."""
        for key, names in want.items():
            try:
                wait_for_named(self.bus, key, names, self.timeout_s)
            except BusTimeout as exc:
                raise ServiceError(f"agent {self.agent}: {key} does not reach its consumers "
                                   f"({', '.join(sorted(names))}) after {self.timeout_s:g} s: {exc}") from None

    def _next(self):
        try:
            return self.inbox.get(self.timeout_s)
        except BusTimeout:
            raise ServiceError(f"agent {self.agent}: nothing heard on the bus for {self.timeout_s} s") from None

    # -- the vehicle ---------------------------------------------------------------

    def _vehicle(self, what: str, fn, *args):
        """One vehicle call; if it fails (the vehicle was restarted mid-exchange, e.g. during a
        mission upload it no longer knows) say hello again and repeat it once."""
        try:
            out = fn(*args)
        except VehicleLinkError as exc:
            first = exc
            try:
                self.link.connect(self.timeout_s)
                out = fn(*args)
            except VehicleLinkError as exc:
                raise ServiceError(f"agent {self.agent}: vehicle: {what}: {exc} (first: {first})") from None
        self._vehicle_news()
        return out

    def _observe(self, step: int):
        return self._vehicle("observe", self.link.observe, step)

    def _vehicle_news(self) -> None:
        """Tell the clock (for result.json) when our vehicle said it resumed from its checkpoint."""
        texts = getattr(self.link, "statustext", None)
        for t in [t for t in texts or () if t.startswith(VEHICLE_RESUMED_TEXT)]:
            texts.remove(t)
            self.clock.done(max(self.observed, self.last_done + 1, 0), StepStatus.VEHICLE_RESUMED)

    # -- steps and checkpoints ----------------------------------------------------

    def _end_step(self, k: int, status: StepStatus) -> None:
        """Save the state of the end of step k, then report it (so no peer is ahead of the checkpoint)."""
        self.last_done, self.last_status = k, status
        if self.checkpoint is not None:
            import time

            t0 = time.perf_counter()
            self.checkpoint.save(self._state())
            self.checkpoint_s += time.perf_counter() - t0
        self.clock.done(k, status)

    def _repeated_tick(self, k: int) -> None:
        """A tick of a step we already reported: a peer was restarted and may lack our report."""
        if k == self.last_done and self.last_status is not None:
            self._wait_consumers(self.want)
            self._resend_inputs(k)
            self.clock.done(k, self.last_status)

    def _resend_inputs(self, k: int) -> None:
        """What a peer redoing step ``k`` needs from us besides our report (a seeker: its request)."""

    def _resume(self) -> bool:
        """Load our checkpoint if we were restarted; whether we were."""
        if self.checkpoint is None or not self.checkpoint.resume:
            return False
        state = self.checkpoint.load()
        if state is not None:
            self._restore(state)
        return True

    def _start(self) -> None:
        """Subscribed (in ``__init__``); once every output reaches its consumers, say READY to the
        clock — or RESUMED after a restart. The clock ticks step 0 on every agent's READY."""
        resumed = self._resume()
        self._wait_consumers(self.want)
        if resumed:
            print(f"{process_name(self.agent)}: resumed from {self.checkpoint.path} "
                  f"(end of step {self.last_done})", flush=True)
            self.clock.done(max(self.last_done, 0), StepStatus.RESUMED)
        else:
            self.clock.done(0, StepStatus.READY)

    def _common_state(self) -> dict:
        return {"last_done": self.last_done, "last_status": self.last_status, "observed": self.observed,
                "radio": self.radio.state()}

    def _restore_common(self, st: dict) -> None:
        self.last_done, self.last_status, self.observed = st["last_done"], st["last_status"], st["observed"]
        self.radio.restore(st["radio"])

    def _state(self) -> dict:
        raise NotImplementedError

    def _restore(self, state: dict) -> None:
        raise NotImplementedError


class SeekerService(_Service):
    """Seeker k's companion computer: planning, path requests, merging received cells."""

    def __init__(self, spec: RunSpec, sid: int, bus: Bus, link: VehicleLink, **kw) -> None:
        self.agent = sid
        super().__init__(spec, bus, link, [keys.cells_key(spec.run_id, sid), keys.done_key(spec.run_id, SUPPORTER_AGENT)],
                         **kw)
        start, goal = spec.team.seekers[sid - 1]
        self.seeker = Seeker(sid, start, goal, spec.sc.occ.shape, spec.sc.params)
        self.radio = FaultyBus(bus, spec.sc.links or LinkPlan())
        self.ep = SeekerEndpoint(self.radio, spec.run_id, sid, spec.cell_codec(), spec.map_size, listen=False,
                                 signing=self.signing)
        self.tick_decoder = Decoder(flysend, cell_codec=spec.cell_codec(), map_size=spec.map_size,
                                    signing=self.signing)
        self.clock = AgentClock(bus, spec.run_id, sid, self.ep.codec, self.tick_decoder)
        self.steps = 0
        self._pending: tuple[int, int] | None = None
        self._early: list[tuple[str, bytes]] = []
        self._last_request: PathRequest | None = None
        self._last_ack: CellsAck | None = None
        talks = spec.policy != "none"
        # Consumers: the supporter's inbox and the recorder; the clock, the
        # recorder (and the supporter) for our step reports.
        sup = {process_name(SUPPORTER_AGENT): 1} if talks else {}
        self.want = {self.clock.done_key: {CLOCK_NAME: 2, **sup}}
        if talks:
            self.want[self.ep.request_key] = {CLOCK_NAME: 1, **sup}
            self.want[self.ep.ack_key] = {CLOCK_NAME: 1, **sup}

    def _receive_until_supporter_done(self, step: int) -> None:
        """Merge every map-cell message that arrives until the supporter says it sent step ``step``'s.

        The supporter reports SENT (or, from a restarted one redoing a step, OK) after its last
        send of the step, on the same session, so nothing it sent this step is still on the way —
        and a lost or delayed message cannot hang the lockstep. (SENT comes before its vehicle
        command and checkpoint, which thus run while we plan and move.) A repeated tick of this
        step means a peer was restarted: send our request again (a restarted supporter lost it).
        """
        s = self.seeker
        while True:
            key, frame = self._early.pop(0) if self._early else self._next()
            kind, ident = keys.parse_key(key)
            if key == self.ep.cells_key:
                for m in self.ep.decode_cells(key, frame):
                    s.receive_message(m, step)
            elif kind == "done" and ident == SUPPORTER_AGENT:
                for v in self.tick_decoder.feed(frame):
                    if isinstance(v, StepDone) and v.agent == SUPPORTER_AGENT and v.step == step \
                            and v.status in (StepStatus.SENT, StepStatus.OK):
                        return
            elif kind == "tick":
                for v in self.tick_decoder.feed(frame):
                    if isinstance(v, StepTick) and v.step == step and v.state == RunState.RUNNING:
                        self._send_request(step, again=True)

    def _resend_inputs(self, k: int) -> None:
        # The supporter said SENT, so we finished step k; it died before its checkpoint and redoes
        # the step from k - 1: it needs our ack, request and REQUESTED of step k again.
        if self.last_status == StepStatus.OK and self.spec.policy != "none" and self._last_request is not None \
                and self._last_request.step == k:
            self._send_request(k, again=True)

    def _send_request(self, k: int, *, again: bool = False) -> None:
        if again:
            self._wait_consumers(self.want)
            if self._last_ack is not None:
                self.ep.send_ack(self._last_ack)
        else:
            s = self.seeker
            if self.spec.policy == "milp":
                ack = s.make_ack()
                if ack is not None:
                    self._last_ack = ack
                    self.ep.send_ack(ack)
            self._last_request = s.request(k)
        self.ep.send_request(self._last_request)
        # Control traffic, after the request on the same session: the
        # supporter decides once every seeker said this (requests may be lost).
        self.clock.done(k, StepStatus.REQUESTED)

    def _wait_tick(self) -> StepTick:
        while True:
            key, frame = self._next()
            if keys.parse_key(key)[0] != "tick":
                # The supporter may already be in the next step (its delayed
                # frames leave at its tick): keep them for this step's receive.
                self._early.append((key, frame))
                continue
            for v in self.tick_decoder.feed(frame):
                if isinstance(v, StepTick):
                    return v

    def run(self) -> dict:
        self._start()
        s = self.seeker
        talks = self.spec.policy != "none"
        while True:
            tick = self._wait_tick()
            k = tick.step
            if tick.state == RunState.RUNNING and k <= self.last_done:
                self._repeated_tick(k)
                continue
            self.radio.set_step(k)  # frames the links held back are due now
            if k != self.observed:
                obs = self._observe(k)
                self.observed = k
                if self._pending is not None:
                    if obs.position != self._pending:
                        raise ServiceError(f"seeker {s.sid}: vehicle at {obs.position}, expected {self._pending}")
                    s.moved(obs.position)
                    self.steps += 1
                    self._pending = None
                if not s.failed:
                    s.observe_patch(obs.patch)
                s.check_status()
            if tick.state != RunState.RUNNING:
                break
            if s.arrived or s.failed:
                self._early.clear()  # an idle seeker receives nothing any more
                self._end_step(k, StepStatus.ARRIVED if s.arrived else StepStatus.FAILED)
                continue
            if talks:
                self._send_request(k)
                self._receive_until_supporter_done(k)
                s.check_supporter(k)
            target = s.next_cell()
            if target is not None:
                if self._vehicle("move", self.link.move, target):
                    self._pending = target
                else:
                    s.blocked(target)
            self._end_step(k, StepStatus.OK)
        report = self.report()
        self.clock.report(json.dumps(report).encode())
        return report

    def _state(self) -> dict:
        return {**self._common_state(), "seeker": self.seeker, "steps": self.steps, "pending": self._pending,
                "early": list(self._early), "last_request": self._last_request, "last_ack": self._last_ack}

    def _restore(self, st: dict) -> None:
        self._restore_common(st)
        self.seeker, self.steps, self._pending = st["seeker"], st["steps"], st["pending"]
        self._early, self._last_request, self._last_ack = list(st["early"]), st["last_request"], st["last_ack"]

    def report(self) -> dict:
        s = self.seeker
        return {
            "agent": s.sid, "start": list(s.start), "goal": list(s.goal), "reached": s.arrived, "failed": s.failed,
            "cost": s.travelled_cost(), "steps": self.steps, "cells_received": s.cells_received,
            "trajectory": [list(c) for c in s.trajectory],
            "belief": _pack(s.belief.astype(np.int16)), "known": _pack(s.known), "sensed": _pack(s.sensed),
            "received": _pack(s.received),
            "radio": self.radio.stats(), "duplicates": s.duplicates, "silent_periods": s.silent_periods,
            "rejections": _merged(self.ep.decoder.rejections, self.tick_decoder.rejections),
        }


class SupporterService(_Service):
    """The UAV's companion computer: exploration, VoI, allocation, sending cells."""

    agent = SUPPORTER_AGENT

    def __init__(self, spec: RunSpec, bus: Bus, link: VehicleLink, **kw) -> None:
        super().__init__(spec, bus, link, [keys.all_requests(spec.run_id), keys.all_acks(spec.run_id),
                                           keys.all_done(spec.run_id)], **kw)
        self.supporter = Supporter(spec.sc.occ.shape, spec.team.supporter, spec.sc.params, spec.seeker_ids,
                                   spec.exploration, spec.policy, spec.budget_cells if spec.policy == "milp" else None,
                                   spec.b0, reliable=spec.policy == "milp")
        self.radio = FaultyBus(bus, spec.sc.links or LinkPlan())
        self.ep = SupporterEndpoint(self.radio, spec.run_id, spec.cell_codec(), spec.map_size,
                                    budget_bits=spec.budget_bits, period_steps=spec.sc.params.T, listen=False,
                                    signing=self.signing)
        self.clock = AgentClock(bus, spec.run_id, SUPPORTER_AGENT, self.ep.codec, self.ep.decoder)
        self._pending: tuple[int, int] | None = None
        self._buffer: list[tuple[str, bytes]] = []
        self._resync = False
        self._sent_step: int | None = None
        """Set when restored from the write-ahead checkpoint of a step whose cells were sent."""
        self.want = {keys.cells_key(spec.run_id, sid): {CLOCK_NAME: 1, process_name(sid): 1}
                     for sid in spec.seeker_ids}
        # the clock, the recorder, our own inbox and every seeker (our report is their barrier)
        self.want[self.clock.done_key] = {CLOCK_NAME: 2, process_name(SUPPORTER_AGENT): 1,
                                          **{process_name(sid): 1 for sid in spec.seeker_ids}}

    def run(self) -> dict:
        self._start()
        sup = self.supporter
        while True:
            tick = self._gather()
            k = tick.step
            if tick.state == RunState.RUNNING and k <= self.last_done:
                self._repeated_tick(k)
                continue
            self.radio.set_step(k)
            if k != self.observed:
                obs = self._observe(k)
                self.observed = k
                if self._pending is not None:
                    if obs.position != self._pending:
                        raise ServiceError(f"supporter: vehicle at {obs.position}, expected {self._pending}")
                    sup.moved(obs.position)
                    self._pending = None
                sup.observe_patch(obs.patch)
            if tick.state != RunState.RUNNING:
                break
            requests, active = self._wait_seekers(k)
            if self._resync:
                # A seeker was restarted: its new inbox must hear this step's cells and report.
                self._wait_consumers(self.want)
                self._resync = False
            if active:
                if self._sent_step == k:
                    # Restored from the write-ahead checkpoint of this step: its cells went out
                    # before the crash and their bits are spent; never send (or count) them twice.
                    self._sent_step = None
                else:
                    self._send_cells(k, sup.step(k, requests, active)[0])
                # The seekers' barrier: they merge, plan and move while we command our vehicle.
                self.clock.done(k, StepStatus.SENT)
                nxt = sup.next_cell()
                path = [nxt] + sup.nav.upcoming(nxt, UAV_LOOKAHEAD - 1)
                self._vehicle("set_path", self.link.set_path, path)
                self._pending = nxt
            self._end_step(k, StepStatus.OK)
        report = self.report()
        self.clock.report(json.dumps(report).encode())
        return report

    def _send_cells(self, k: int, msgs) -> None:
        """Send step k's map cells, checkpointing first (write-ahead) what the gate will have counted.

        A supporter killed after sending and before its end-of-step checkpoint restarts past
        ``sup.step(k)`` with these bits spent, and does not send them again (a kill before
        the sending ends costs those cells' budget without delivering them all: reliable
        delivery resends what no ack confirms, and the budget holds)."""
        batches = [(keys.cells_key(self.spec.run_id, m.seeker), self.ep.codec.encode(m)) for m in msgs]
        if self.checkpoint is not None and batches:
            state = self._state()
            state["gate"], state["sent_step"] = self.ep.gate.state_after(batches), k
            self.checkpoint.save(state)
        for key, frames in batches:
            self.ep.gate.publish_many(key, frames)

    def _gather(self) -> StepTick:
        """Wait for the next tick; seekers may be faster than it, so keep their frames."""
        while True:
            key, frame = self._next()
            kind, _ = keys.parse_key(key)
            if kind == "tick":
                for v in self.ep.decoder.feed(frame):
                    if isinstance(v, StepTick):
                        return v
            elif kind in ("request", "ack", "done"):
                self._buffer.append((key, frame))

    def _wait_seekers(self, k: int) -> tuple[dict[int, PathRequest], list[int]]:
        """Until every seeker said it sent its request of step k (REQUESTED) or is out (ARRIVED/FAILED).

        Returns the requests that arrived and the active seekers.
        """
        requests: dict[int, PathRequest] = {}
        status: dict[int, int] = {}
        acks: list[CellsAck] = []
        pending = list(self._buffer)
        self._buffer.clear()
        want = set(self.spec.seeker_ids)
        said = (StepStatus.REQUESTED, StepStatus.ARRIVED, StepStatus.FAILED)
        while True:
            for key, frame in pending:
                kind, ident = keys.parse_key(key)
                if kind == "request":
                    for r in self.ep.decode_requests(key, frame, k):
                        if r.seeker not in requests or r.step >= requests[r.seeker].step:
                            requests[r.seeker] = r
                elif kind == "ack":
                    acks.extend(self.ep.decode_acks(key, frame))
                elif kind == "done" and ident != SUPPORTER_AGENT:
                    for v in self.ep.decoder.feed(frame):
                        if not isinstance(v, StepDone) or v.agent != ident:
                            continue
                        if v.status == StepStatus.RESUMED:
                            self._resync = True
                        elif v.step == k and v.status in said:
                            status[v.agent] = v.status
            pending = []
            if want <= set(status):
                # A seeker's acks travel before its request: all of them are here now.
                for a in acks:
                    self.supporter.ack(a.seeker, a.seq, a.bitmap)
                active = [sid for sid in self.spec.seeker_ids if status[sid] == StepStatus.REQUESTED]
                return requests, active
            key, frame = self._next()
            if keys.parse_key(key)[0] in ("request", "ack", "done"):
                pending.append((key, frame))

    def _state(self) -> dict:
        return {**self._common_state(), "supporter": self.supporter, "pending": self._pending,
                "buffer": list(self._buffer), "gate": self.ep.gate.state(), "sent_step": None}

    def _restore(self, st: dict) -> None:
        self._restore_common(st)
        self.supporter, self._pending, self._buffer = st["supporter"], st["pending"], list(st["buffer"])
        self.ep.gate.restore(st["gate"])
        self._sent_step = st.get("sent_step")

    def report(self) -> dict:
        sup = self.supporter
        st = self.ep.gate.stats()
        return {
            "agent": SUPPORTER_AGENT, "cells_sent": sup.cells_sent, "trajectory": [list(c) for c in sup.trajectory],
            "wire_bytes": sum(v for k, v in st["wire_bytes_by_key"].items() if k.endswith("/cells")),
            "max_bits_per_period": st["max_bits_per_period"], "budget_refused": st["refused"],
            "radio": self.radio.stats(), "cells_resent": sup.cells_resent, "exploration": dict(sup.nav.cases),
            "rejections": _merged(self.ep.decoder.rejections),
        }


_STEP_END = (StepStatus.OK, StepStatus.ARRIVED, StepStatus.FAILED)


def _merged(*counters) -> dict[str, int]:
    """Rejected frames per reason over several decoders (result.json ``rejections``)."""
    out: dict[str, int] = {}
    for c in counters:
        for k, v in c.items():
            out[k] = out.get(k, 0) + int(v)
    return dict(sorted(out.items()))


class _Recorder:
    """The clock's recorder thread: records step k (wire log, bus views, progress lines) while the
    clock ticks step k + 1, in step order. An error in it ends the run at the clock's next
    :meth:`record` or at :meth:`finish`."""

    def __init__(self, clock: ClockService) -> None:
        import queue
        import threading

        self.clock = clock
        self.jobs: queue.SimpleQueue = queue.SimpleQueue()
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._work, name="recorder", daemon=True)
        self.thread.start()

    def record(self, step: int, frames: list, seekers_out: int | None) -> None:
        """Record ``step``'s ``frames`` (``seekers_out``: seekers done after it, for the progress line;
        None: the run's end)."""
        self._raise()
        self.jobs.put((step, frames, seekers_out))

    def _work(self) -> None:
        c = self.clock
        while True:
            job = self.jobs.get()
            if job is None:
                return
            if self.error is not None:
                continue
            step, frames, out = job
            try:
                c._record(step, frames)
                if out is not None:
                    c._recorded(step, out)
            except BaseException as exc:  # noqa: BLE001 - handed to the clock's thread
                self.error = exc

    def _raise(self) -> None:
        if self.error is not None:
            err, self.error = self.error, None
            raise err

    def finish(self) -> None:
        """Wait until every step is recorded."""
        self.jobs.put(None)
        self.thread.join()
        self._raise()

    def stop(self) -> None:
        """After an error elsewhere: record the steps handed over, then end."""
        if self.thread.is_alive():
            self.jobs.put(None)
            self.thread.join()


class ClockService:
    """The lockstep clock and recorder: ticks, wire log, and result.json from the agents' reports."""

    def __init__(self, spec: RunSpec, bus: Bus, out_dir: str | Path | None, *, timeout_s: float = 60.0,
                 wire_log: bool = True, signing=None, rate_hz: float | None = None, now=None, sleep=None,
                 log=None, progress_every: int = 10, ready_timeout_s: float | None = None,
                 wall=None, live=None, start_unix_ns: int | None = None, progress: bool = False) -> None:
        """``rate_hz`` None: lockstep (tick as soon as every agent is done). A rate:
        free-running for hardware in the loop — tick k is due one period after tick
        k - 1's due time on the wall clock ``now`` (passed in); a step that overruns its
        period is counted and the schedule slips. Jitter = |tick time - due time|.

        ``log(line)`` gets one line per restart learnt of and ``step K recorded``
        every ``progress_every`` steps (0: never); default: print to stdout.

        Start: the clock ticks step 0 once every agent of the run said READY (or RESUMED) on its
        step-report key — by identity, the key's agent and the message's agent agreeing, and signed
        when signing is on; anything else on the bus does not count. ``ready_timeout_s`` (default
        ``timeout_s``) bounds that wait: then one line naming the missing agents.

        ``wall`` (a ``time.perf_counter``-like clock, passed in): result.json's ``wall_s`` is the
        lockstep's wall time from tick 0 to the last report, ``extra["ready_s"]`` the wait for READY.

        ``live``: a sink for the wire log's channels (``services.runtime.live``); ``start_unix_ns``:
        the run's wall-clock start, read by the caller, recorded in the log's metadata; ``progress``:
        also log ``clock: progress step=K max=N done=D/R cells=C bits=B`` after every step (``flysend
        launch`` shows it as a progress line)."""
        self.progress = progress
        import threading

        log_lock = threading.Lock()  # the recorder thread logs too: whole lines
        sink = log if log is not None else (lambda line: print(line, flush=True))

        def _log(line: str) -> None:
            with log_lock:
                sink(line)

        self._log = _log
        self.progress_every = progress_every
        self.restarts: list[dict] = []
        """``{"process", "step"}`` per restarted process, in the order learnt of (result.json ``restarts``)."""
        self.rate_hz = rate_hz
        self._now = now
        self._sleep = sleep
        self.tick_times: list[float] = []
        self.overruns = 0
        self.spec = spec
        self.bus = bus
        self.out = Path(out_dir) if out_dir is not None else None
        self.timeout_s = timeout_s
        self.ready_timeout_s = timeout_s if ready_timeout_s is None else ready_timeout_s
        self._wall = wall
        self.wall_s: float | None = None
        self.ready_s: float | None = None
        self.ep = ClockEndpoint(bus, spec.run_id, spec.cell_codec(), spec.map_size, signing=signing)
        self.tap = bus.subscribe(keys.all_keys(spec.run_id))
        self.writer = None
        if self.out is not None and wire_log:
            from protocol.wirelog import WireLogWriter
            from services.runtime.recording import wall_metadata
            from services.runtime.runs import run_metadata

            self.out.mkdir(parents=True, exist_ok=True)
            self.writer = WireLogWriter(self.out / "wire.mcap",
                                        metadata={**run_metadata(spec.sc, spec.framework, spec.budget_cells,
                                                                 spec.trial, spec.run_id),
                                                  **wall_metadata(start_unix_ns)}, live=live)
        from services.runtime.recording import BusViews

        self.views = BusViews(spec.sc, spec.seeker_ids, spec.policy != "none", spec.cell_codec())
        self.step_wall_s: list[float] = []
        from collections import Counter

        self.recorder_rejections: Counter[str] = Counter()
        """Frames the recorder logged as rejections (not signed with the run's key, bad reports)."""
        self._done_frames = 0  # frames taken from the step-report subscription
        self._tap_done = 0  # step-report frames the recorder's tap has delivered

    def _next_done(self, timeout: float) -> StepDone:
        """The next StepDone of any agent (raises BusTimeout); counts the frames taken."""
        while True:
            key, frame = self.ep.done_sub.get(timeout)
            self._done_frames += 1
            for v in self.ep.decoder.feed(frame):
                if isinstance(v, StepDone) and keys.parse_key(key)[1] == v.agent:
                    return v

    def _take(self, *, last: bool = False) -> list[tuple[str, bytes]]:
        """The tap's frames of the step the clock just finished: everything queued until the tap
        holds every step report the clock acted on; ``last``: and everything after (the reports).

        Each step report reaches our two subscriptions one after the other: wait until the tap
        holds every report the clock acted on, so that each lands in its own step's chunk (what a
        publisher sent before its report is in the tap by then, too). Called before the next tick,
        so no frame of the next step can be among them (our own tick, delivered to the tap as we
        publish it, may otherwise come before another agent's last report). Cheap: the recording
        itself (:meth:`_record`) runs on the recorder thread."""
        frames = self.tap.drain()
        self._tap_done += sum(1 for key, _ in frames if keys.parse_key(key)[0] == "done")
        while self._tap_done < self._done_frames:
            try:
                key, frame = self.tap.get(self.timeout_s)
            except BusTimeout:
                break
            frames.append((key, frame))
            self._tap_done += keys.parse_key(key)[0] == "done"
        if last:
            frames += self.tap.drain()
        return frames

    def _record(self, step: int, frames: list[tuple[str, bytes]]) -> None:
        """Record step ``step``'s frames (from :meth:`_take`): wire log, bus views."""
        from services.runtime.recording import STEP_NS

        if self.writer is None:
            for key, frame in frames:
                self.views.feed(key, frame)
            return
        from protocol.signing import verify_frame

        for key, frame in frames:
            kind, agent = keys.parse_key(key)
            if kind == "report":
                report = open_report(frame, self.spec.run_id, agent, self.ep.signing)
                if report is None:
                    self.recorder_rejections["bad_report"] += 1
                    self.writer.log_rejection(key, "bad_report", frame, step * STEP_NS, step)
                else:
                    self.writer.log_report(key, report, step * STEP_NS, step)
                continue
            # With a key, a frame not signed with it is not the run's traffic: it is logged as a
            # rejection, never as a frame (so `log inspect` counts no forger's bits as the supporter's).
            reason = verify_frame(self.ep.signing.key, frame) if self.ep.signing is not None else None
            if reason is not None:
                self.recorder_rejections[reason] += 1
                self.writer.log_rejection(key, reason, frame, step * STEP_NS, step)
            else:
                self.writer.log_frame(key, frame, step * STEP_NS, step)
                self.views.feed(key, frame)
        self.views.log(self.writer, step)
        self.writer.end_step(step)

    def _recorded(self, step: int, seekers_out: int) -> None:
        """The lines after step ``step`` is recorded."""
        if self.progress_every and step % self.progress_every == 0:
            self._log(f"clock: step {step} recorded")
        if self.progress:
            spec = self.spec
            self._log(f"clock: progress step={step + 1} max={spec.sc.max_steps} done={seekers_out}/"
                      f"{len(spec.seeker_ids)} cells={self.views.cells_sent} bits={self.views.cells_sent * spec.b0}")

    def run(self) -> RunResult:
        spec = self.spec
        agents = spec.agents
        seekers = set(spec.seeker_ids)
        w0 = self._wall() if self._wall else None
        self._wait_ready(agents)
        w1 = self._wall() if self._wall else None
        max_steps = spec.sc.max_steps
        step = 0
        t0 = self._now() if self.rate_hz else 0.0
        recorder = _Recorder(self)
        try:
            for step in range(max_steps + 1):
                if step == max_steps:
                    break
                if self.rate_hz:
                    period = 1.0 / self.rate_hz
                    due = t0 + step * period
                    now = self._now()
                    if now < due:
                        self._sleep(due - now)
                    elif step and now - due > 0.5 * period:
                        # The previous step took longer than its period: count it and slip
                        # the schedule (as a real-time loop does) rather than pile up lateness.
                        self.overruns += 1
                        t0 = now - step * period
                        due = now
                    self.tick_times.append(self._now() - due)
                self.ep.tick(step)
                out = self._wait_done(step, agents)
                # Recorded while the agents do the next step (off the lockstep's critical path).
                recorder.record(step, self._take(), len(out & seekers))
                if seekers <= out:
                    break
            self.ep.tick(step, RunState.FINISHED)
            reports = self._wait_reports(agents, step)
            recorder.record(step, self._take(last=True), None)
            recorder.finish()
        finally:
            recorder.stop()
            if self.writer is not None:
                self.writer.close()
        if self._wall:
            self.ready_s, self.wall_s = round(w1 - w0, 4), round(self._wall() - w1, 4)
        res = self.result(reports, step)
        if self.out is not None:
            from services.runtime.runs import write_result

            write_result(res, self.out)
        return res

    def _wait_ready(self, agents: list[int]) -> None:
        """Until every agent said READY (or RESUMED: restarted before the run began); see ``__init__``."""
        import time

        deadline = time.monotonic() + self.ready_timeout_s
        ready: set[int] = set()
        while set(agents) - ready:
            left = deadline - time.monotonic()
            try:
                if left <= 0:
                    raise BusTimeout
                d = self._next_done(left)
            except BusTimeout:
                missing = ", ".join(process_name(a) for a in sorted(set(agents) - ready))
                raise ServiceError(f"clock: no READY from {missing} within {self.ready_timeout_s:g} s "
                                   f"(not started, or not on this bus?)") from None
            if d.agent in agents and d.status in (StepStatus.READY, StepStatus.RESUMED):
                ready.add(d.agent)
        # Each READY left its agent after that agent's subscriptions (the tick included) on the
        # same session; on a named bus also see each agent's inbox on the tick key.
        names = {CLOCK_NAME: 1, **{process_name(a): 1 for a in agents}}
        try:
            wait_for_named(self.bus, self.ep.tick_key, names, self.ready_timeout_s)
        except BusTimeout as exc:
            raise ServiceError(f"clock: the tick does not reach every agent: {exc}") from None

    def _wait_done(self, step: int, agents: list[int]) -> set[int]:
        """Every agent's StepDone(step); returns the seekers that are out (ARRIVED or FAILED)."""
        seen: dict[int, int] = {}
        while set(agents) - set(seen):
            try:
                d = self._next_done(self.timeout_s)
            except BusTimeout:
                missing = sorted(set(agents) - set(seen))
                raise ServiceError(f"clock: no step {step} report from agent(s) {missing} "
                                   f"within {self.timeout_s} s") from None
            if d.status in (StepStatus.RESUMED, StepStatus.VEHICLE_RESUMED):
                self._restarted(d, step, RunState.RUNNING, len(agents) + 1)
            elif d.step == step and d.status in _STEP_END:
                seen[d.agent] = d.status
        return {a for a, st in seen.items() if a != SUPPORTER_AGENT and st != StepStatus.OK}

    def _restarted(self, d: StepDone, step: int, state: RunState, inboxes: int) -> None:
        """A process came back from its checkpoint: note it; for an agent, re-publish the current tick
        once its new inbox (and every other) hears the tick key."""
        vehicle = d.status == StepStatus.VEHICLE_RESUMED
        name = process_name(d.agent, vehicle=vehicle)
        at = d.step if vehicle else step
        self.restarts.append({"process": name, "step": at})
        self._log(f"clock: {name} restarted from its checkpoint; step {at}")
        if vehicle:
            return
        try:
            if getattr(self.bus, "name", None) is not None:
                # RESUMED left after its new inbox was declared; see that inbox (by name) on the tick key.
                wait_for_named(self.bus, self.ep.tick_key, {name: 1}, self.timeout_s)
            else:
                self.bus.wait_for_subscribers(self.ep.tick_key, inboxes, self.timeout_s)
        except BusTimeout:
            raise ServiceError(f"clock: {name} resumed but its inbox does not hear the tick "
                               f"after {self.timeout_s} s") from None
        self.ep.tick(step, state)

    def _wait_reports(self, agents: list[int], step: int) -> dict[int, dict]:
        import time

        reports: dict[int, dict] = {}
        deadline = time.monotonic() + self.timeout_s
        while set(agents) - set(reports):
            try:
                agent, payload = self.ep.next_report(0.05)
            except BusTimeout:
                missing = sorted(set(agents) - set(reports))
                while True:  # a process restarted now still needs the FINISHED tick
                    try:
                        d = self._next_done(0)
                    except BusTimeout:
                        break
                    if d.status in (StepStatus.RESUMED, StepStatus.VEHICLE_RESUMED):
                        self._restarted(d, step, RunState.FINISHED, len(missing) + 1)
                if time.monotonic() > deadline:
                    raise ServiceError(f"clock: no final report from agent(s) {missing}") from None
                continue
            reports[agent] = payload  # validated (and authenticated when signing) by the endpoint
            deadline = time.monotonic() + self.timeout_s
        return reports

    def result(self, reports: dict[int, dict], steps: int) -> RunResult:
        spec = self.spec
        shape = spec.sc.occ.shape
        seekers = []
        for sid in spec.seeker_ids:
            r = reports[sid]
            seekers.append(SeekerResult(
                sid, tuple(r["start"]), tuple(r["goal"]), r["reached"], r["cost"], r["steps"], r["cells_received"],
                [tuple(c) for c in r["trajectory"]], _unpack(r["sensed"], bool, shape),
                _unpack(r["received"], bool, shape), _unpack(r["belief"], np.int16, shape),
                _unpack(r["known"], bool, shape)))
        sup = reports.get(SUPPORTER_AGENT)
        res = RunResult(spec.framework, spec.budget_cells if spec.policy == "milp" else None, spec.b0, spec.sc.name,
                        spec.trial, seekers, sup["cells_sent"] if sup else 0, steps,
                        [tuple(c) for c in sup["trajectory"]] if sup else [spec.team.supporter])
        res.wire_bytes = sup["wire_bytes"] if sup else 0
        res.extra.update(run_accounting(spec.policy, spec.exploration, spec.sc.params.n_h, len(spec.seeker_ids), steps,
                                        res.cells_sent, spec.b0, sup.get("exploration") if sup else None))
        res.extra["max_bits_per_period"] = sup["max_bits_per_period"] if sup else 0
        res.extra["budget_refused"] = sup["budget_refused"] if sup else 0
        link: dict = {}
        for r in reports.values():
            for k, v in r.get("radio", {}).items():
                link[k] = link.get(k, 0) + v
        link["cells_resent"] = sup["cells_resent"] if sup else 0
        link["cells_delivered"] = sum(s.cells_received for s in seekers)
        link["duplicates_ignored"] = sum(reports[sid].get("duplicates", 0) for sid in spec.seeker_ids)
        link["silent_periods"] = {str(sid): reports[sid]["silent_periods"] for sid in spec.seeker_ids
                                  if reports[sid].get("silent_periods")}
        if spec.sc.links is not None and not spec.sc.links.perfect:
            link["models"] = spec.sc.links.to_json()
        res.extra["link"] = link
        res.extra["processes"] = True
        res.wall_s = self.wall_s
        if self.ready_s is not None:
            res.extra["ready_s"] = self.ready_s
        res.extra["restarts"] = list(self.restarts)
        # Frames dropped before anything acted on them, per reason, over every receiver (as the
        # in-process run's ``rejections``); per process too, with what the recorder refused to log.
        by_process = {process_name(a): r.get("rejections", {}) for a, r in sorted(reports.items())}
        by_process["clock"] = _merged(self.ep.decoder.rejections)
        res.extra["rejections"] = _merged(*by_process.values())
        by_process["recorder"] = _merged(self.recorder_rejections)
        res.extra["rejections_by_process"] = by_process
        if self.rate_hz:
            lat = sorted(abs(x) * 1000 for x in self.tick_times) or [0.0]
            res.extra["timing"] = {
                "rate_hz": self.rate_hz, "ticks": len(self.tick_times), "overruns": self.overruns,
                "jitter_ms_mean": round(sum(lat) / len(lat), 3),
                "jitter_ms_p99": round(lat[min(len(lat) - 1, int(0.99 * len(lat)))], 3),
                "jitter_ms_max": round(lat[-1], 3),
            }
        return res
