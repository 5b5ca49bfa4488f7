"""The committed worlds: seeded terrain (64x64 and its 32x32 downsample) and a 30x30 maze.

``python -m sim_vehicles.worldgen --out configs/maps`` rewrites the maps
byte-for-byte from the fixed seeds below. ``TERRAIN_SEED``, ``SLOPE_EXPONENT``
and ``TRAPS`` were calibrated on the paper's baselines (UI and FI₁ on its
Figure 8 team) by ``python -m services.experiments.calibrate``.

Terrain: three octaves of Gaussian-filtered uniform noise (blobs) mixed with
ridged noise (walls along the zero lines of a smooth field), mapped by rank
so that a fixed share of cells lies above ``PHI_OBS`` (obstacles, 51..100)
and the rest falls on a power curve (a nearly free valley floor rising into
costly slopes, 0..50); cup-shaped walls (``TRAPS``) and clearings around the
default team's cells complete it. The 32x32 map is the 64x64 one averaged over
2x2 blocks.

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

RIDGE_WEIGHT = 0.4
"""Weight of the ridged noise (long walls with gaps) against the blobs."""
SLOPE_EXPONENT = 6.0
"""Free cells' occupancy is PHI_OBS * rank**SLOPE_EXPONENT: a cheap valley floor rising into
costly slopes (larger = cheaper valleys, steeper slopes). Calibrated (see TERRAIN_SEED)."""
CLEARINGS = True
"""Keep a free 4x4 clearing (occupancy <= CLEARING_OCC) around every default team start and goal."""
CLEARING_OCC = 5
TERRAIN_SEED_BASE = 20240601
TERRAIN_SEED = 30
"""Calibrated on the paper's BASELINES only (UI and FI₁ on the Figure 8 team; never MILP):
``python -m services.experiments.calibrate`` (docs/decisions.md, "Terrain calibration")."""
TRAPS: dict[int, tuple[float, int, int]] = {3: (0.75, 20, 18)}
"""Cup-shaped walls, part of the calibration: seeker k (1-indexed, default team) -> (t, width,
depth) in 64x64 cells: a wall ``width`` long across its straight start-goal route at fraction
``t`` of the way, with two arms ``depth`` long towards its start (an open cup facing it)."""
TRAP_WALL = 1
"""Half-thickness of a trap wall in 64x64 cells (3 cells thick: it survives the 2x2 mean)."""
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

# Lateral edge cost lambda_1 of the cost-to-go helper (eq. 1 with lambda_1 = 1).
_LAMBDA1 = 1.0
# Share of obstacle cells required in each seeker's start-goal bounding box.
MIN_BOX_OBSTACLES = 0.10


# --- terrain ----------------------------------------------------------------


def _standard(a: np.ndarray) -> np.ndarray:
    return (a - a.mean()) / a.std()


def terrain(seed: int, size: int = 64, share: float | None = None, ridge: float | None = None,
            clear: dict | None = None, slope: float | None = None,
            traps: dict[int, tuple[float, int, int]] | None = None) -> np.ndarray:
    """A ``size`` x ``size`` int16 terrain, ``share`` of it above PHI_OBS (before the clearings).

    ``ridge`` is the weight of the ridged noise (walls) against the blobs;
    ``clear`` (a 1-indexed team on the 64x64 map, default the committed one)
    keeps a free 4x4 clearing at every start and goal, so that a seed is not
    rejected only because a team cell landed on an obstacle; ``traps`` (default
    TRAPS) adds cup-shaped walls on the default team's routes (:func:`draw_traps`).
    """
    share = OBSTACLE_SHARE if share is None else share
    ridge = RIDGE_WEIGHT if ridge is None else ridge
    rng = np.random.default_rng([TERRAIN_SEED_BASE, seed])
    scale = size / 64.0
    blobs = sum(
        amp * ndimage.gaussian_filter(rng.random((size, size)), sigma * scale, mode="reflect")
        for sigma, amp in ((8.0, 1.0), (4.0, 0.5), (2.0, 0.25))
    )
    field = ndimage.gaussian_filter(rng.random((size, size)), 5.0 * scale, mode="reflect")
    ridges = -np.abs(_standard(field))
    f = (1.0 - ridge) * _standard(blobs) + ridge * _standard(ridges)
    # Rank-based, so the share above PHI_OBS is exact whatever the noise.
    rank = np.empty(f.size)
    rank[np.argsort(f, axis=None, kind="stable")] = np.arange(f.size)
    u = rank.reshape(f.shape) / (f.size - 1)
    cut = 1.0 - share
    low = PHI_OBS * (u / cut) ** (SLOPE_EXPONENT if slope is None else slope)
    high = (PHI_OBS + 1) + (PHI_MAX - PHI_OBS - 1) * (u - cut) / share
    occ = np.clip(np.floor(np.where(u < cut, low, high) + 0.5), PHI_MIN, PHI_MAX).astype(np.int16)
    if size == 64:
        draw_traps(occ, TRAPS if traps is None else traps)
    if CLEARINGS and size == 64:
        team = team_to_internal(DEFAULT_TEAMS["terrain64"] if clear is None else clear)
        for s in team["seekers"]:
            for x, y in (s["start"], s["goal"]):
                # the 2x2 block of the 32x32 cell and a ring around it, kept at the valley floor's cost
                x0, y0 = x - x % 2 - 1, y - y % 2 - 1
                ys, xs = slice(max(0, y0), y0 + 4), slice(max(0, x0), x0 + 4)
                occ[ys, xs] = np.minimum(occ[ys, xs], CLEARING_OCC)
    return occ


def _wall(occ: np.ndarray, a: np.ndarray, b: np.ndarray, r: int) -> None:
    n_steps = int(np.ceil(np.hypot(*(b - a)))) + 1
    h, w = occ.shape
    for k in range(n_steps + 1):
        x, y = (int(round(v)) for v in a + (b - a) * k / n_steps)
        occ[max(0, y - r):min(h, y + r + 1), max(0, x - r):min(w, x + r + 1)] = PHI_MAX


def draw_traps(occ: np.ndarray, traps: dict[int, tuple[float, int, int]]) -> None:
    """Cup-shaped walls across default-team seekers' straight routes on the 64x64 map (in place).

    For seeker k with start S and goal G: a wall ``width`` long through
    C = S + t (G - S), perpendicular to G - S, and two arms ``depth`` long from
    its ends back towards S. A seeker planning optimistically through unknown
    cells walks into the cup; one that knows the map goes round it.
    """
    team = team_to_internal(DEFAULT_TEAMS["terrain64"])
    for k, (t, width, depth) in sorted(traps.items()):
        s = team["seekers"][k - 1]
        start, goal = np.array(s["start"], float), np.array(s["goal"], float)
        d = (goal - start) / np.linalg.norm(goal - start)
        n = np.array([-d[1], d[0]])
        c = start + t * (goal - start)
        a, b = c + n * width / 2, c - n * width / 2
        for p, q in ((a, b), (a, a - d * depth), (b, b - d * depth)):
            _wall(occ, p, q, TRAP_WALL)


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


def terrain_problems(seed: int) -> list[str]:
    """Why terrain ``seed`` is structurally unfit for the committed maps (empty when it is fit).

    Obstacle share, every default team seeker able to reach its goal, obstacles
    between the paper team's starts and goals. Whether the baselines match the
    paper's is the calibration's business (services.experiments.calibrate): this
    package runs no framework.
    """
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
    return out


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
    args = parser.parse_args(argv)
    for path in write_worlds(args.out):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
