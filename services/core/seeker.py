"""A seeker (UGV): its belief map, its estimated path and its requests (Section III-B).

Pure state: the simulator or the seeker service feeds it observations and
received cells, asks it for a request and for its next move, and tells it
where the vehicle ended up.
"""
from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from protocol.messages import Cell, CellsAck, CellValue, MapCells, PathRequest, SensorPatch
from services.core.params import Params
from services.core.planning import SeekerPlanner, seeker_step_costs


def path_data(path: list[Cell], known: np.ndarray, m: int) -> list[Cell]:
    """Path data rho(pi_hat, m), eq. (5).

    ``path`` is pi_hat = (p(t), ..., p(t + l)); the way-points are
    ``p(t + m k)`` for ``k = 1 .. floor(l / m)``, minus the cells the seeker
    already knows, in order from the seeker towards its goal.
    """
    ell = len(path) - 1
    out = []
    for k in range(1, ell // m + 1):
        x, y = path[m * k]
        if not known[y, x]:
            out.append((x, y))
    return out


def path_uncertainty(path: list[Cell], known: np.ndarray) -> float:
    """Path uncertainty epsilon, eq. (6): the fraction of pi_hat in unexplored cells."""
    if not path:
        return 0.0
    xy = np.asarray(path, dtype=np.intp)
    unknown = len(path) - int(np.count_nonzero(known[xy[:, 1], xy[:, 0]]))
    return unknown / len(path)


@dataclass
class Plan:
    path: list[Cell]
    epsilon: float
    waypoints: list[Cell]


@dataclass
class Seeker:
    sid: int
    start: Cell
    goal: Cell
    shape: tuple[int, int]  # (H, W)
    params: Params
    pos: Cell = field(init=False)
    belief: np.ndarray = field(init=False, repr=False)
    known: np.ndarray = field(init=False, repr=False)
    sensed: np.ndarray = field(init=False, repr=False)
    received: np.ndarray = field(init=False, repr=False)
    trajectory: list[Cell] = field(init=False)
    cells_received: int = field(init=False, default=0)
    _plan: Plan | None = field(init=False, default=None, repr=False)
    _plan_key: tuple | None = field(init=False, default=None, repr=False)
    _version: int = field(init=False, default=0, repr=False)
    _planner: SeekerPlanner | None = field(init=False, default=None, repr=False)
    _dirty: list = field(init=False, default_factory=list, repr=False)
    """Row-major indices of cells whose belief may have changed since the planner last saw them."""

    def __post_init__(self) -> None:
        self.pos = self.start
        self.belief = np.zeros(self.shape, dtype=np.int16)
        self.known = np.zeros(self.shape, dtype=bool)
        self.sensed = np.zeros(self.shape, dtype=bool)
        self.received = np.zeros(self.shape, dtype=bool)
        self.trajectory = [self.start]

    received_seqs: set[int] = field(init=False, default_factory=set, repr=False)
    duplicates: int = field(init=False, default=0)
    _acked_upto: int = field(init=False, default=-1, repr=False)
    _acked_count: int = field(init=False, default=0, repr=False)
    last_heard: int | None = field(init=False, default=None)
    silent: bool = field(init=False, default=False)
    silent_periods: list[list[int]] = field(init=False, default_factory=list)
    failed: bool = field(init=False, default=False)
    """Gave up: its belief holds no path to the goal (permanent, see check_status)."""

    def __getstate__(self) -> dict:
        """Pickled (service checkpoints) without the planner: it is rebuilt from the belief,
        and its path depends on the belief alone, so a restored seeker plans the same."""
        state = self.__dict__.copy()
        state["_planner"] = None
        state["_dirty"] = []
        return state

    @property
    def arrived(self) -> bool:
        return self.pos == self.goal

    @property
    def active(self) -> bool:
        """In R_a(t): neither arrived nor given up."""
        return not self.arrived and not self.failed

    def check_status(self) -> None:
        """After sensing: give up for good when the belief has no path to the goal.

        Unknown cells are planned as traversable (phi_u <= phi_obs), so new
        knowledge can only remove paths: a seeker with none now never gets one.
        """
        if self.active and self.next_cell() is None:
            self.failed = True

    def _merge(self, cells: Iterable[CellValue], mask: np.ndarray) -> int:
        arr = np.asarray(cells if isinstance(cells, (list, tuple)) else list(cells), dtype=np.int64).reshape(-1, 3)
        if not len(arr):
            return 0
        h, w = self.shape
        o, x, y = arr[:, 0], arr[:, 1], arr[:, 2]
        inside = (x >= 0) & (x < w) & (y >= 0) & (y < h)
        o, x, y = o[inside], x[inside], y[inside]
        mask[y, x] = True
        diff = ~self.known[y, x] | (self.belief[y, x] != o)
        changed = int(np.count_nonzero(diff))
        if changed:
            # Later duplicates of a cell win, as in a loop over the cells.
            self.known[y, x] = True
            self.belief[y, x] = o
            self._version += 1
            if self._planner is not None:
                self._dirty.append(y[diff] * w + x[diff])
        return changed

    def observe(self, cells: Iterable[CellValue]) -> None:
        """Merge the seeker's own n_s x n_s sensing."""
        self._merge(cells, self.sensed)

    def observe_patch(self, patch: SensorPatch) -> None:
        """Merge a sensor patch (the same as ``observe(patch.cells())``, as one block)."""
        ys = slice(patch.y0, patch.y0 + patch.height)
        xs = slice(patch.x0, patch.x0 + patch.width)
        block = np.asarray(patch.values, dtype=self.belief.dtype).reshape(patch.height, patch.width)
        known = self.known[ys, xs]
        diff = ~known | (self.belief[ys, xs] != block)
        if diff.any():
            self._version += 1
            if self._planner is not None:
                dy, dx = np.nonzero(diff)
                self._dirty.append((dy + patch.y0) * self.shape[1] + (dx + patch.x0))
        known[...] = True
        self.belief[ys, xs] = block
        self.sensed[ys, xs] = True

    def receive(self, cells: Iterable[CellValue]) -> None:
        """Merge cells sent by the supporter; they count as known (Section III-B)."""
        cells = list(cells)
        self.cells_received += len(cells)
        self._merge(cells, self.received)

    def receive_message(self, msg: MapCells, step: int) -> None:
        """A map-cell message from the supporter: idempotent under duplication and reordering.

        Every message (an empty one too) shows the supporter is alive. Cells
        count once per message seq; a duplicate is ignored, a late one merged
        (its values are the truth, so merging is idempotent).
        """
        self.heard(step)
        if not msg.cells:
            return
        if msg.seq in self.received_seqs:
            self.duplicates += 1
            return
        self.received_seqs.add(msg.seq)
        self.receive(msg.cells)

    def heard(self, step: int) -> None:
        if self.silent:
            self.silent = False
            self.silent_periods[-1][1] = step - 1
        self.last_heard = step

    def check_supporter(self, step: int) -> None:
        """Deem the supporter silent after ``silence_steps`` steps without a message from it."""
        since = self.last_heard if self.last_heard is not None else -1
        if not self.silent and step - since > self.params.silence_steps:
            self.silent = True
            self.silent_periods.append([since + 1, step])
        elif self.silent:
            self.silent_periods[-1][1] = step

    def make_ack(self) -> CellsAck | None:
        """An ack of the newest message and the 32 before it, when something new arrived."""
        if not self.received_seqs:
            return None
        newest = max(self.received_seqs)
        if newest <= self._acked_upto and len(self.received_seqs) == self._acked_count:
            return None
        bitmap = 0
        for i in range(32):
            if newest - 1 - i in self.received_seqs:
                bitmap |= 1 << i
        self._acked_upto = newest
        self._acked_count = len(self.received_seqs)
        return CellsAck(self.sid, newest & 0xFFFF, bitmap)

    def plan(self) -> Plan:
        """The estimated optimal path pi_hat (eq. 4 on the belief), with eps and rho."""
        key = (self.pos, self._version)
        if self._plan is not None and self._plan_key == key:
            return self._plan
        path = self._planned_path()
        if path is None:
            # Unknown cells are optimistic, so this means the goal is walled in
            # by known obstacles: there is nothing to plan towards.
            path = [self.pos]
        self._plan = Plan(path, path_uncertainty(path, self.known), path_data(path, self.known, self.params.m))
        self._plan_key = key
        return self._plan

    def _planned_path(self) -> list[Cell] | None:
        """Eq. (4) on the belief, by the incremental planner fed only the cells that changed.

        The path is a function of the belief alone (the planner's canonical tie-break), so
        replanning after any sequence of updates equals planning from scratch.
        """
        p = self.params
        if self._planner is None:
            costs = seeker_step_costs(self.belief, self.known, p.phi_obs, p.phi_u, p.lambda1)
            self._planner = SeekerPlanner(costs, self.goal)
            self._dirty.clear()
        elif self._dirty:
            idx = np.unique(np.concatenate(self._dirty)) if len(self._dirty) > 1 else self._dirty[0]
            self._dirty.clear()
            # seeker_step_costs (eq. 1) on just these cells
            occ = np.where(self.known.ravel()[idx], self.belief.ravel()[idx], p.phi_u).astype(np.float64)
            costs = occ + p.lambda1
            costs[occ > p.phi_obs] = np.inf
            self._planner.update(idx, costs)
        return self._planner.plan(self.pos)

    def request(self, step: int) -> PathRequest:
        plan = self.plan()
        return PathRequest(self.sid, step, plan.epsilon, self.goal, tuple(plan.waypoints), self.pos)

    def next_cell(self) -> Cell | None:
        """The next cell along the (re)planned path, or None when stuck or arrived."""
        if self.arrived:
            return None
        path = self.plan().path
        return path[1] if len(path) > 1 else None

    def moved(self, pos: Cell) -> None:
        self.pos = pos
        self.trajectory.append(pos)

    def blocked(self, cell: Cell) -> None:
        """The vehicle refused to enter ``cell``: it is an obstacle (known as phi_max)."""
        self._merge([(self.params.phi_max, cell[0], cell[1])], self.sensed)

    def travelled_cost(self) -> float:
        """Eq. (3) over the trajectory, with the occupancy the seeker sensed on the way."""
        p = self.params
        total = 0.0
        for a, b in zip(self.trajectory, self.trajectory[1:]):
            if a != b:
                total += float(self.belief[b[1], b[0]]) + p.lambda1
        return total
