"""The seekers' incremental planner (D* Lite, services.core.planning.SeekerPlanner) against oracles.

After every update of a long sequence (sensed windows, received cells, cells
that turn out blocked, costs that rise and fall) and from wherever the seeker
stands, both the compiled planner and its pure-Python port return

* a path whose eq. (3) cost equals plain Dijkstra's (scipy's csgraph, written
  by nobody on the team), None exactly when Dijkstra finds no path, and
* the very path of the from-scratch oracle ``plan_seeker_canonical`` (the
  canonical tie-break), so the search history never shows in the result.
"""
from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from protocol.messages import SensorPatch
from services.core import planning
from services.core.params import Params
from services.core.planning import SeekerPlanner, path_cost, plan_seeker_canonical, seeker_step_costs
from services.core.seeker import Seeker

COMPILED = [True, False]


def dijkstra_cost(costs: np.ndarray, start, goal) -> float:
    h, w = costs.shape
    rows, cols, vals = [], [], []
    for y in range(h):
        for x in range(w):
            for vx, vy in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
                if 0 <= vx < w and 0 <= vy < h and math.isfinite(costs[vy, vx]):
                    rows.append(y * w + x)
                    cols.append(vy * w + vx)
                    vals.append(costs[vy, vx])
    g = csr_matrix((vals, (rows, cols)), shape=(h * w, h * w))
    return float(dijkstra(g, directed=True, indices=start[1] * w + start[0])[goal[1] * w + goal[0]])


def check_path(costs, path, start, goal):
    best = dijkstra_cost(costs, start, goal)
    if math.isinf(best):
        assert path is None
        return
    assert path is not None and path[0] == start and path[-1] == goal
    for (ax, ay), (bx, by) in zip(path, path[1:]):
        assert abs(ax - bx) + abs(ay - by) == 1
    assert all(math.isfinite(costs[y, x]) for x, y in path[1:])
    assert path_cost(costs, path) == pytest.approx(best, rel=1e-12, abs=1e-9)


VALUES = (0, 0, 0, 10, 45, 50, 51, 80, 100)


@st.composite
def update_sequences(draw):
    """A belief, a goal and a long sequence of (changed cells, new start) updates."""
    h, w = draw(st.integers(1, 11)), draw(st.integers(1, 11))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    truth = rng.choice(VALUES, (h, w)).astype(np.int16)
    belief = rng.choice(VALUES, (h, w)).astype(np.int16)  # stale where unknown, must be ignored
    known = rng.random((h, w)) < draw(st.sampled_from([0.0, 0.2, 0.6]))
    goal = (int(rng.integers(w)), int(rng.integers(h)))
    lam = draw(st.sampled_from([1.0, 0.5, 1 / 3, 2.5, 7.0]))
    phi_u = draw(st.sampled_from([0, 20, 50]))
    steps = []
    for _ in range(draw(st.integers(1, 40))):
        kind = rng.integers(4)
        mask = np.zeros((h, w), dtype=bool)
        if kind == 0:  # a sensed window: the truth
            x0, y0 = int(rng.integers(w)), int(rng.integers(h))
            mask[y0:y0 + int(rng.integers(1, 4)), x0:x0 + int(rng.integers(1, 4))] = True
            values = truth
        elif kind == 1:  # received cells, scattered
            mask = rng.random((h, w)) < 0.15
            values = truth
        elif kind == 2:  # anything changes (costs rise and fall, obstacles appear and vanish)
            mask = rng.random((h, w)) < 0.3
            values = rng.choice(VALUES, (h, w)).astype(np.int16)
        else:  # a blocked move: one cell becomes an obstacle
            mask[int(rng.integers(h)), int(rng.integers(w))] = True
            values = np.full((h, w), 100, dtype=np.int16)
        start = (int(rng.integers(w)), int(rng.integers(h)))
        steps.append((mask, values.copy(), start))
    return belief, known, goal, lam, phi_u, steps


