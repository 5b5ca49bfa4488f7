"""Random trial teams, index conversion and team validation."""
from __future__ import annotations

from collections import deque
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.errors import UserError
from sim_vehicles.mapio import load_map
from sim_vehicles.teams import random_team, team_to_external, team_to_internal, validate_team
from sim_vehicles.worldgen import PAPER_TEAM_32

MAPS = Path(__file__).resolve().parents[1] / "configs" / "maps"


def reachable(occ, start, phi_obs=50):
    """Oracle BFS over 4-neighbours with 0 <= o <= phi_obs."""
    h, w = occ.shape
    seen = {start}
    todo = deque([start])
    while todo:
        x, y = todo.popleft()
        for n in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
            if 0 <= n[0] < w and 0 <= n[1] < h and n not in seen and 0 <= occ[n[1], n[0]] <= phi_obs:
                seen.add(n)
                todo.append(n)
    return seen


def check_team(occ, team, n_seekers, min_distance, phi_obs=50):
    h, w = occ.shape
    sx, sy = team["supporter"]
    assert 0 <= sx < w and 0 <= sy < h
    assert len(team["seekers"]) == n_seekers
    starts = [s["start"] for s in team["seekers"]]
    goals = [s["goal"] for s in team["seekers"]]
    assert len(set(starts)) == n_seekers and len(set(goals)) == n_seekers
    for s in team["seekers"]:
        (ax, ay), (bx, by) = s["start"], s["goal"]
        assert all(isinstance(v, int) for v in (ax, ay, bx, by, sx, sy))
        assert 0 <= occ[ay, ax] <= phi_obs and 0 <= occ[by, bx] <= phi_obs
        assert abs(ax - bx) + abs(ay - by) >= min_distance
        assert (bx, by) in reachable(occ, (ax, ay), phi_obs)


@pytest.fixture(scope="module")
def terrain32():
    return load_map(MAPS / "terrain32.yaml").occ


