"""The lockstep in-process simulator.

Step order (one step = one period unit; documented in docs/decisions.md):

1. **sense** — the supporter senses its n_h x n_h window, every seeker its
   n_s x n_s window, at their current cells (ground truth from the world);
2. **arrive** — seekers standing on their goal leave the active set R_a(t),
   and so does a seeker whose belief holds no path to its goal (it gives up:
   unknown cells are planned as traversable, so more knowledge can only remove
   paths); the run ends when R_a is empty or the step limit is reached;
3. **request** — every active seeker plans pi_hat on its belief (eq. 4) and
   sends (eps, rho) of eqs. (5)-(6) to the supporter (every framework but UI);
4. **support** — the supporter decides where to fly (eqs. 7-11, index 1 only)
   and what to send (FI: its current observation; MILP: eqs. 12-15, every T
   steps): exactly one map-cell message per active seeker, possibly empty;
5. **receive** — seekers merge the received cells (they count as known);
6. **move** — each active seeker re-plans when its belief changed and moves
   one cell (4-connected); then the supporter moves one cell (8-connected).

Messages between agents go through a :class:`Transport`; the default passes the
values directly, ``protocol`` transports carry them as MAVLink 2 frames.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from protocol.messages import Cell, CellsAck, MapCells, PathRequest
from protocol.transport import DirectTransport
from services.core.scenario import FRAMEWORKS, Scenario, Team, scenario_b0
from services.core.seeker import Seeker
from services.core.supporter import Supporter, run_accounting
from sim_vehicles.world import World

SUPPORTER_ID = 0


class Transport(Protocol):
    """How messages travel between agents inside one process."""

    def send_request(self, req: PathRequest) -> None: ...
    def collect_requests(self, step: int) -> dict[int, PathRequest]: ...
    def send_cells(self, msg: MapCells) -> None: ...
    def collect_cells(self, seeker: int, step: int) -> list[MapCells]: ...
    def send_ack(self, ack: CellsAck) -> None: ...
    def collect_acks(self, step: int) -> list[CellsAck]: ...
    def set_step(self, step: int) -> None: ...


@dataclass
class SeekerResult:
    id: int
    start: Cell
    goal: Cell
    reached: bool
    cost: float
    steps: int
    cells_received: int
    trajectory: list[Cell] = field(repr=False)
    sensed: np.ndarray = field(repr=False)
    received: np.ndarray = field(repr=False)
    belief: np.ndarray = field(repr=False)
    known: np.ndarray = field(repr=False)


@dataclass
class RunResult:
    framework: str
    budget_cells: int | None
    b0_bits: int
    map: str
    trial: int | None
    seekers: list[SeekerResult]
    cells_sent: int
    steps: int
    supporter_trajectory: list[Cell] = field(repr=False)
    wire_bytes: int | None = None
    wall_s: float | None = None
    extra: dict = field(default_factory=dict)

    @property
    def total_cost(self) -> float:
        return float(sum(s.cost for s in self.seekers))

    @property
    def bits_sent(self) -> int:
        return self.cells_sent * self.b0_bits

    @property
    def all_reached(self) -> bool:
        return all(s.reached for s in self.seekers)

    def to_json(self) -> dict:
        """result.json; cells are the paper's 1-indexed (x, y)."""
        one = lambda c: [c[0] + 1, c[1] + 1]  # noqa: E731
        budget_bits = None if self.budget_cells is None else self.budget_cells * self.b0_bits
        out = {
            "framework": self.framework,
            "budget_cells": self.budget_cells,
            "budget_bits": budget_bits,
            "b0_bits": self.b0_bits,
            "map": self.map,
            "trial": self.trial,
            "seekers": [
                {"id": s.id, "start": one(s.start), "goal": one(s.goal), "reached": s.reached,
                 "cost": round(s.cost, 6), "steps": s.steps, "cells_received": s.cells_received}
                for s in self.seekers
            ],
            "total_cost": round(self.total_cost, 6),
            "cells_sent": self.cells_sent,
            "bits_sent": self.bits_sent,
            "wire_bytes": self.wire_bytes,
            "all_reached": self.all_reached,
            "steps": self.steps,
            "wall_s": self.wall_s,
        }
        out.update(self.extra)
        return out