@pytest.mark.parametrize("compiled", COMPILED, ids=["compiled", "python"])
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=update_sequences())
def test_long_update_sequences_match_the_oracles(compiled, case):
    belief, known, goal, lam, phi_u, steps = case
    belief, known = belief.copy(), known.copy()
    costs = seeker_step_costs(belief, known, 50, phi_u, lam)
    planner = SeekerPlanner(costs, goal, compiled=compiled)
    for mask, values, start in steps:
        belief[mask] = values[mask]
        known[mask] = True
        costs = seeker_step_costs(belief, known, 50, phi_u, lam)
        planner.update_cells(costs, mask)
        path = planner.plan(start)
        check_path(costs, path, start, goal)
        assert path == plan_seeker_canonical(costs, start, goal)
        best = dijkstra_cost(costs, start, goal)
        assert planner.distance(start) == pytest.approx(best, rel=1e-12) or best == planner.distance(start)


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_compiled_and_python_agree_step_by_step(seed):
    """The same updates (duplicates and no-op updates included) give the same paths in C and Python."""
    rng = np.random.default_rng(seed)
    h, w = int(rng.integers(1, 14)), int(rng.integers(1, 14))
    costs = rng.choice([1.0, 2.0, 11.0, 51.0, math.inf], (h, w))
    goal = (int(rng.integers(w)), int(rng.integers(h)))
    a, b = SeekerPlanner(costs, goal, compiled=True), SeekerPlanner(costs, goal, compiled=False)
    for _ in range(30):
        n = int(rng.integers(0, 6))
        idx = rng.integers(0, h * w, n)
        val = rng.choice([1.0, 2.0, 11.0, 51.0, math.inf], n)
        a.update(idx, val)
        b.update(idx, val)
        costs.ravel()[idx] = val  # later duplicates win, as in the planners
        s = (int(rng.integers(w)), int(rng.integers(h)))
        assert a.plan(s) == b.plan(s) == plan_seeker_canonical(costs, s, goal)


def test_large_map_many_updates():
    rng = np.random.default_rng(7)
    size = 48
    truth = np.where(rng.random((size, size)) < 0.25, 100, rng.integers(0, 50, (size, size))).astype(np.int16)
    belief = np.zeros_like(truth)
    known = np.zeros(truth.shape, dtype=bool)
    goal = (size - 3, size - 5)
    truth[goal[1], goal[0]] = 0
    planner = SeekerPlanner(seeker_step_costs(belief, known, 50, 50, 1.0), goal)
    pos = (1, 2)
    for step in range(120):
        mask = np.zeros_like(known)
        mask[max(pos[1] - 2, 0):pos[1] + 3, max(pos[0] - 2, 0):pos[0] + 3] = True
        mask |= rng.random(known.shape) < 0.004
        belief[mask] = truth[mask]
        known[mask] = True
        costs = seeker_step_costs(belief, known, 50, 50, 1.0)
        planner.update_cells(costs, mask)
        path = planner.plan(pos)
        if step % 10 == 0 or path is None:
            assert path == plan_seeker_canonical(costs, pos, goal)
            check_path(costs, path, pos, goal)
        if path is None or len(path) == 1:
            break
        pos = path[1] if truth[path[1][1], path[1][0]] <= 50 else pos
    stats = planner.stats()
    assert stats["expanded"] > 0 and stats["queued"] >= 0