@pytest.mark.parametrize("name", ["terrain32", "terrain64", "maze30"])
def test_fifty_trials_on_the_committed_maps(name):
    occ = load_map(MAPS / f"{name}.yaml").occ
    teams = [random_team(occ, 3, trial) for trial in range(50)]
    for team in teams:
        check_team(occ, team, 3, min(occ.shape) // 2)
    assert len({repr(t) for t in teams}) == 50  # different trials differ


@settings(max_examples=80, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    shape=st.tuples(st.integers(2, 16), st.integers(2, 16)),
    p_obstacle=st.floats(0.0, 0.6),
    n_seekers=st.integers(1, 4),
    trial=st.integers(0, 10**6),
    phi_obs=st.integers(0, 99),
    min_distance=st.one_of(st.none(), st.integers(1, 12)),
)
def test_random_team_satisfies_constraints_or_says_why(seed, shape, p_obstacle, n_seekers, trial, phi_obs, min_distance):
    rng = np.random.default_rng(seed)
    occ = rng.integers(0, phi_obs + 1, size=shape)
    occ[rng.random(shape) < p_obstacle] = 100
    occ[rng.random(shape) < 0.05] = -1  # unknown is never a start or goal
    occ = occ.astype(np.int16)
    try:
        team = random_team(occ, n_seekers, trial, base_seed=3, phi_obs=phi_obs, min_distance=min_distance)
    except UserError as exc:
        assert "\n" not in str(exc) and str(exc).startswith("random team:")
        return
    check_team(occ, team, n_seekers, min(shape) // 2 if min_distance is None else min_distance, phi_obs)
    assert team == random_team(occ.copy(), n_seekers, trial, base_seed=3, phi_obs=phi_obs, min_distance=min_distance)


def test_same_seed_and_trial_same_team(terrain32):
    a = random_team(terrain32, 3, 7, base_seed=11)
    b = random_team(np.array(terrain32), 3, 7, base_seed=11)
    assert a == b
    assert random_team(terrain32, 3, 7, base_seed=12) != a
    assert random_team(terrain32, 3, 8, base_seed=11) != a


def test_team_does_not_depend_on_other_calls(terrain32):
    first = random_team(terrain32, 3, 5)
    for trial in range(5):
        random_team(terrain32, 2, trial, base_seed=9)
    np.random.seed(123)  # the legacy global RNG is not used either
    assert random_team(terrain32, 3, 5) == first


def test_min_distance_is_honoured(terrain32):
    for trial in range(20):
        team = random_team(terrain32, 3, trial, min_distance=30)
        check_team(terrain32, team, 3, 30)


def test_only_one_region_far_enough_is_used():
    # Two regions: a 1x3 strip (too short for distance 4) and a 1x6 strip.
    occ = np.full((3, 6), 100, dtype=np.int16)
    occ[0, 0:3] = 0
    occ[2, :] = 0
    for trial in range(20):
        team = random_team(occ, 2, trial, min_distance=4)
        for s in team["seekers"]:
            assert s["start"][1] == 2 and s["goal"][1] == 2


def test_impossible_maps_raise_user_errors():
    with pytest.raises(UserError, match="no two connected traversable cells"):
        random_team(np.full((8, 8), 90, dtype=np.int16), 3, 0)
    with pytest.raises(UserError, match="only 2 possible start cells"):
        random_team(np.zeros((1, 2), dtype=np.int16), 3, 0, min_distance=1)
    # The middle of a 1x3 strip has no cell 2 away: two starts for three seekers.
    with pytest.raises(UserError, match="only 2 possible start cells"):
        random_team(np.zeros((1, 3), dtype=np.int16), 3, 0, min_distance=2)
    # Distinct goals run out before the fourth seeker is placed.
    occ = np.array([[100, 0, 0, 100], [0, 0, 0, 0]], dtype=np.int16)
    with pytest.raises(UserError, match="could not place seeker 4 of 4 .* in 200 tries"):
        random_team(occ, 4, 0, min_distance=3)
    with pytest.raises(UserError, match="at least one seeker"):
        random_team(np.zeros((4, 4), dtype=np.int16), 0, 0)
    with pytest.raises(UserError, match="trial"):
        random_team(np.zeros((4, 4), dtype=np.int16), 1, -1)


def test_index_conversion_round_trip():
    internal = team_to_internal(PAPER_TEAM_32)
    assert internal["supporter"] == (7, 7)
    assert internal["seekers"][0] == {"start": (16, 27), "goal": (19, 12)}
    assert team_to_external(internal) == PAPER_TEAM_32
    assert team_to_internal({"supporter": [1, 1], "seekers": [{"start": [2, 3], "goal": [4, 5]}]}) == {
        "supporter": (0, 0),
        "seekers": [{"start": (1, 2), "goal": (3, 4)}],
    }


@pytest.mark.parametrize(
    "team, problem",
    [
        ({"seekers": []}, "'supporter' and 'seekers'"),
        ({"supporter": (1, 1), "seekers": []}, "non-empty"),
        ({"supporter": (1, 1), "seekers": [{"start": (1, 1)}]}, "seeker 1 must be a mapping"),
        ({"supporter": (1, 1), "seekers": [{"start": (1, 1), "goal": (1.5, 2)}]}, "seeker 1 goal"),
        ({"supporter": (1, True), "seekers": [{"start": (1, 1), "goal": (2, 2)}]}, "supporter"),
    ],
)
def test_malformed_teams(team, problem):
    with pytest.raises(UserError, match=problem.replace("(", r"\(")):
        team_to_internal(team)


def test_validate_team_accepts_the_paper_team(terrain32):
    validate_team(terrain32, team_to_internal(PAPER_TEAM_32))


def _with_seeker(i, start, goal):
    team = team_to_internal(PAPER_TEAM_32)
    team["seekers"][i - 1] = {"start": start, "goal": goal}
    return team


def test_validate_team_names_seeker_and_problem():
    occ = np.zeros((5, 6), dtype=np.int16)
    occ[:, 3] = 100  # a wall at x = 3 splits the map
    occ[4, 0] = -1
    base = {"supporter": (0, 0), "seekers": [{"start": (0, 0), "goal": (2, 4)}, {"start": (4, 0), "goal": (5, 4)}]}
    validate_team(occ, base)
    cases = [
        ((6, 0), (5, 4), "seeker 2 start (7, 1) is off the 6x5 map"),
        ((4, 0), (3, 2), "seeker 2 goal (4, 3) is on an obstacle (occupancy 100 > phi_obs 50)"),
        ((4, 0), (0, 4), "seeker 2 goal (1, 5) is on an obstacle (unknown)"),
        ((4, 0), (0, 1), "seeker 2 has no path from start (5, 1) to goal (1, 2)"),
    ]
    for start, goal, message in cases:
        team = {"supporter": (0, 0), "seekers": [base["seekers"][0], {"start": start, "goal": goal}]}
        with pytest.raises(UserError) as exc:
            validate_team(occ, team)
        assert message in str(exc.value) and "\n" not in str(exc.value)
    with pytest.raises(UserError, match="supporter"):
        validate_team(occ, {"supporter": (-1, 0), "seekers": base["seekers"]})
    # A higher phi_obs makes the wall traversable.
    validate_team(occ, {"supporter": (0, 0), "seekers": [{"start": (4, 0), "goal": (0, 1)}]}, phi_obs=100)
