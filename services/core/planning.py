"""Path planning for seekers and the supporter (Section III-A, eqs. 1-4).

Both planners are deterministic: for the same inputs they return the same
path, so the in-process simulator and the separate processes agree cell for
cell. Tie-breaks (documented in docs/decisions.md):

* seeker A*: among equal ``f`` the node pushed first wins; neighbours are
  pushed in the order +x, -x, +y, -y.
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


_warned = False


def _warn_no_extension() -> None:
    global _warned
    if not _warned:
        _warned = True
        warnings.warn("services.core._astar is not built (pip install -e . compiles it): "
                      "the seeker A* runs in pure Python, 10-40x slower", RuntimeWarning, stacklevel=3)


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
