"""Where to fly (Section III-C): default lawn-mower path and eqs. (8)-(12)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.core.exploration import (
    ExplorationState,
    default_cycle,
    exploration_path,
    lawnmower_waypoints,
    select_waypoints,
    utility,
)
from services.core.planning import plan_supporter


def cheb(a, b):
    return max(abs(a[0] - b[0]), abs(a[1] - b[1]))


def octile(a, b):
    dx, dy = abs(a[0] - b[0]), abs(a[1] - b[1])
    return math.sqrt(2) * min(dx, dy) + abs(dx - dy)


odd = st.sampled_from([1, 3, 5, 7, 9, 15])


@settings(max_examples=150, deadline=None)
@given(st.integers(1, 40), st.integers(1, 40), odd)
def test_lawnmower_covers_every_cell_once_per_period(w, h, n_h):
    wps = lawnmower_waypoints(w, h, n_h)
    assert wps[0] == wps[-1]  # p_d = p_1: periodic
    assert all(0 <= x < w and 0 <= y < h for x, y in wps)
    cycle, index = default_cycle(wps)
    covered = np.zeros((h, w), dtype=bool)
    half = n_h // 2
    for x, y in cycle:
        covered[max(y - half, 0):y + half + 1, max(x - half, 0):x + half + 1] = True
    assert covered.all()
    # the dense cycle is 8-connected and closes on itself
    assert all(0 <= x < w and 0 <= y < h for x, y in cycle)
    if len(cycle) > 1:
        assert all(cheb(a, b) == 1 for a, b in zip(cycle, cycle[1:]))
        assert cheb(cycle[-1], cycle[0]) == 1
    # every way-point (but the repeated closing one) sits at its index, in order
    distinct = wps[:-1] if len(wps) > 1 else wps
    assert [cycle[i] for i in index] == distinct
    assert index == sorted(index) and index[0] == 0


def test_lawnmower_hand_checked():
    # 20x20, n_h = 5: lanes 2, 7, 12 and the clamped 17
    assert lawnmower_waypoints(20, 20, 5) == [
        (2, 2), (17, 2), (17, 7), (2, 7), (2, 12), (17, 12), (17, 17), (2, 17), (2, 2)]
    # a map no larger than the window: one central way-point
    assert lawnmower_waypoints(5, 5, 7) == [(2, 2)]


def test_utility_eq8_hand_checked():
    # spread ||q_v - q_1|| = 5, reach ||q_v - p_h|| = 4
    u = utility(0.5, [(0, 0), (1, 1), (3, 4)], (3, 0), 0.4, 0.6)
    assert u == pytest.approx(0.4 * 0.5 + 0.6 * 5 / 4)
    # a single way-point: no spread
    assert utility(1.0, [(3, 4)], (0, 0), 0.4, 0.6) == pytest.approx(0.4)
    assert utility(0.0, [(0, 0), (0, 6)], (0, 3), 0.0, 1.0) == pytest.approx(2.0)


def test_select_waypoints_eq9():
    p_h = (0, 0)
    chis = {1: [(1, 0), (4, 0)], 2: [(0, 3), (0, 9)], 3: []}
    eps = {1: 0.5, 2: 0.9, 3: 1.0}
    u1 = utility(0.5, chis[1], p_h, 0.4, 0.6)
    u2 = utility(0.9, chis[2], p_h, 0.4, 0.6)
    assert u2 > u1
    # seeker 3 has the largest epsilon but an empty chi: it takes no part
    assert select_waypoints(chis, eps, p_h, 0.4, 0.6) == (2, ((0, 3), (0, 9)))
    # ties go to the lowest id, whatever the mapping order
    tie = {5: [(2, 2), (4, 4)], 2: [(4, 4), (2, 2)]}
    assert select_waypoints(tie, {5: 0.3, 2: 0.3}, (3, 3), 0.4, 0.6)[0] == 2
    assert select_waypoints({4: [], 1: []}, {4: 1.0, 1: 1.0}, p_h, 0.4, 0.6) == (None, ())
    assert select_waypoints({}, {}, p_h, 0.4, 0.6) == (None, ())


way = st.tuples(st.integers(0, 15), st.integers(0, 15))


@settings(max_examples=100, deadline=None)
@given(way, st.lists(way, min_size=1, max_size=6, unique=True))
def test_exploration_path_eq10_reverse_order(p_h, chi):
    path = exploration_path(p_h, chi)
    full = [p_h] + path
    assert all(cheb(a, b) <= 1 for a, b in zip(full, full[1:]))
    assert path[-1] == chi[0] if path else chi == [p_h]  # ends at q_1
    # visits q_v, q_{v-1}, ..., q_1 in that order, each leg optimal
    pos = 0
    for q in reversed(chi):
        pos = full.index(q, pos)
    legs = [p_h] + list(reversed(chi))
    assert len(path) == sum(cheb(a, b) for a, b in zip(legs, legs[1:]))


def state(w=20, h=20, n_h=5):
    return ExplorationState(w, h, n_h, 1.0)


def fly(st_, pos, n):
    out = []
    for _ in range(n):
        nxt = st_.next_cell(pos)
        assert cheb(pos, nxt) <= 1
        pos = nxt
        out.append(pos)
    return pos, out


def test_eq11_default_when_chi_star_empty():
    s = state()
    s.decide((), (10, 9))
    assert s.mode == "default"
    # heads for the closest default way-point: (17, 7), octile 2*sqrt2 + 5
    pos, cells = fly(s, (10, 9), 7)
    assert pos == (17, 7)
    pos, cells = fly(s, pos, 3)
    assert cells == [(16, 7), (15, 7), (14, 7)]  # then the default motion from there


def test_eq11_continue_when_unchanged_and_replan_when_changed():
    s = state()
    chi = ((5, 5), (9, 12))
    assert s.decide(chi, (0, 0), 1) == "new"
    assert s.mode == "explore"
    planned = exploration_path((0, 0), chi)
    assert s.queue == planned
    pos, _ = fly(s, (0, 0), 3)
    assert s.decide(chi, pos, 1) == "keep"  # chi*(t) == chi*(t-1): keep pi_chi*(t-1)
    assert s.queue == planned[3:]
    chi2 = ((5, 5), (12, 2))
    assert s.decide(chi2, pos, 1) == "new"  # (12, 2) is nowhere near the rest of the path: new path
    assert s.mode == "explore" and s.queue == exploration_path(pos, chi2)
    assert s.decide((), pos) == "default"  # empty: back to the default path
    assert s.mode == "default"
    assert s.cases == {"default": 1, "keep": 1, "new": 2}


def test_eq11_same_chi_is_the_same_seeker_with_the_path_still_serving_it():
    """Our reading of chi*(t) = chi*(t-1) (docs/decisions.md), pinned.

    The seeker re-samples its way-points every m cells from where it stands, so
    they shift by a cell or two each step: that is still the same chi*, as long
    as the same seeker won and the rest of the supporter's path brings every
    way-point into its n_h window. Another seeker, or a way-point the rest of
    the path will not see, is a new chi*.
    """
    s = state(w=32, h=32, n_h=7)
    chi = ((10, 10), (13, 10), (16, 10), (19, 10))
    assert s.decide(chi, (2, 2), 1) == "new"
    pos, _ = fly(s, (2, 2), 2)
    rest = list(s.queue)
    shifted = ((11, 10), (14, 10), (17, 11), (20, 10))  # re-sampled one cell on: not the same tuple
    assert shifted != chi
    assert s.decide(shifted, pos, 1) == "keep" and s.queue == rest
    assert s.decide(shifted, pos, 2) == "new"  # another seeker won the argmax of eq. (9)
    pos, _ = fly(s, pos, 1)
    far = ((11, 10), (14, 10), (17, 25))  # the seeker re-planned over the top: (17, 25) is out of reach
    assert s.decide(far, pos, 2) == "new"
    assert s.queue == exploration_path(pos, far)


way32 = st.tuples(st.integers(0, 31), st.integers(0, 31))


@settings(max_examples=100, deadline=None)
@given(way32, st.lists(way32, min_size=1, max_size=6, unique=True), st.lists(way32, min_size=1, max_size=6),
       st.integers(0, 20))
def test_eq11_keep_iff_the_remaining_path_sees_every_waypoint(p_h, chi, chi2, flown):
    """Oracle: keep exactly when some cell of the remaining path has each new way-point in its window."""
    s = state(w=32, h=32, n_h=7)
    s.decide(tuple(chi), p_h, 1)
    pos, _ = fly(s, p_h, min(flown, len(s.queue)))
    rest = list(s.queue)
    window = {(x + dx, y + dy) for x, y in rest for dx in range(-3, 4) for dy in range(-3, 4)}
    expect = bool(rest) and all(q in window for q in chi2)
    case = s.decide(tuple(chi2), pos, 1)
    assert case == ("keep" if expect else "new")
    assert s.queue == (rest if expect else exploration_path(pos, chi2))


@settings(max_examples=80, deadline=None)
@given(st.integers(3, 24), st.integers(3, 24), st.sampled_from([1, 3, 5, 7]), st.data())
def test_returns_to_closest_default_waypoint_after_exploring(w, h, n_h, data):
    s = ExplorationState(w, h, n_h, 1.0)
    p0 = (data.draw(st.integers(0, w - 1)), data.draw(st.integers(0, h - 1)))
    q = (data.draw(st.integers(0, w - 1)), data.draw(st.integers(0, h - 1)))
    s.decide((q,), p0)
    pos, _ = fly(s, p0, cheb(p0, q))
    assert pos == q and s.queue == []  # exploration path done, at q_1
    wps = s.waypoints[:-1] if len(s.waypoints) > 1 else s.waypoints
    best = min(range(len(wps)), key=lambda i: (round(octile(q, wps[i]), 9), i))
    target = wps[best]
    d = cheb(q, target)
    n = len(s.cycle)
    _, cells = fly(s, pos, d + 2 * n)
    assert s.mode == "default"
    if d:
        assert cells[d - 1] == target  # an optimal path to the closest way-point
    # then the default motion continues from that way-point along the cycle
    k = s.cycle_wp_index[best]
    assert cells[d:] == [s.cycle[(k + 1 + i) % n] for i in range(2 * n)]


@settings(max_examples=60, deadline=None)
@given(st.integers(2, 30), st.integers(2, 30), st.sampled_from([1, 3, 5, 7]), st.data())
def test_follow_default_never_leaves_the_lawnmower_path(w, h, n_h, data):
    s = ExplorationState(w, h, n_h, 1.0)
    pos = (data.draw(st.integers(0, w - 1)), data.draw(st.integers(0, h - 1)))
    wps = s.waypoints[:-1] if len(s.waypoints) > 1 else s.waypoints
    n = len(s.cycle)
    flown = []
    for _ in range(w + h + 2 * n):
        s.follow_default(pos)
        nxt = s.next_cell(pos)
        assert cheb(pos, nxt) <= 1
        flown.append(nxt)
        pos = nxt
    # the first default way-point reached is where it joins; from there on,
    # every cell is the next cell of the periodic default path
    first = next(i for i, c in enumerate(flown) if c in wps)
    rest = flown[first:]
    # A cell can stand twice in the cycle (the closing leg may cross a lane end),
    # so any of its positions may be where the supporter joined.
    starts = [k for k in range(n) if s.cycle[k] == flown[first]]
    assert any(rest == [s.cycle[(k + i) % n] for i in range(len(rest))] for k in starts)
    assert len(rest) >= n  # at least one whole period on the default path


def test_join_path_is_an_optimal_supporter_path():
    s = state()
    s._join_default((10, 9))
    assert s.queue == plan_supporter((10, 9), (17, 7))[1:]
