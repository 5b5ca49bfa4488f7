"""The committed worlds: seeded terrain (64x64 and its 32x32 downsample) and a 30x30 maze.

``python -m sim_vehicles.worldgen --out configs/maps`` rewrites the maps
byte-for-byte from the fixed seeds below; ``--search`` re-runs the seed
search that picked ``TERRAIN_SEED`` and reports what it finds.

Terrain: three octaves of Gaussian-filtered uniform noise (blobs) mixed with
ridged noise (walls along the zero lines of a smooth field), mapped by rank
so that a fixed share of cells lies above ``PHI_OBS`` (obstacles, 51..100)
and the rest falls on a cubic curve (a nearly free valley floor rising into
costly slopes, 0..50). The 32x32 map is the 64x64 one averaged over 2x2 blocks.

Maze: randomized depth-first search on a 10x10 grid of 2x2-cell rooms with
1-cell walls (room (i, j) is cells 3i..3i+1, 3j..3j+1; the wall lines at 3i+2
include the top and right border), plus a few extra openings for loops.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from sim_vehicles.mapio import GridMap, save_map
from sim_vehicles.teams import PHI_OBS, components, team_to_internal, traversable

PHI_MIN, PHI_MAX = 0, 100
OBSTACLE_SHARE = 0.25
# Accepted obstacle share on both terrain maps (the 2x2 mean shifts it a little).
OBSTACLE_SHARE_RANGE = (0.20, 0.30)

TERRAIN_SEED_BASE = 20240601
# First seed (counting from 0) that passes terrain_problems(); see find_terrain_seed().
TERRAIN_SEED = 14
MAZE_SEED = 30
MAZE_ROOMS = 10
MAZE_EXTRA_OPENINGS = 12

# The paper's 32x32 scenario (Sec. V), 1-indexed (x, y).
PAPER_TEAM_32 = {
    "supporter": (8, 8),
    "seekers": [
        {"start": (17, 28), "goal": (20, 13)},
        {"start": (9, 4), "goal": (27, 31)},
        {"start": (27, 1), "goal": (11, 27)},
    ],
}


def _upscale_team(team: dict) -> dict:
    """The same places on the 64x64 map: 1-indexed cell c -> 2c - 1 (lower-left of its block)."""

    def up(c: tuple[int, int]) -> tuple[int, int]:
        return (2 * c[0] - 1, 2 * c[1] - 1)

    return {
        "supporter": up(team["supporter"]),
        "seekers": [{"start": up(s["start"]), "goal": up(s["goal"])} for s in team["seekers"]],
    }


# Maze rooms are always free: 1-indexed cells 3i+1, 3i+2 on both axes.
MAZE_TEAM_30 = {
    "supporter": (14, 14),
    "seekers": [
        {"start": (1, 1), "goal": (29, 29)},
        {"start": (29, 1), "goal": (1, 29)},
        {"start": (14, 2), "goal": (17, 29)},
    ],
}

DEFAULT_TEAMS = {
    "terrain32": PAPER_TEAM_32,
    "terrain64": _upscale_team(PAPER_TEAM_32),
    "maze30": MAZE_TEAM_30,
}

# Lateral edge cost lambda_1 used only by the generator's difficulty proxy.
_LAMBDA1 = 1.0
# The uninformed proxy must pay at least this many times the informed cost
# (the paper's Table I: UI 6637.6 vs FI_1 1979.0, about 3.4x).
MIN_UNINFORMED_RATIO = 3.0
# Share of obstacle cells required in each seeker's start-goal bounding box.
MIN_BOX_OBSTACLES = 0.10


# --- terrain ----------------------------------------------------------------


def _standard(a: np.ndarray) -> np.ndarray:
    return (a - a.mean()) / a.std()


def terrain(seed: int, size: int = 64, share: float = OBSTACLE_SHARE) -> np.ndarray:
    """A ``size`` x ``size`` int16 terrain, ``share`` of it above PHI_OBS."""
    rng = np.random.default_rng([TERRAIN_SEED_BASE, seed])
    scale = size / 64.0
    blobs = sum(
        amp * ndimage.gaussian_filter(rng.random((size, size)), sigma * scale, mode="reflect")
        for sigma, amp in ((8.0, 1.0), (4.0, 0.5), (2.0, 0.25))
    )
    field = ndimage.gaussian_filter(rng.random((size, size)), 5.0 * scale, mode="reflect")
    ridges = -np.abs(_standard(field))
    f = 0.6 * _standard(blobs) + 0.4 * _standard(ridges)
    # Rank-based, so the share above PHI_OBS is exact whatever the noise.
    rank = np.empty(f.size)
    rank[np.argsort(f, axis=None, kind="stable")] = np.arange(f.size)
    u = rank.reshape(f.shape) / (f.size - 1)
    cut = 1.0 - share
    low = PHI_OBS * (u / cut) ** 3
    high = (PHI_OBS + 1) + (PHI_MAX - PHI_OBS - 1) * (u - cut) / share
    occ = np.where(u < cut, low, high)
    return np.clip(np.floor(occ + 0.5), PHI_MIN, PHI_MAX).astype(np.int16)


def downsample2(occ: np.ndarray) -> np.ndarray:
    """2x2 block mean, rounded half up (exact integer arithmetic)."""
    h, w = occ.shape
    blocks = occ.astype(np.int64).reshape(h // 2, 2, w // 2, 2).sum(axis=(1, 3))
    return ((blocks + 2) // 4).astype(np.int16)


# --- maze -------------------------------------------------------------------


def maze(seed: int = MAZE_SEED, rooms: int = MAZE_ROOMS, extra: int = MAZE_EXTRA_OPENINGS) -> np.ndarray:
    """A (3*rooms) x (3*rooms) maze of PHI_MIN corridors and PHI_MAX walls."""
    rng = np.random.default_rng([MAZE_SEED, seed])
    n = 3 * rooms
    occ = np.full((n, n), PHI_MAX, dtype=np.int16)
    for i in range(rooms):
        for j in range(rooms):
            occ[3 * j : 3 * j + 2, 3 * i : 3 * i + 2] = PHI_MIN

    def open_between(a: tuple[int, int], b: tuple[int, int]) -> None:
        (i, j), (k, l) = sorted((a, b))
        if i != k:  # east wall of room (i, j)
            occ[3 * j : 3 * j + 2, 3 * i + 2] = PHI_MIN
        else:  # north wall of room (i, j)
            occ[3 * j + 2, 3 * i : 3 * i + 2] = PHI_MIN

    def neighbours(c: tuple[int, int]) -> list[tuple[int, int]]:
        i, j = c
        return [
            (i + di, j + dj)
            for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1))
            if 0 <= i + di < rooms and 0 <= j + dj < rooms
        ]

    start = (int(rng.integers(rooms)), int(rng.integers(rooms)))
    seen = {start}
    stack = [start]
    links: set[frozenset] = set()
    while stack:
        here = stack[-1]
        fresh = [c for c in neighbours(here) if c not in seen]
        if not fresh:
            stack.pop()
            continue
        nxt = fresh[int(rng.integers(len(fresh)))]
        open_between(here, nxt)
        links.add(frozenset((here, nxt)))
        seen.add(nxt)
        stack.append(nxt)

    walls = sorted(
        (a, b)
        for a in ((i, j) for i in range(rooms) for j in range(rooms))
        for b in neighbours(a)
        if a < b and frozenset((a, b)) not in links
    )
    for k in rng.choice(len(walls), size=min(extra, len(walls)), replace=False):
        open_between(*walls[int(k)])
    return occ


# --- checks -----------------------------------------------------------------


def _cost_to_go(occ: np.ndarray, goal: tuple[int, int]) -> np.ndarray:
    """Cheapest cost from every cell to ``goal`` with the paper's seeker edge cost (Eq. 2)."""
    h, w = occ.shape
    enter = np.where(occ <= PHI_OBS, occ + _LAMBDA1, np.inf)
    idx = np.arange(h * w).reshape(h, w)
    rows, cols, vals = [], [], []
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        ys, xs = np.mgrid[0:h, 0:w]
        ny, nx = ys + dy, xs + dx
        ok = (ny >= 0) & (ny < h) & (nx >= 0) & (nx < w)
        cost = enter[ny[ok], nx[ok]]
        fin = np.isfinite(cost)
        # Reversed edges (entered cell -> leaving cell) give cost-to-go from the goal.
        rows.append(idx[ny[ok], nx[ok]][fin])
        cols.append(idx[ys[ok], xs[ok]][fin])
        vals.append(cost[fin])
    graph = csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(h * w, h * w)
    )
    return dijkstra(graph, indices=goal[1] * w + goal[0]).reshape(h, w)


