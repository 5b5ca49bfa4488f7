"""Planners of Section III-A against plain Dijkstra oracles (eqs. 1-4)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from services.core.planning import (
    concat_paths,
    path_cost,
    plan_seeker,
    plan_supporter,
    seeker_step_costs,
    supporter_distance,
    supporter_step_cost,
)

SQRT2 = math.sqrt(2.0)


def enter_costs_by_hand(belief, known, phi_obs, phi_u, lambda1):
    """Eq. (1) written out cell by cell: unknown cells are planned as phi_u."""
    h, w = belief.shape
    out = np.empty((h, w))
    for y in range(h):
        for x in range(w):
            o = float(belief[y, x]) if known[y, x] else float(phi_u)
            out[y, x] = o + lambda1 if o <= phi_obs else math.inf
    return out


def grid_graph(h, w, moves, weight):
    """Directed grid graph; weight(u_cell, v_cell) -> cost or inf (no edge)."""
    rows, cols, vals = [], [], []
    for y in range(h):
        for x in range(w):
            for dx, dy in moves:
                vx, vy = x + dx, y + dy
                if 0 <= vx < w and 0 <= vy < h:
                    c = weight((x, y), (vx, vy))
                    if math.isfinite(c):
                        rows.append(y * w + x)
                        cols.append(vy * w + vx)
                        vals.append(c)
    return csr_matrix((vals, (rows, cols)), shape=(h * w, h * w))


MOVES4 = ((1, 0), (-1, 0), (0, 1), (0, -1))
MOVES8 = MOVES4 + ((1, 1), (1, -1), (-1, 1), (-1, -1))


def seeker_oracle(costs, start, goal):
    h, w = costs.shape
    g = grid_graph(h, w, MOVES4, lambda a, b: costs[b[1], b[0]])
    d = dijkstra(g, directed=True, indices=start[1] * w + start[0])
    return float(d[goal[1] * w + goal[0]])


@st.composite
def seeker_problems(draw):
    h = draw(st.integers(1, 7))
    w = draw(st.integers(1, 7))
    phi_obs = draw(st.integers(0, 100))
    phi_u = draw(st.integers(0, phi_obs))
    lambda1 = draw(st.sampled_from([0.5, 1.0, 2.5, 7.0]))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    # Mix of free, middling and obstacle cells; some unknown (their stored
    # belief value must be ignored, so it is random too, often > phi_obs).
    belief = rng.choice([0, 10, 45, 50, 51, 80, 100], size=(h, w)).astype(np.int16)
    known = rng.random((h, w)) < draw(st.floats(0.0, 1.0))
    start = (draw(st.integers(0, w - 1)), draw(st.integers(0, h - 1)))
    goal = (draw(st.integers(0, w - 1)), draw(st.integers(0, h - 1)))
    return belief, known, phi_obs, phi_u, lambda1, start, goal


def test_step_costs_hand_checked():
    belief = np.array([[0, 60], [50, 100]], dtype=np.int16)
    known = np.array([[True, True], [True, False]])
    c = seeker_step_costs(belief, known, phi_obs=50, phi_u=20, lambda1=1.0)
    # (0,0) free: 0+1; (1,0) 60 > 50: inf; (0,1) 50 <= 50: 51; (1,1) unknown -> phi_u: 21
    assert c[0, 0] == 1.0 and math.isinf(c[0, 1]) and c[1, 0] == 51.0 and c[1, 1] == 21.0


def test_plan_seeker_hand_checked_detour():
    # 3x3, middle column obstacle except the top: the only way round is over the top.
    belief = np.array([[0, 100, 0],
                       [0, 100, 0],
                       [0, 0, 0]], dtype=np.int16)  # row 0 = bottom
    known = np.ones_like(belief, dtype=bool)
    c = seeker_step_costs(belief, known, 50, 50, 1.0)
    path = plan_seeker(c, (0, 0), (2, 0), 1.0)
    assert path == [(0, 0), (0, 1), (0, 2), (1, 2), (2, 2), (2, 1), (2, 0)]
    assert path_cost(c, path) == 6.0


def test_plan_seeker_prefers_cheap_cells_over_short_paths():
    # Straight line through 40-occupancy cells (cost 3*41) vs a 2-cell detour of free cells.
    belief = np.array([[0, 40, 40, 40, 0],
                       [0, 0, 0, 0, 0]], dtype=np.int16)
    known = np.ones_like(belief, dtype=bool)
    c = seeker_step_costs(belief, known, 50, 50, 1.0)
    path = plan_seeker(c, (0, 0), (4, 0), 1.0)
    assert path_cost(c, path) == 6.0
    assert all(belief[y, x] == 0 for x, y in path)


def test_start_equals_goal_and_out_of_map():
    c = np.ones((3, 3))
    assert plan_seeker(c, (1, 1), (1, 1), 1.0) == [(1, 1)]
    with pytest.raises(ValueError):
        plan_seeker(c, (0, 0), (3, 0), 1.0)


@settings(max_examples=150, deadline=None)
@given(seeker_problems())
def test_plan_seeker_matches_dijkstra(problem):
    belief, known, phi_obs, phi_u, lambda1, start, goal = problem
    costs = seeker_step_costs(belief, known, phi_obs, phi_u, lambda1)
    by_hand = enter_costs_by_hand(belief, known, phi_obs, phi_u, lambda1)
    np.testing.assert_array_equal(costs, by_hand)
    best = seeker_oracle(by_hand, start, goal)
    path = plan_seeker(costs, start, goal, lambda1)
    if math.isinf(best):
        assert path is None
        return
    assert path is not None
    assert path[0] == start and path[-1] == goal
    for (ax, ay), (bx, by) in zip(path, path[1:]):
        assert abs(ax - bx) + abs(ay - by) == 1  # 4-connected, no stalls
    h, w = belief.shape
    for x, y in path[1:]:
        assert 0 <= x < w and 0 <= y < h
        o = belief[y, x] if known[y, x] else phi_u
        assert o <= phi_obs  # never enters a cell above phi_obs
    # eq. (3) along the returned path, from scratch, equals the optimum
    cost = sum((belief[y, x] if known[y, x] else phi_u) + lambda1 for x, y in path[1:])
    assert cost == pytest.approx(best, rel=1e-9, abs=1e-9)
    assert path_cost(costs, path) == pytest.approx(best, rel=1e-9, abs=1e-9)


@settings(max_examples=60, deadline=None)
@given(st.integers(2, 8), st.integers(2, 8), st.integers(0, 2**32 - 1))
def test_unknown_cells_are_optimistic(h, w, seed):
    """With nothing known, every cell is planned as phi_u: cost = manhattan*(phi_u+lambda1)."""
    rng = np.random.default_rng(seed)
    belief = np.full((h, w), 100, dtype=np.int16)  # stale values that must be ignored
    known = np.zeros((h, w), dtype=bool)
    s = (int(rng.integers(w)), int(rng.integers(h)))
    g = (int(rng.integers(w)), int(rng.integers(h)))
    c = seeker_step_costs(belief, known, 50, 30, 2.0)
    path = plan_seeker(c, s, g, 2.0)
    manhattan = abs(s[0] - g[0]) + abs(s[1] - g[1])
    assert len(path) == manhattan + 1
    assert path_cost(c, path) == pytest.approx(manhattan * 32.0)


def test_walled_goal_is_none():
    belief = np.zeros((5, 5), dtype=np.int16)
    belief[1:4, 1:4] = 100
    belief[2, 2] = 0
    known = np.ones_like(belief, dtype=bool)
    c = seeker_step_costs(belief, known, 50, 50, 1.0)
    assert plan_seeker(c, (0, 0), (2, 2), 1.0) is None
    # An unknown cell in the wall opens it (planned as phi_u <= phi_obs).
    known[2, 1] = False
    c = seeker_step_costs(belief, known, 50, 50, 1.0)
    path = plan_seeker(c, (0, 0), (2, 2), 1.0)
    assert path is not None and (1, 2) in path


def test_plan_seeker_is_deterministic():
    rng = np.random.default_rng(3)
    belief = rng.choice([0, 10, 100], size=(12, 12)).astype(np.int16)
    belief[0, 0] = belief[11, 11] = 0
    known = rng.random((12, 12)) < 0.7
    c = seeker_step_costs(belief, known, 50, 50, 1.0)
    assert plan_seeker(c, (0, 0), (11, 11), 1.0) == plan_seeker(c.copy(), (0, 0), (11, 11), 1.0)


# --- supporter, eq. (2) ---------------------------------------------------


def supporter_oracle(a, b, lambda1, pad=1):
    x0, y0 = min(a[0], b[0]) - pad, min(a[1], b[1]) - pad
    w = abs(a[0] - b[0]) + 1 + 2 * pad
    h = abs(a[1] - b[1]) + 1 + 2 * pad

    def weight(u, v):
        return lambda1 * (SQRT2 if u[0] != v[0] and u[1] != v[1] else 1.0)

    g = grid_graph(h, w, MOVES8, weight)
    d = dijkstra(g, directed=True, indices=(a[1] - y0) * w + (a[0] - x0))
    return float(d[(b[1] - y0) * w + (b[0] - x0)])


def test_supporter_step_cost_eq2():
    assert supporter_step_cost((0, 0), (1, 0), 2.0) == 2.0
    assert supporter_step_cost((0, 0), (0, -1), 2.0) == 2.0
    assert supporter_step_cost((0, 0), (1, 1), 2.0) == pytest.approx(2.0 * SQRT2)


def test_plan_supporter_hand_checked():
    assert plan_supporter((0, 0), (3, 1)) == [(0, 0), (1, 1), (2, 1), (3, 1)]
    assert plan_supporter((2, 2), (2, 2)) == [(2, 2)]
    assert supporter_distance((0, 0), (3, 1), 1.0) == pytest.approx(SQRT2 + 2)


cells = st.tuples(st.integers(0, 12), st.integers(0, 12))


@settings(max_examples=120, deadline=None)
@given(cells, cells, st.sampled_from([0.5, 1.0, 3.0]))
def test_plan_supporter_matches_octile_dijkstra(a, b, lambda1):
    path = plan_supporter(a, b)
    assert path[0] == a and path[-1] == b
    for u, v in zip(path, path[1:]):
        assert max(abs(u[0] - v[0]), abs(u[1] - v[1])) == 1  # 8-connected, no stalls
    lo_x, hi_x = sorted((a[0], b[0]))
    lo_y, hi_y = sorted((a[1], b[1]))
    assert all(lo_x <= x <= hi_x and lo_y <= y <= hi_y for x, y in path)  # stays on the map
    cost = sum(supporter_step_cost(u, v, lambda1) for u, v in zip(path, path[1:]))
    best = supporter_oracle(a, b, lambda1)
    assert cost == pytest.approx(best, rel=1e-12)
    assert supporter_distance(a, b, lambda1) == pytest.approx(best, rel=1e-12)


@settings(max_examples=60, deadline=None)
@given(cells, st.lists(cells, min_size=0, max_size=5))
def test_concat_paths(start, waypoints):
    out = concat_paths(start, waypoints)
    if not waypoints:
        assert out == []
        return
    full = [start] + out
    for u, v in zip(full, full[1:]):
        assert max(abs(u[0] - v[0]), abs(u[1] - v[1])) <= 1
    # each segment is optimal, so the total is the sum of octile distances
    legs = [start] + list(waypoints)
    total = sum(supporter_step_cost(u, v, 1.0) for u, v in zip(full, full[1:]) if u != v)
    assert total == pytest.approx(sum(supporter_distance(u, v, 1.0) for u, v in zip(legs, legs[1:])))
    # way-points are visited in order
    pos = 0
    for wp in waypoints:
        pos = full.index(wp, pos)
    assert full[-1] == waypoints[-1]
