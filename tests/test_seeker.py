"""The seeker of Section III-B: path data rho (eq. 5), path uncertainty (eq. 6), belief, re-planning."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.messages import PathRequest
from services.core.params import Params
from services.core.planning import plan_seeker, seeker_step_costs
from services.core.seeker import Seeker, path_data, path_uncertainty

PATH = [(0, 0), (1, 0), (2, 0), (3, 0), (3, 1), (3, 2), (3, 3), (4, 3)]  # l = 7


def known_of(cells, shape=(6, 6)):
    k = np.zeros(shape, dtype=bool)
    for x, y in cells:
        k[y, x] = True
    return k


def test_rho_m1_all_unknown_waypoints_in_order():
    known = known_of([(0, 0), (2, 0), (3, 2)])
    # m = 1: every p(t+k), k = 1..l, minus the known cells, seeker -> goal order
    assert path_data(PATH, known, 1) == [(1, 0), (3, 0), (3, 1), (3, 3), (4, 3)]


def test_rho_m3_samples_every_third_cell():
    # l = 7, floor(7/3) = 2 -> p(t+3), p(t+6); the goal p(t+7) is not a multiple of 3
    assert path_data(PATH, known_of([]), 3) == [(3, 0), (3, 3)]
    # a known sample is dropped, the others keep their order
    assert path_data(PATH, known_of([(3, 0)]), 3) == [(3, 3)]
    # l = 6: the goal is p(t+6) and is included
    assert path_data(PATH[:7], known_of([]), 3) == [(3, 0), (3, 3)]
    assert path_data(PATH[:7], known_of([]), 2) == [(2, 0), (3, 1), (3, 3)]


def test_rho_never_contains_current_position_and_short_paths():
    assert path_data([(2, 2)], known_of([]), 1) == []  # at goal: l = 0
    assert path_data([(2, 2), (2, 3)], known_of([]), 3) == []  # floor(1/3) = 0
    assert path_data([(2, 2), (2, 3)], known_of([]), 1) == [(2, 3)]


def test_epsilon_hand_checked():
    # 8 cells, 3 known -> 5/8 unexplored
    assert path_uncertainty(PATH, known_of([(0, 0), (2, 0), (3, 2)])) == pytest.approx(5 / 8)
    assert path_uncertainty(PATH, known_of(PATH)) == 0.0
    assert path_uncertainty(PATH, known_of([])) == 1.0
    assert path_uncertainty([(1, 1)], known_of([(1, 1)])) == 0.0


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 30), st.integers(1, 6), st.integers(0, 2**32 - 1))
def test_rho_properties(ell, m, seed):
    rng = np.random.default_rng(seed)
    path = [(i, 0) for i in range(ell + 1)]
    known = rng.random((1, ell + 1)) < 0.4
    rho = path_data(path, known, m)
    expected = [path[m * k] for k in range(1, ell // m + 1) if not known[0, path[m * k][0]]]
    assert rho == expected
    eps = path_uncertainty(path, known)
    assert eps == pytest.approx((~known).sum() / (ell + 1))
    assert 0.0 <= eps <= 1.0


def make(shape=(5, 7), start=(0, 2), goal=(6, 2), **kw):
    return Seeker(1, start, goal, shape, Params(**kw))


def test_initial_plan_is_straight_through_unknown():
    s = make()
    plan = s.plan()
    assert plan.path == [(x, 2) for x in range(7)]
    assert plan.epsilon == 1.0  # nothing known yet, not even its own cell
    assert plan.waypoints == [(3, 2), (6, 2)]  # m = 3, l = 6
    req = s.request(4)
    assert req == PathRequest(1, 4, 1.0, (6, 2), ((3, 2), (6, 2)), (0, 2))  # with its position, the first cell of pi_hat


def test_received_cells_count_as_known_and_leave_rho():
    s = make()
    s.receive([(10, 3, 2), (0, 1, 2)])
    assert s.known[2, 3] and s.received[2, 3] and not s.sensed[2, 3]
    assert s.belief[2, 3] == 10 and s.cells_received == 2
    plan = s.plan()
    assert (3, 2) not in plan.waypoints  # known now: excluded from rho
    assert plan.epsilon == pytest.approx(5 / 7)
    s.observe([(0, 0, 2)])
    assert s.sensed[2, 0] and s.plan().epsilon == pytest.approx(4 / 7)


def test_replans_when_belief_changes_only():
    s = make()
    p0 = s.plan()
    assert s.plan() is p0  # cached: nothing changed
    # an obstacle on the straight line, sent by the supporter
    s.receive([(100, 3, 2)])
    p1 = s.plan()
    assert p1 is not p0 and (3, 2) not in p1.path
    c = seeker_step_costs(s.belief, s.known, 50, 50, 1.0)
    assert p1.path == plan_seeker(c, (0, 2), (6, 2), 1.0)
    # the same value again changes nothing: no re-plan
    s.receive([(100, 3, 2)])
    assert s.plan() is p1
    s.observe([(100, 3, 2)])
    assert s.plan() is p1
    # a new value for a known cell does change the belief
    s.receive([(0, 3, 2)])
    p2 = s.plan()
    assert p2 is not p1 and (3, 2) in p2.path
    # moving re-plans from the new position
    s.moved((1, 2))
    assert s.plan().path[0] == (1, 2)


def test_out_of_map_cells_are_ignored():
    s = make()
    s.receive([(100, 9, 9), (100, -1, 0)])
    assert not s.known.any()
    assert s.cells_received == 2  # accounted as received on the wire


def test_next_cell_moves_and_arrival():
    s = make(shape=(1, 3), start=(0, 0), goal=(2, 0))
    s.observe([(0, 0, 0), (20, 1, 0)])
    assert s.next_cell() == (1, 0)
    s.moved((1, 0))
    s.moved((2, 0))
    assert s.arrived and s.next_cell() is None
    assert s.trajectory == [(0, 0), (1, 0), (2, 0)]
    s.observe([(30, 2, 0)])
    # eq. (3) along the trajectory with the occupancies it learned: (20+1) + (30+1)
    assert s.travelled_cost() == pytest.approx(52.0)


def test_walled_in_goal_stays_put():
    s = make(shape=(3, 3), start=(0, 0), goal=(2, 2))
    s.receive([(100, 1, 2), (100, 2, 1)])  # the goal's two neighbours are obstacles
    assert s.plan().path == [(0, 0)]
    assert s.next_cell() is None and not s.arrived


def test_blocked_marks_obstacle():
    s = make(shape=(1, 3), start=(0, 0), goal=(2, 0))
    assert s.next_cell() == (1, 0)
    s.blocked((1, 0))
    assert s.known[0, 1] and s.belief[0, 1] == s.params.phi_max  # an obstacle, as phi_max
    assert s.next_cell() is None  # 1-wide corridor: no other way


def test_gives_up_when_the_belief_has_no_path():
    s = make(shape=(3, 3), start=(0, 0), goal=(2, 2))
    s.check_status()
    assert s.active and not s.failed
    s.receive([(100, 1, 2)])
    s.check_status()
    assert s.active  # the other neighbour of the goal is still unknown
    s.receive([(100, 2, 1)])
    s.check_status()
    assert s.failed and not s.active and not s.arrived
    # arrival is not failure
    t = make(shape=(1, 2), start=(0, 0), goal=(1, 0))
    t.moved((1, 0))
    t.check_status()
    assert t.arrived and not t.failed and not t.active