def _uninformed_cost(occ: np.ndarray, start: tuple[int, int], goal: tuple[int, int], sense: int = 3) -> float:
    """A seeker with no support: senses ``sense`` x ``sense`` cells, plans with unknown = PHI_OBS."""
    h, w = occ.shape
    known = np.full(occ.shape, float(PHI_OBS))
    r = sense // 2
    x, y = start
    total = 0.0
    for _ in range(20 * h * w):
        if (x, y) == goal:
            return total
        window = np.s_[max(0, y - r) : y + r + 1, max(0, x - r) : x + r + 1]
        known[window] = occ[window]
        togo = _cost_to_go(known, goal)
        best = None
        for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            nx, ny = x + dx, y + dy
            if 0 <= nx < w and 0 <= ny < h and occ[ny, nx] <= PHI_OBS:
                value = occ[ny, nx] + _LAMBDA1 + togo[ny, nx]
                if best is None or value < best[0]:
                    best = (value, nx, ny)
        x, y = best[1], best[2]
        total += occ[y, x] + _LAMBDA1
    return float("inf")


def team_problems(occ: np.ndarray, team_1indexed: dict) -> list[str]:
    """Why ``team_1indexed`` does not fit ``occ`` (empty when every seeker can reach its goal)."""
    team = team_to_internal(team_1indexed)
    labels = components(occ)
    trav = traversable(occ)
    out = []
    for i, s in enumerate(team["seekers"], start=1):
        (sx, sy), (gx, gy) = s["start"], s["goal"]
        if not (trav[sy, sx] and trav[gy, gx]):
            out.append(f"seeker {i}: start or goal not traversable")
        elif labels[sy, sx] != labels[gy, gx]:
            out.append(f"seeker {i}: goal not reachable")
    return out


