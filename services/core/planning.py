"""Path planning for seekers and the supporter (Section III-A, eqs. 1-4).

Every planner is deterministic: for the same inputs it returns the same
path, so the in-process simulator and the separate processes agree cell for
cell. Tie-breaks (documented in docs/decisions.md):

* seekers (:class:`SeekerPlanner`, incremental): the path is a function of
  the cost map alone, not of the search history: from each cell, the first of
  the neighbours +x, -x, +y, -y that lies on an optimal path to the goal
  (``cost[v] + d(v) == d(u)``, with ``d`` the exact float64 cost-to-goal).
  So a seeker that replans after many updates, one that plans from scratch
  (a restarted service) and the oracle :func:`plan_seeker_canonical` agree.
* seeker A* (:func:`plan_seeker`, one-shot, kept as a second oracle): among
  equal ``f`` the node pushed first wins; neighbours are pushed in the order
  +x, -x, +y, -y.
* supporter: diagonal moves first, then straight (one of the octile-optimal
  paths; occupancy is ignored by eq. 2, so no search is needed).
"""
from __future__ import annotations

import heapq
import math
import warnings
from collections.abc import Sequence

import numpy as np

try:
    from services.core import _astar
except ImportError:  # not compiled: plan_seeker falls back to plan_seeker_reference
    _astar = None
try:
    from services.core import _dstar
except ImportError:  # not compiled: SeekerPlanner falls back to _DStarPy
    _dstar = None

Cell = tuple[int, int]

SQRT2 = math.sqrt(2.0)


def seeker_step_costs(belief: np.ndarray, known: np.ndarray, phi_obs: float, phi_u: float,
                      lambda1: float) -> np.ndarray:
    """Cost of *entering* each cell for a seeker, eq. (1).

    ``c(p, p') = o_p' + lambda1`` if ``o_p' <= phi_obs`` else infinity, where
    unknown cells (``known`` False) are planned with ``o = phi_u``.
    Returns a float array shaped like ``belief`` (``[y, x]``).
    """
    occ = np.where(known, belief, phi_u).astype(np.float64)
    cost = occ + lambda1
    cost[occ > phi_obs] = np.inf
    return cost


def path_cost(step_costs: np.ndarray, path: Sequence[Cell]) -> float:
    """Cost of a path, eq. (3): the sum of the costs of the cells entered."""
    return float(sum(step_costs[y, x] for (x, y) in path[1:]))


def _check_ends(step_costs: np.ndarray, start: Cell, goal: Cell) -> tuple[int, int]:
    """The map's (H, W); ValueError when start or goal is off it."""
    h, w = step_costs.shape
    if not (0 <= start[0] < w and 0 <= start[1] < h and 0 <= goal[0] < w and 0 <= goal[1] < h):
        raise ValueError(f"start {start} or goal {goal} outside the {w}x{h} map")
    return h, w


def plan_seeker(step_costs: np.ndarray, start: Cell, goal: Cell, lambda1: float) -> list[Cell] | None:
    """Optimal 4-connected seeker path, eq. (4), by A* with a Manhattan heuristic.

    ``step_costs`` comes from :func:`seeker_step_costs`. Every move costs at
    least ``lambda1``, so ``lambda1 * manhattan`` is admissible and consistent
    and A* returns a path of minimum eq. (3) cost. Returns the cell list from
    ``start`` to ``goal`` inclusive, or None when the goal cannot be reached.

    Runs the compiled port (``services.core._astar``) of
    :func:`plan_seeker_reference`: the same pops, pushes and double
    arithmetic, hence the same path, tie-breaks included. Without the
    extension it warns once and runs the reference.
    """
    h, w = _check_ends(step_costs, start, goal)
    sx, sy = start
    gx, gy = goal
    if start == goal:
        return [start]
    if _astar is None or step_costs.dtype.kind not in "biuf":
        if _astar is None:
            _warn_no_extension()
        return plan_seeker_reference(step_costs, start, goal, lambda1)
    costs = np.ascontiguousarray(step_costs, dtype=np.float64)
    return _astar.plan(costs, w, h, int(sx), int(sy), int(gx), int(gy), float(lambda1))


_warned = False  # services.core._astar's warning was given
_warned_dstar = False  # services.core._dstar's


def _warn_no_extension(module: str = "services.core._astar", what: str = "the seeker A*") -> None:
    global _warned, _warned_dstar
    flag = "_warned" if module.endswith("_astar") else "_warned_dstar"
    if not globals()[flag]:
        globals()[flag] = True
        warnings.warn(f"{module} is not built (pip install -e . compiles it): "
                      f"{what} runs in pure Python, 10-40x slower", RuntimeWarning, stacklevel=3)