def test_seeker_replans_as_from_scratch():
    """The Seeker feeds its planner only the cells that changed: every plan equals the from-scratch one."""
    rng = np.random.default_rng(3)
    h, w = 20, 24
    truth = np.where(rng.random((h, w)) < 0.3, 100, rng.integers(0, 40, (h, w))).astype(np.int16)
    p = Params(n_s=3)
    s = Seeker(1, (0, 0), (w - 1, h - 1), (h, w), p)
    truth[0, 0] = truth[h - 1, w - 1] = 0
    for step in range(60):
        x0, y0 = max(s.pos[0] - 1, 0), max(s.pos[1] - 1, 0)
        x1, y1 = min(s.pos[0] + 2, w), min(s.pos[1] + 2, h)
        block = truth[y0:y1, x0:x1]
        s.observe_patch(SensorPatch(1, step, x0, y0, x1 - x0, y1 - y0, tuple(int(v) for v in block.ravel())))
        cells = [(int(truth[y, x]), x, y) for x, y in zip(rng.integers(0, w, 4), rng.integers(0, h, 4))]
        s.receive(cells)
        costs = seeker_step_costs(s.belief, s.known, p.phi_obs, p.phi_u, p.lambda1)
        expected = plan_seeker_canonical(costs, s.pos, s.goal) or [s.pos]
        assert s.plan().path == expected
        nxt = s.next_cell()
        if nxt is None:
            break
        if truth[nxt[1], nxt[0]] > p.phi_obs:
            s.blocked(nxt)
        else:
            s.moved(nxt)


def test_hand_checked_tie_break_and_errors():
    ones = np.ones((2, 2))
    # from (0, 0) both (1, 0) and (0, 1) lie on an optimal path: +x comes first
    assert SeekerPlanner(ones, (1, 1)).plan((0, 0)) == [(0, 0), (1, 0), (1, 1)]
    assert SeekerPlanner(ones, (0, 0)).plan((1, 1)) == [(1, 1), (0, 1), (0, 0)]
    assert SeekerPlanner(ones, (1, 1)).plan((1, 1)) == [(1, 1)]
    strip = np.array([[1.0, 5.0, math.inf, 1.0]])
    pl = SeekerPlanner(strip, (3, 0))
    assert pl.plan((0, 0)) is None and pl.distance((0, 0)) == math.inf
    pl.update([2], [1.0])  # the wall opens
    assert pl.plan((0, 0)) == [(0, 0), (1, 0), (2, 0), (3, 0)] and pl.distance((0, 0)) == 7.0
    for compiled in COMPILED:
        with pytest.raises(ValueError, match="> 0"):
            SeekerPlanner(np.array([[1.0, 0.0]]), (0, 0), compiled=compiled)
        with pytest.raises(ValueError, match="> 0"):
            SeekerPlanner(np.array([[1.0, math.nan]]), (0, 0), compiled=compiled)
        with pytest.raises(ValueError, match="outside"):
            SeekerPlanner(np.ones((2, 3)), (3, 0), compiled=compiled)
        pl = SeekerPlanner(np.ones((2, 3)), (0, 0), compiled=compiled)
        with pytest.raises(ValueError):
            pl.update([6], [1.0])
        with pytest.raises(ValueError):
            pl.update([1], [-1.0])
        with pytest.raises(ValueError, match="outside"):
            pl.plan((0, 2))


def test_fallback_warns_once(monkeypatch):
    monkeypatch.setattr(planning, "_dstar", None)
    monkeypatch.setattr(planning, "_warned_dstar", False)
    with pytest.warns(RuntimeWarning, match="_dstar"):
        a = SeekerPlanner(np.ones((4, 4)), (3, 3))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        b = SeekerPlanner(np.ones((4, 4)), (3, 3))
    assert not a.compiled and a.plan((0, 0)) == b.plan((0, 0)) == plan_seeker_canonical(np.ones((4, 4)), (0, 0), (3, 3))
    with pytest.raises(RuntimeError, match="not built"):
        SeekerPlanner(np.ones((4, 4)), (3, 3), compiled=True)


def test_pickled_seeker_plans_the_same():
    """A checkpointed seeker (pickle) drops its planner and rebuilds it from the belief: same path."""
    import pickle

    rng = np.random.default_rng(9)
    h, w = 12, 15
    s = Seeker(1, (0, 0), (w - 1, h - 1), (h, w), Params())
    first = s.plan().path
    s.receive([(int(v), int(x), int(y)) for v, x, y in
               zip(rng.choice([0, 100], 40), rng.integers(1, w - 1, 40), rng.integers(1, h - 1, 40))])
    twin = pickle.loads(pickle.dumps(s))
    assert twin._planner is None
    assert twin.plan().path == s.plan().path != first
