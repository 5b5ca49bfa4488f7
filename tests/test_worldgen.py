"""The committed worlds: reproducible, consistent, and hard enough for an uninformed seeker."""
from __future__ import annotations

from collections import deque
from pathlib import Path

import numpy as np
import pytest

from sim_vehicles import worldgen
from sim_vehicles.mapio import load_map
from sim_vehicles.teams import team_to_internal

MAPS = Path(__file__).resolve().parents[1] / "configs" / "maps"
NAMES = ("terrain64", "terrain32", "maze30")
PHI_OBS = 50


def bfs_reachable(occ: np.ndarray, start: tuple[int, int]) -> set[tuple[int, int]]:
    """Oracle: cells (x, y) reachable from ``start`` in 4 moves through occupancy <= 50."""
    h, w = occ.shape
    seen = {start}
    todo = deque([start])
    while todo:
        x, y = todo.popleft()
        for nx, ny in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
            if 0 <= nx < w and 0 <= ny < h and (nx, ny) not in seen and 0 <= occ[ny, nx] <= PHI_OBS:
                seen.add((nx, ny))
                todo.append((nx, ny))
    return seen


@pytest.fixture(scope="module")
def maps():
    return {name: load_map(MAPS / f"{name}.yaml") for name in NAMES}


def test_regenerating_gives_the_committed_bytes(tmp_path):
    assert worldgen.main(["--out", str(tmp_path)]) == 0
    for name in NAMES:
        for ext in (".yaml", ".pgm"):
            assert (tmp_path / f"{name}{ext}").read_bytes() == (MAPS / f"{name}{ext}").read_bytes(), name + ext


def test_metadata(maps):
    for name, shape in (("terrain64", (64, 64)), ("terrain32", (32, 32)), ("maze30", (30, 30))):
        g = maps[name]
        assert g.occ.shape == shape and g.resolution == 1.0 and g.origin == (0.0, 0.0, 0.0)
        assert "mode: raw" in (MAPS / f"{name}.yaml").read_text()
        assert g.occ.min() >= 0 and g.occ.max() <= 100


def test_terrain32_is_the_2x2_block_mean_of_terrain64(maps):
    t64, t32 = maps["terrain64"].occ.astype(int), maps["terrain32"].occ
    for y in range(32):
        for x in range(32):
            total = t64[2 * y, 2 * x] + t64[2 * y + 1, 2 * x] + t64[2 * y, 2 * x + 1] + t64[2 * y + 1, 2 * x + 1]
            assert t32[y, x] == int(np.floor(total / 4 + 0.5)), (x, y)


@pytest.mark.parametrize("name", ["terrain64", "terrain32"])
def test_terrain_obstacles_and_varied_occupancy(maps, name):
    occ = maps[name].occ
    assert 0.20 <= np.mean(occ > PHI_OBS) <= 0.30
    free = occ[occ <= PHI_OBS]
    assert np.mean(free <= 10) > 0.3  # a cheap valley floor...
    assert np.mean((free > 20) & (free <= PHI_OBS)) > 0.1  # ...and costly slopes
    assert len(np.unique(occ)) > 60


def test_obstacles_form_blobs_not_salt(maps):
    obstacle = maps["terrain64"].occ > PHI_OBS
    inner = obstacle[1:-1, 1:-1]
    neighbours = (
        obstacle[:-2, 1:-1].astype(int) + obstacle[2:, 1:-1] + obstacle[1:-1, :-2] + obstacle[1:-1, 2:]
    )
    # Most obstacle cells have at least 3 obstacle neighbours (smooth noise, not pepper).
    assert np.mean(neighbours[inner] >= 3) > 0.75


@pytest.mark.parametrize("name", NAMES)
def test_default_teams_are_traversable_connected_and_far_apart(maps, name):
    occ = maps[name].occ
    h, w = occ.shape
    team = team_to_internal(worldgen.DEFAULT_TEAMS[name])
    assert len(team["seekers"]) == 3
    sx, sy = team["supporter"]
    assert 0 <= sx < w and 0 <= sy < h
    for s in team["seekers"]:
        (ax, ay), (bx, by) = s["start"], s["goal"]
        assert occ[ay, ax] <= PHI_OBS and occ[by, bx] <= PHI_OBS
        assert abs(ax - bx) + abs(ay - by) >= min(h, w) // 2
        assert (bx, by) in bfs_reachable(occ, (ax, ay))


def test_paper_team_is_the_papers():
    assert worldgen.PAPER_TEAM_32 == {
        "supporter": (8, 8),
        "seekers": [
            {"start": (17, 28), "goal": (20, 13)},
            {"start": (9, 4), "goal": (27, 31)},
            {"start": (27, 1), "goal": (11, 27)},
        ],
    }
    assert worldgen.DEFAULT_TEAMS["terrain32"] == worldgen.PAPER_TEAM_32