def plan_seeker_reference(step_costs: np.ndarray, start: Cell, goal: Cell, lambda1: float) -> list[Cell] | None:
    """Optimal 4-connected seeker path, eq. (4), by A* with a Manhattan heuristic (pure Python).

    The oracle of :func:`plan_seeker`, which runs the same algorithm compiled.

    ``step_costs`` comes from :func:`seeker_step_costs`. Every move costs at
    least ``lambda1``, so ``lambda1 * manhattan`` is admissible and consistent
    and A* returns a path of minimum eq. (3) cost. Returns the cell list from
    ``start`` to ``goal`` inclusive, or None when the goal cannot be reached.
    """
    h, w = _check_ends(step_costs, start, goal)
    sx, sy = start
    gx, gy = goal
    if start == goal:
        return [start]
    costs = step_costs.ravel().tolist()
    n = w * h
    inf = math.inf
    g = [inf] * n
    parent = [-1] * n
    closed = bytearray(n)
    s = sy * w + sx
    t = gy * w + gx
    g[s] = 0.0
    counter = 0
    heap = [(lambda1 * (abs(sx - gx) + abs(sy - gy)), 0, s)]
    push, pop = heapq.heappush, heapq.heappop
    while heap:
        _, _, u = pop(heap)
        if closed[u]:
            continue
        if u == t:
            break
        closed[u] = 1
        gu = g[u]
        ux, uy = u % w, u // w
        for v, vx, vy in (
            (u + 1, ux + 1, uy) if ux + 1 < w else (-1, 0, 0),
            (u - 1, ux - 1, uy) if ux > 0 else (-1, 0, 0),
            (u + w, ux, uy + 1) if uy + 1 < h else (-1, 0, 0),
            (u - w, ux, uy - 1) if uy > 0 else (-1, 0, 0),
        ):
            if v < 0 or closed[v]:
                continue
            c = costs[v]
            if c == inf:
                continue
            nv = gu + c
            if nv < g[v]:
                g[v] = nv
                parent[v] = u
                counter += 1
                push(heap, (nv + lambda1 * (abs(vx - gx) + abs(vy - gy)), counter, v))
    if g[t] == inf:
        return None
    path = []
    u = t
    while u != -1:
        path.append((u % w, u // w))
        u = parent[u]
    path.reverse()
    return path


def _check_positive(costs: np.ndarray) -> None:
    if not np.all(costs > 0):  # NaN fails too
        i = int(np.flatnonzero(~(costs > 0))[0])
        raise ValueError(f"cell costs must be > 0 (or inf); index {i} is {costs.ravel()[i]!r}")


class SeekerPlanner:
    """Incremental exact seeker planner, eq. (4): D* Lite with a zero heuristic.

    The seeker's goal is fixed and each step changes only the cells it sensed
    and the cells it received, so the search is kept and repaired instead of
    redone: D* Lite (Koenig & Likhachev, AAAI 2002), i.e. Lifelong Planning A*
    on the reversed grid, from the goal. ``g`` converges to the exact float64
    cost-to-goal ``d(u) = min_v (cost[v] + d(v))`` over the 4-neighbours
    (eqs. 1 and 3); work is proportional to the cells whose cost-to-goal the
    update changes, up to the start's. The heuristic is zero: the paper's
    ``lambda1 * manhattan`` is worth ``lambda1`` a cell where an unknown cell
    costs ``phi_u + lambda1``, and without one the queue's keys do not depend
    on where the seeker stands (no key modifier as it moves).

    The path is canonical (see the module docstring): :func:`plan_seeker_canonical`
    computes the same one from scratch. ``step_costs`` comes from
    :func:`seeker_step_costs`; costs must be > 0 or inf. Runs the compiled
    ``services.core._dstar`` when built (``compiled=None``), else (or with
    ``compiled=False``) the pure-Python port :class:`_DStarPy`.
    """

    def __init__(self, step_costs: np.ndarray, goal: Cell, *, compiled: bool | None = None) -> None:
        costs = np.ascontiguousarray(step_costs, dtype=np.float64)
        if costs.ndim != 2:
            raise ValueError(f"step_costs must be a 2-D grid, got shape {costs.shape}")
        h, w = costs.shape
        if not (0 <= goal[0] < w and 0 <= goal[1] < h):
            raise ValueError(f"goal {goal} outside the {w}x{h} map")
        _check_positive(costs)
        self.shape = (h, w)
        self.goal = (int(goal[0]), int(goal[1]))
        if compiled is None:
            compiled = _dstar is not None
            if not compiled:
                _warn_no_extension("services.core._dstar", "the seeker planner")
        if compiled and _dstar is None:
            raise RuntimeError("services.core._dstar is not built")
        self.compiled = bool(compiled)
        impl = _dstar.Planner if compiled else _DStarPy
        self._impl = impl(costs, w, h, self.goal[0], self.goal[1])

    def update(self, indices, costs) -> None:
        """New entry costs of some cells: ``indices`` row-major (``y * W + x``), ``costs`` > 0 or inf."""
        idx = np.ascontiguousarray(indices, dtype=np.int64).ravel()
        val = np.ascontiguousarray(costs, dtype=np.float64).ravel()
        if idx.shape != val.shape:
            raise ValueError(f"{idx.size} indices but {val.size} costs")
        if idx.size:
            self._impl.update(idx, val)

    def update_cells(self, step_costs: np.ndarray, cells_mask: np.ndarray) -> None:
        """Take the costs of the cells under ``cells_mask`` from a full cost grid."""
        idx = np.flatnonzero(cells_mask)
        self.update(idx, np.asarray(step_costs, dtype=np.float64).ravel()[idx])

    def plan(self, start: Cell) -> list[Cell] | None:
        """The canonical optimal path from ``start`` to the goal (inclusive), None if unreachable."""
        h, w = self.shape
        if not (0 <= start[0] < w and 0 <= start[1] < h):
            raise ValueError(f"start {start} or goal {self.goal} outside the {w}x{h} map")
        return self._impl.plan(int(start[0]), int(start[1]))

    def distance(self, start: Cell) -> float:
        """The eq. (3) cost of the optimal path from ``start`` (inf when unreachable)."""
        return float(self._impl.distance(int(start[0]), int(start[1])))

    def stats(self) -> dict:
        """``expanded``: cells taken from the queue so far; ``queued``: inconsistent cells waiting."""
        return self._impl.stats()


class _DStarPy:
    """The pure-Python D* Lite of :class:`SeekerPlanner` (``services/core/_dstar.c`` is its port).

    A lazy-deletion heap of ``(key, node)``; an entry is live when its key is
    the node's current ``min(g, rhs)`` and the node is inconsistent. The
    order of expansions does not change the fixed point, so the results equal
    the compiled planner's exactly.
    """

    def __init__(self, costs: np.ndarray, w: int, h: int, gx: int, gy: int) -> None:
        self.w, self.h, self.n = w, h, w * h
        self.cost = costs.ravel().tolist()
        inf = math.inf
        self.g = [inf] * self.n
        self.rhs = [inf] * self.n
        self.goal = gy * w + gx
        self.rhs[self.goal] = 0.0
        self.heap: list[tuple[float, int]] = []
        self.expanded = 0
        self._fix(self.goal)

    def _nb(self, u: int) -> list[int]:
        w = self.w
        x, y = u % w, u // w
        out = []
        if x + 1 < w:
            out.append(u + 1)
        if x > 0:
            out.append(u - 1)
        if y + 1 < self.h:
            out.append(u + w)
        if y > 0:
            out.append(u - w)
        return out

    def _fix(self, u: int) -> None:
        g, r = self.g[u], self.rhs[u]
        if g != r:
            heapq.heappush(self.heap, (min(g, r), u))

    def _update_vertex(self, u: int) -> None:
        if u == self.goal:
            return
        cost, g = self.cost, self.g
        self.rhs[u] = min((cost[v] + g[v] for v in self._nb(u)), default=math.inf)
        self._fix(u)

    def _top(self) -> tuple[float, int] | None:
        heap, g, rhs = self.heap, self.g, self.rhs
        while heap:
            key, u = heap[0]
            gu, ru = g[u], rhs[u]
            if gu != ru and key == min(gu, ru):
                return key, u
            heapq.heappop(heap)
        return None

    def _compute(self, s: int) -> None:
        g, rhs, cost = self.g, self.rhs, self.cost
        while True:
            top = self._top()
            if top is None or top[0] > g[s]:
                return
            _, u = heapq.heappop(self.heap)
            self.expanded += 1
            if g[u] > rhs[u]:
                g[u] = rhs[u]
                via = cost[u] + g[u]
                for v in self._nb(u):
                    if v != self.goal and via < rhs[v]:
                        rhs[v] = via
                        self._fix(v)
            else:
                via = cost[u] + g[u]
                g[u] = math.inf
                self._update_vertex(u)
                for v in self._nb(u):
                    if v != self.goal and rhs[v] == via:
                        self._update_vertex(v)

    def update(self, idx: np.ndarray, val: np.ndarray) -> None:
        if idx.size and (idx.min() < 0 or idx.max() >= self.n):
            raise ValueError("update: index outside the map")
        _check_positive(val)
        cost, g, rhs = self.cost, self.g, self.rhs
        for i, c in zip(idx.tolist(), val.tolist()):
            old = cost[i]
            if old == c:
                continue
            cost[i] = c
            gi = g[i]
            for v in self._nb(i):
                if v == self.goal:
                    continue
                if c < old:
                    if c + gi < rhs[v]:
                        rhs[v] = c + gi
                        self._fix(v)
                elif rhs[v] == old + gi:
                    self._update_vertex(v)

    def plan(self, sx: int, sy: int) -> list[Cell] | None:
        s = sy * self.w + sx
        self._compute(s)
        g, cost, w = self.g, self.cost, self.w
        if g[s] == math.inf:
            return None
        path = [(sx, sy)]
        u = s
        while u != self.goal:
            gu = g[u]
            for v in self._nb(u):
                if g[v] < gu and cost[v] + g[v] == gu:
                    u = v
                    break
            else:
                raise RuntimeError("no descent from a settled cell (planner invariant broken)")
            path.append((u % w, u // w))
        return path

    def distance(self, sx: int, sy: int) -> float:
        s = sy * self.w + sx
        self._compute(s)
        return self.g[s]

    def stats(self) -> dict:
        return {"expanded": self.expanded, "queued": sum(1 for k, u in self.heap
                                                          if self.g[u] != self.rhs[u] and k == min(self.g[u], self.rhs[u]))}


def cost_to_goal(step_costs: np.ndarray, goal: Cell) -> np.ndarray:
    """The exact float64 cost-to-goal of every cell, by plain Dijkstra from ``goal`` (pure Python).

    ``d(u) = min_v (cost[v] + d(v))`` over the 4-neighbours, ``d(goal) = 0``,
    inf where the goal cannot be reached: eq. (3)'s optimum from every start.
    """
    h, w = step_costs.shape
    cost = step_costs.ravel().tolist()
    inf = math.inf
    d = [inf] * (w * h)
    t = goal[1] * w + goal[0]
    d[t] = 0.0
    heap = [(0.0, t)]
    while heap:
        du, u = heapq.heappop(heap)
        if du != d[u]:
            continue
        x, y = u % w, u // w
        for ok, v in ((x + 1 < w, u + 1), (x > 0, u - 1), (y + 1 < h, u + w), (y > 0, u - w)):
            if ok:
                nv = cost[u] + du
                if nv < d[v]:
                    d[v] = nv
                    heapq.heappush(heap, (nv, v))
    return np.array(d).reshape(h, w)


def plan_seeker_canonical(step_costs: np.ndarray, start: Cell, goal: Cell) -> list[Cell] | None:
    """The seekers' path from scratch: plain Dijkstra from the goal, then the canonical descent.

    The oracle of :class:`SeekerPlanner` (the same path, however many updates
    that planner went through). From each cell the path takes the first of
    +x, -x, +y, -y with ``cost[v] + d(v) == d(u)`` and ``d(v) < d(u)``.
    """
    h, w = _check_ends(step_costs, start, goal)
    costs = np.asarray(step_costs, dtype=np.float64)
    _check_positive(costs)
    d = cost_to_goal(costs, goal)
    if d[start[1], start[0]] == math.inf:
        return None
    path = [tuple(start)]
    x, y = start
    while (x, y) != tuple(goal):
        du = d[y, x]
        for vx, vy in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
            if 0 <= vx < w and 0 <= vy < h and d[vy, vx] < du and costs[vy, vx] + d[vy, vx] == du:
                x, y = vx, vy
                break
        else:
            raise RuntimeError("no descent from a reachable cell")
        path.append((x, y))
    return path


def supporter_step_cost(a: Cell, b: Cell, lambda1: float) -> float:
    """Supporter edge cost, eq. (2): lambda1 lateral, lambda1*sqrt(2) diagonal."""
    return lambda1 * (SQRT2 if a[0] != b[0] and a[1] != b[1] else 1.0)


def supporter_distance(a: Cell, b: Cell, lambda1: float) -> float:
    """Optimal eq. (3) cost between two cells for the supporter (octile distance)."""
    dx, dy = abs(a[0] - b[0]), abs(a[1] - b[1])
    return lambda1 * (SQRT2 * min(dx, dy) + abs(dx - dy))


def plan_supporter(start: Cell, goal: Cell) -> list[Cell]:
    """An optimal 8-connected supporter path, eq. (4) with the cost of eq. (2).

    Occupancy does not matter to the aerial supporter, so the octile-optimal
    path is built directly: diagonal moves first, then straight ones. Returns
    the cells from ``start`` to ``goal`` inclusive.
    """
    x, y = start
    gx, gy = goal
    path = [start]
    while (x, y) != (gx, gy):
        x += (gx > x) - (gx < x)
        y += (gy > y) - (gy < y)
        path.append((x, y))
    return path


def concat_paths(start: Cell, waypoints: Sequence[Cell]) -> list[Cell]:
    """Concatenate optimal supporter paths start -> w1 -> w2 -> ... (excluding ``start``)."""
    out: list[Cell] = []
    cur = start
    for wp in waypoints:
        seg = plan_supporter(cur, wp)
        out.extend(seg[1:])
        cur = wp
    return out