def terrain_problems(seed: int, with_proxy: bool = True) -> list[str]:
    """Why terrain ``seed`` is unfit for the committed maps (empty when it is fit)."""
    t64 = terrain(seed)
    t32 = downsample2(t64)
    out = []
    for name, occ in (("terrain64", t64), ("terrain32", t32)):
        share = float(np.mean(occ > PHI_OBS))
        if not OBSTACLE_SHARE_RANGE[0] <= share <= OBSTACLE_SHARE_RANGE[1]:
            out.append(f"{name}: obstacle share {share:.3f}")
        out += [f"{name}: {p}" for p in team_problems(occ, DEFAULT_TEAMS[name])]
    if out:
        return out
    team = team_to_internal(PAPER_TEAM_32)
    for i, s in enumerate(team["seekers"], start=1):
        (sx, sy), (gx, gy) = s["start"], s["goal"]
        box = t32[min(sy, gy) : max(sy, gy) + 1, min(sx, gx) : max(sx, gx) + 1]
        if np.mean(box > PHI_OBS) < MIN_BOX_OBSTACLES:
            out.append(f"seeker {i}: too few obstacles between start and goal")
    if out or not with_proxy:
        return out
    informed = uninformed = 0.0
    for s in team["seekers"]:
        informed += _cost_to_go(t32, s["goal"])[s["start"][1], s["start"][0]]
        uninformed += _uninformed_cost(t32, s["start"], s["goal"])
    if uninformed < MIN_UNINFORMED_RATIO * informed:
        out.append(f"uninformed/informed cost {uninformed / informed:.2f} < {MIN_UNINFORMED_RATIO}")
    return out


def find_terrain_seed(limit: int = 1000) -> int:
    """The first seed from 0 whose terrain passes :func:`terrain_problems`."""
    for seed in range(limit):
        if not terrain_problems(seed, with_proxy=False) and not terrain_problems(seed):
            return seed
    raise RuntimeError(f"no fit terrain seed below {limit}")


# --- output -----------------------------------------------------------------


def worlds() -> dict[str, np.ndarray]:
    """The committed maps by name, from the fixed seeds."""
    t64 = terrain(TERRAIN_SEED)
    return {"terrain64": t64, "terrain32": downsample2(t64), "maze30": maze()}


def write_worlds(out_dir: str | Path) -> list[Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, occ in worlds().items():
        yaml_path = out / f"{name}.yaml"
        save_map(GridMap(occ=occ, resolution=1.0, origin=(0.0, 0.0, 0.0), name=name), yaml_path, mode="raw")
        written += [yaml_path, yaml_path.with_suffix(".pgm")]
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim_vehicles.worldgen", description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="configs/maps", help="directory for the YAML + PGM maps")
    parser.add_argument("--search", action="store_true", help="re-run the terrain seed search and report it")
    args = parser.parse_args(argv)
    if args.search:
        seed = find_terrain_seed()
        note = "" if seed == TERRAIN_SEED else f" (TERRAIN_SEED is {TERRAIN_SEED}: update it)"
        print(f"first fit terrain seed: {seed}{note}")
    for path in write_worlds(args.out):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