def _l_paths(a, b):
    (x0, y0), (x1, y1) = a, b
    sx, sy = (1 if x1 >= x0 else -1), (1 if y1 >= y0 else -1)
    xs, ys = range(x0, x1 + sx, sx), range(y0, y1 + sy, sy)
    return [[(x, y0) for x in xs] + [(x1, y) for y in ys], [(x0, y) for y in ys] + [(x, y1) for x in xs]]


def test_paper_team_paths_are_not_trivial(maps):
    occ = maps["terrain32"].occ
    for s in team_to_internal(worldgen.PAPER_TEAM_32)["seekers"]:
        for path in _l_paths(s["start"], s["goal"]):
            assert max(occ[y, x] for x, y in path) > PHI_OBS
        # Obstacles fill part of the start-goal bounding box.
        (ax, ay), (bx, by) = s["start"], s["goal"]
        box = occ[min(ay, by) : max(ay, by) + 1, min(ax, bx) : max(ax, bx) + 1]
        assert np.mean(box > PHI_OBS) >= 0.10


def test_committed_seed_is_structurally_fit_and_deterministic():
    assert worldgen.terrain_problems(worldgen.TERRAIN_SEED) == []
    np.testing.assert_array_equal(worldgen.terrain(worldgen.TERRAIN_SEED), worldgen.terrain(worldgen.TERRAIN_SEED))


def test_traps_are_cups_across_the_route_and_keep_every_goal_reachable():
    """The calibration's trap: a wall across seeker 3's straight route with two arms towards its start."""
    plain = worldgen.terrain(worldgen.TERRAIN_SEED, traps={})
    trapped = worldgen.terrain(worldgen.TERRAIN_SEED)
    added = (trapped == 100) & (plain != 100)
    assert added.any()
    team = team_to_internal(worldgen.DEFAULT_TEAMS["terrain64"])
    (t, width, depth), = worldgen.TRAPS.values()
    s = team["seekers"][2]
    start, goal = np.array(s["start"], float), np.array(s["goal"], float)
    c = start + t * (goal - start)
    ys, xs = np.nonzero(added)
    # every added wall cell lies within the cup's reach of its centre
    assert np.all(np.hypot(xs - c[0], ys - c[1]) <= np.hypot(width / 2, depth) + 2)
    for name, occ in (("terrain64", trapped), ("terrain32", worldgen.downsample2(trapped))):
        assert worldgen.team_problems(occ, worldgen.DEFAULT_TEAMS[name]) == []
        for q in team_to_internal(worldgen.DEFAULT_TEAMS[name])["seekers"]:
            assert q["goal"] in bfs_reachable(occ, q["start"])


def test_maze_is_binary_connected_with_wide_corridors_and_thin_walls(maps):
    occ = maps["maze30"].occ
    assert set(np.unique(occ).tolist()) == {0, 100}
    free = occ == 0
    ys, xs = np.nonzero(free)
    reach = bfs_reachable(occ, (int(xs[0]), int(ys[0])))
    assert len(reach) == int(free.sum())
    # 2-cell corridors: every free cell lies in an all-free 2x2 block.
    block_free = free[:-1, :-1] & free[1:, :-1] & free[:-1, 1:] & free[1:, 1:]
    covered = np.zeros_like(free)
    for dy in (0, 1):
        for dx in (0, 1):
            covered[dy : dy + 29, dx : dx + 29] |= block_free
    assert (covered == free).all()
    # 1-cell walls: no all-wall 2x2 block.
    wall = ~free
    assert not (wall[:-1, :-1] & wall[1:, :-1] & wall[:-1, 1:] & wall[1:, 1:]).any()


def test_maze_has_loops(maps):
    occ = maps["maze30"].occ
    rooms = worldgen.MAZE_ROOMS
    # Openings between rooms: free pairs in the wall lines (posts at 3i+2, 3j+2 stay walls).
    openings = 0
    for i in range(rooms):
        for j in range(rooms):
            if i + 1 < rooms and occ[3 * j, 3 * i + 2] == 0:
                openings += 1
            if j + 1 < rooms and occ[3 * j + 2, 3 * i] == 0:
                openings += 1
    assert openings > rooms * rooms - 1  # a spanning tree has exactly rooms^2 - 1


def test_cost_to_go_matches_hand_checked_grid():
    # Eq. 2 with lambda_1 = 1: entering a cell costs o + 1; 60 > phi_obs is blocked.
    occ = np.array([[0, 60, 0], [40, 40, 0]], dtype=np.int16)  # row 0 = bottom
    ctg = worldgen._cost_to_go(occ, (2, 0))
    # From (0, 0) around the block: 41 + 41 + 1 + 1 = 84 (through it would be 61 + 1 = 62).
    assert ctg[0, 0] == 84 and ctg[1, 1] == 2 and ctg[0, 2] == 0
