"""Where to fly: the supporter's default path and utility-based exploration (Section III-C)."""
from __future__ import annotations

import copy
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from protocol.messages import Cell
from services.core.planning import concat_paths, plan_supporter, supporter_distance


def _lanes(size: int, n: int) -> list[int]:
    """Lane centres so that windows of n cells cover 0..size-1 (last lane clamped)."""
    half = n // 2
    if size <= n:
        return [size // 2]
    lanes = []
    c = half
    while c + half < size - 1:
        lanes.append(c)
        c += n
    lanes.append(size - 1 - half)
    return lanes


def lawnmower_waypoints(width: int, height: int, n_h: int) -> list[Cell]:
    """Way-points p_1..p_d of the default boustrophedon path, with p_d = p_1.

    Horizontal sweeps from the lower-left corner, lanes ``n_h`` apart so the
    supporter's window covers every cell once per period; the last lane is
    clamped to the map edge. The closing way-point repeats the first one, so
    the default path is periodic as the paper requires.
    """
    xs = _lanes(width, n_h)
    ys = _lanes(height, n_h)
    left, right = xs[0], xs[-1]
    wps: list[Cell] = []
    for i, y in enumerate(ys):
        a, b = (left, right) if i % 2 == 0 else (right, left)
        wps.append((a, y))
        if b != a:
            wps.append((b, y))
    if wps[-1] != wps[0]:
        wps.append(wps[0])
    return wps


def default_cycle(waypoints: Sequence[Cell]) -> tuple[list[Cell], list[int]]:
    """The dense default path pi_default and the index of each way-point in it.

    ``cells[i]`` is the i-th cell of one period (the closing way-point is not
    repeated); the supporter moving along it loops forever.
    """
    wps = list(waypoints)
    if len(wps) > 1 and wps[-1] == wps[0]:
        wps = wps[:-1]
    cells = [wps[0]]
    index = [0]
    for a, b in zip(wps, wps[1:] + wps[:1]):
        seg = plan_supporter(a, b)[1:]
        if b == wps[0]:
            seg = seg[:-1]  # do not repeat the first cell at the end of the period
            cells.extend(seg)
        else:
            cells.extend(seg)
            index.append(len(cells) - 1)
    return cells, index


def unexplored_waypoints(waypoints: Sequence[Cell], known) -> list[Cell]:
    """chi^s(t) = rho(pi_hat^s, m) ∩ M^h_u(t), eq. (7): the way-points the supporter has not explored.

    ``known`` is the supporter's explored set M^h_e as a ``[y, x]`` boolean grid;
    the seeker's order (towards its goal) is kept.
    """
    return [q for q in waypoints if not known[q[1], q[0]]]


def utility(epsilon: float, chi: Sequence[Cell], p_h: Cell, w1: float, w2: float) -> float:
    """Agent-specific utility U^s, eq. (8).

    ``chi`` = (q_1..q_v) ordered from the seeker towards its goal. The second
    term compares the spread of the way-points with how far the last one is
    from the supporter. ``q_v`` is unexplored by the supporter and ``p_h`` is
    always explored, so the denominator is never 0; it is guarded anyway.
    """
    q1, qv = chi[0], chi[-1]
    spread = math.dist(qv, q1)
    reach = math.dist(qv, p_h)
    return w1 * epsilon + w2 * spread / max(reach, 1e-9)


def select_waypoints(chis: Mapping[int, Sequence[Cell]], epsilons: Mapping[int, float], p_h: Cell,
                     w1: float, w2: float) -> tuple[int | None, tuple[Cell, ...]]:
    """chi*(t) = argmax over active seekers of U^s, eq. (9).

    Seekers with an empty chi^s take no part; ties go to the lowest seeker id.
    Returns (seeker id, chi*) or (None, ()) when every chi^s is empty.
    """
    best: tuple[float, int] | None = None
    best_sid = None
    for sid in sorted(chis):
        chi = chis[sid]
        if not chi:
            continue
        u = utility(epsilons[sid], chi, p_h, w1, w2)
        if best is None or u > best[0]:
            best = (u, sid)
            best_sid = sid
    if best_sid is None:
        return None, ()
    return best_sid, tuple(chis[best_sid])


def exploration_path(p_h: Cell, chi: Sequence[Cell]) -> list[Cell]:
    """pi^h_chi*(t), eq. (10): visit chi* in reverse order, q_v first, ending at q_1.

    The concatenation of optimal supporter paths p_h -> q_v -> ... -> q_1
    (excluding ``p_h``).
    """
    return concat_paths(p_h, list(reversed(chi)))


def serves(path: Sequence[Cell], chi: Sequence[Cell], n_h: int) -> bool:
    """Whether flying ``path`` explores every way-point of ``chi``.

    A way-point is explored when it falls in the supporter's n_h x n_h window at
    some cell of the path (Chebyshev distance <= n_h // 2). Our reading of
    "chi*(t) = chi*(t-1)" in eq. (11) (docs/decisions.md): the supporter's
    remaining exploration path still serves chi*(t).
    """
    if not chi:
        return True
    if not path:
        return False
    half = n_h // 2
    return all(any(abs(qx - x) <= half and abs(qy - y) <= half for x, y in path) for qx, qy in chi)


EXPLORATION_CASES = ("default", "keep", "new")
"""The three cases of eq. (11), as counted in result.json's ``exploration``."""


@dataclass
class ExplorationState:
    """The switch of eq. (11) and the return to the default path.

    ``mode`` is "default" or "explore"; ``queue`` holds the cells still to fly;
    ``cases`` counts the steps that took each case of eq. (11).
    """

    width: int
    height: int
    n_h: int
    lambda1: float
    mode: str = "default"
    sid_prev: int | None = None
    cases: dict[str, int] = field(default_factory=lambda: dict.fromkeys(EXPLORATION_CASES, 0))
    queue: list[Cell] = field(default_factory=list)
    cycle: list[Cell] = field(init=False)
    cycle_wp_index: list[int] = field(init=False)
    cycle_pos: int | None = field(init=False, default=None)
    waypoints: list[Cell] = field(init=False)

    def __post_init__(self) -> None:
        self.waypoints = lawnmower_waypoints(self.width, self.height, self.n_h)
        self.cycle, self.cycle_wp_index = default_cycle(self.waypoints)

    def _join_default(self, p_h: Cell) -> None:
        """Go to the closest default way-point and continue the default motion from it."""
        best = min(range(len(self.cycle_wp_index)),
                   key=lambda i: (supporter_distance(p_h, self.cycle[self.cycle_wp_index[i]], self.lambda1), i))
        target_idx = self.cycle_wp_index[best]
        self.queue = plan_supporter(p_h, self.cycle[target_idx])[1:]
        self.cycle_pos = target_idx
        self.mode = "default"

    def same_chi(self, sid: int | None, chi_star: Sequence[Cell]) -> bool:
        """chi*(t) = chi*(t-1) as eq. (11) means it (our reading, docs/decisions.md).

        The seeker re-samples its way-points every m cells from where it stands,
        so the literal tuple changes every step. The paper's intent is "the
        request the supporter is already flying for": the same seeker won the
        argmax of eq. (9), the supporter is still on its exploration path, and
        the rest of that path still brings every way-point of chi*(t) into the
        supporter's window (:func:`serves`).
        """
        return (sid is not None and sid == self.sid_prev and self.mode == "explore" and bool(self.queue)
                and serves(self.queue, chi_star, self.n_h))

    def decide(self, chi_star: tuple[Cell, ...], p_h: Cell, sid: int | None = None) -> str:
        """Apply eq. (11) for this step given chi*(t), its seeker and the supporter's position.

        Returns the case taken ("default", "keep" or "new") and counts it.
        """
        if not chi_star:
            case = "default"
            if self.mode != "default" or self.cycle_pos is None:
                self._join_default(p_h)
            sid = None
        elif self.same_chi(sid, chi_star):
            case = "keep"  # pi_chi*(t-1)
        else:
            case = "new"
            self.queue = exploration_path(p_h, chi_star)
            self.mode = "explore"
        self.sid_prev = sid
        self.cases[case] += 1
        return case

    def follow_default(self, p_h: Cell) -> None:
        """For the index-0 frameworks: the supporter never leaves its default path."""
        if self.cycle_pos is None:
            self._join_default(p_h)

    def upcoming(self, p_h: Cell, n: int) -> list[Cell]:
        """The next ``n`` cells the supporter would fly from ``p_h`` if nothing changed.

        A prediction (the state is not touched): the supporter service loads it
        into the UAV's mission so the vehicle flies on by itself.
        """
        ghost = copy.copy(self)
        ghost.queue = list(self.queue)
        out = []
        cur = p_h
        for _ in range(n):
            cur = ghost.next_cell(cur)
            out.append(cur)
        return out

    def next_cell(self, p_h: Cell) -> Cell:
        """Pop the next cell to fly to (stays put only on a one-cell map)."""
        if not self.queue:
            if self.mode == "explore":
                # Exploration path done: back to the default path.
                self._join_default(p_h)
            if not self.queue:
                if self.cycle_pos is None:
                    self._join_default(p_h)
                # On the default path: advance along the cycle.
                if not self.queue:
                    self.cycle_pos = (self.cycle_pos + 1) % len(self.cycle)
                    nxt = self.cycle[self.cycle_pos]
                    self.queue = plan_supporter(p_h, nxt)[1:] or []
        if not self.queue:
            return p_h
        return self.queue.pop(0)