def run_simulation(sc: Scenario, framework: str, budget_cells: int | None = None, *,
                   team: Team | None = None, trial: int | None = None,
                   transport: Transport | None = None,
                   recorder=None,
                   on_step: Callable[[int, dict], None] | None = None) -> RunResult:
    """Run one scenario under one framework to the end (all arrived or the step limit)."""
    if framework not in FRAMEWORKS:
        raise ValueError(f"unknown framework {framework!r}")
    policy, exploration = FRAMEWORKS[framework]
    team = team or sc.team
    p = sc.params
    b0 = scenario_b0(sc)
    world = World(sc.occ, p.phi_obs)
    transport = transport or DirectTransport()
    shape = sc.occ.shape
    seekers = [Seeker(i, s, g, shape, p) for i, (s, g) in enumerate(team.seekers, 1)]
    budget = budget_cells if policy == "milp" else None
    supporter = Supporter(shape, team.supporter, p, [s.sid for s in seekers], exploration, policy,
                          budget, b0, reliable=policy == "milp") if policy != "none" else None
    steps_taken = {s.sid: 0 for s in seekers}
    step = 0
    for step in range(sc.max_steps + 1):
        transport.set_step(step)  # frames the links held back are due now
        # 1. sense
        if supporter is not None:
            supporter.observe_patch(world.sense(SUPPORTER_ID, step, supporter.pos, p.n_h))
        for s in seekers:
            # Arrived seekers sense too: with n_s = 1 the goal cell (and its
            # cost, eq. 3) becomes known only once the seeker stands on it.
            if not s.failed:
                s.observe_patch(world.sense(s.sid, step, s.pos, p.n_s))
        # 2. arrive (or give up)
        for s in seekers:
            s.check_status()
        active = [s for s in seekers if s.active]
        if not active or step == sc.max_steps:
            break
        # 3. request (with the ack of what arrived so far, MILP's reliable delivery)
        if supporter is not None:
            for s in active:
                if policy == "milp":
                    ack = s.make_ack()
                    if ack is not None:
                        transport.send_ack(ack)
                transport.send_request(s.request(step))
        # 4. support
        if supporter is not None:
            requests = transport.collect_requests(step)
            for ack in transport.collect_acks(step):
                supporter.ack(ack.seeker, ack.seq, ack.bitmap)
            msgs, report = supporter.step(step, requests, [s.sid for s in active])
            for m in msgs:
                transport.send_cells(m)
            # 5. receive
            for s in active:
                for m in transport.collect_cells(s.sid, step):
                    s.receive_message(m, step)
                s.check_supporter(step)
        # 6. move
        for s in active:
            target = s.next_cell()
            if target is None:
                continue
            new, ok = world.ground_move(s.pos, target)
            if ok:
                s.moved(new)
                steps_taken[s.sid] += 1
            else:
                s.blocked(target)
        if supporter is not None:
            new, ok = world.air_move(supporter.pos, supporter.next_cell())
            supporter.moved(new)
        if recorder is not None:
            recorder.end_step(step, supporter, seekers)
        if on_step is not None:
            on_step(step, {"active": len(active)})
    if recorder is not None:
        recorder.end_step(step, supporter, seekers)  # the final sensing and arrivals
    results = [
        SeekerResult(s.sid, s.start, s.goal, s.arrived, s.travelled_cost(), steps_taken[s.sid],
                     s.cells_received, list(s.trajectory), s.sensed.copy(), s.received.copy(),
                     s.belief.copy(), s.known.copy())
        for s in seekers
    ]
    res = RunResult(framework, budget, b0, sc.name, trial, results,
                    supporter.cells_sent if supporter else 0, step,
                    list(supporter.trajectory) if supporter else [team.supporter])
    res.extra.update(run_accounting(policy, exploration, p.n_h, len(seekers), step, res.cells_sent, b0,
                                    supporter.nav.cases if supporter else None))
    res.extra["link"] = {
        **(transport.link_stats() if hasattr(transport, "link_stats") else {}),
        "cells_resent": supporter.cells_resent if supporter else 0,
        "cells_delivered": sum(s.cells_received for s in seekers),
        "duplicates_ignored": sum(s.duplicates for s in seekers),
        "silent_periods": {str(s.sid): s.silent_periods for s in seekers if s.silent_periods},
    }
    return res
