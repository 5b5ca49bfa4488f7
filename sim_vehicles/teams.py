"""Teams: one supporter and seekers with (start, goal) cells on a world map.

A team is ``{"supporter": (x, y), "seekers": [{"start": (x, y), "goal": (x, y)}, ...]}``.
Configs and result files use the paper's 1-indexed cells; everything inside
the simulator uses 0-indexed cells (``team_to_internal`` / ``team_to_external``).

A seeker can only stand on traversable cells, ``0 <= o <= phi_obs`` (the paper's
rule ``o_p <= phi_obs``; unknown cells, -1, are not traversable in a true world),
and moves in 4 directions.
"""
from __future__ import annotations

from typing import Any

import numpy as np
from scipy import ndimage

from protocol.errors import UserError

PHI_OBS = 50
# Retries per seeker before random_team gives up on a map.
MAX_TRIES = 200

_FOUR_CONNECTED = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], dtype=bool)

Cell = tuple[int, int]
Team = dict[str, Any]


def traversable(occ: np.ndarray, phi_obs: int = PHI_OBS) -> np.ndarray:
    """Boolean mask ``[y, x]`` of cells a seeker may enter."""
    occ = np.asarray(occ)
    return (occ >= 0) & (occ <= phi_obs)


def components(occ: np.ndarray, phi_obs: int = PHI_OBS) -> np.ndarray:
    """Labels ``[y, x]`` of the 4-connected traversable regions (0 = not traversable)."""
    labels, _ = ndimage.label(traversable(occ, phi_obs), structure=_FOUR_CONNECTED)
    return labels


def manhattan(a: Cell, b: Cell) -> int:
    return abs(a[0] - b[0]) + abs(a[1] - b[1])


# --- format -----------------------------------------------------------------


def _cell(value: Any, what: str) -> Cell:
    if (
        isinstance(value, (list, tuple))
        and len(value) == 2
        and all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in value)
    ):
        return (int(value[0]), int(value[1]))
    raise UserError(f"team: {what} must be a cell [x, y] of two integers, got {value!r}")


def _shift(team: Team, delta: int) -> Team:
    if not isinstance(team, dict) or "seekers" not in team or "supporter" not in team:
        raise UserError("team: must be a mapping with 'supporter' and 'seekers'")
    seekers = team["seekers"]
    if not isinstance(seekers, (list, tuple)) or not seekers:
        raise UserError("team: 'seekers' must be a non-empty list")
    sx, sy = _cell(team["supporter"], "supporter")
    out_seekers = []
    for i, seeker in enumerate(seekers, start=1):
        if not isinstance(seeker, dict) or "start" not in seeker or "goal" not in seeker:
            raise UserError(f"team: seeker {i} must be a mapping with 'start' and 'goal'")
        start = _cell(seeker["start"], f"seeker {i} start")
        goal = _cell(seeker["goal"], f"seeker {i} goal")
        out_seekers.append(
            {
                "start": (start[0] + delta, start[1] + delta),
                "goal": (goal[0] + delta, goal[1] + delta),
            }
        )
    return {"supporter": (sx + delta, sy + delta), "seekers": out_seekers}


def team_to_internal(team_1indexed: Team) -> Team:
    """The paper's 1-indexed team (configs, results) -> 0-indexed cells."""
    return _shift(team_1indexed, -1)


def team_to_external(team_0indexed: Team) -> Team:
    """0-indexed team -> the paper's 1-indexed cells (inverse of ``team_to_internal``)."""
    return _shift(team_0indexed, +1)


# --- validation -------------------------------------------------------------


def validate_team(occ: np.ndarray, team: Team, phi_obs: int = PHI_OBS) -> None:
    """Raise :class:`UserError` unless every seeker of the 0-indexed ``team`` can reach its goal.

    Checks: every cell on the map; every start and goal traversable; a
    4-connected traversable path from each start to its goal. Messages give
    cells 1-indexed, as the user wrote them.
    """
    occ = np.asarray(occ)
    h, w = occ.shape
    team = _shift(team, 0)  # checks the format
    labels = components(occ, phi_obs)

    def on_map(c: Cell) -> bool:
        return 0 <= c[0] < w and 0 <= c[1] < h

    def ext(c: Cell) -> str:
        return f"({c[0] + 1}, {c[1] + 1})"

    if not on_map(team["supporter"]):
        raise UserError(f"team: supporter {ext(team['supporter'])} is off the {w}x{h} map")
    for i, seeker in enumerate(team["seekers"], start=1):
        for role in ("start", "goal"):
            c = seeker[role]
            if not on_map(c):
                raise UserError(f"team: seeker {i} {role} {ext(c)} is off the {w}x{h} map")
            o = int(occ[c[1], c[0]])
            if not 0 <= o <= phi_obs:
                what = "unknown" if o < 0 else f"occupancy {o} > phi_obs {phi_obs}"
                raise UserError(f"team: seeker {i} {role} {ext(c)} is on an obstacle ({what})")
        s, g = seeker["start"], seeker["goal"]
        if labels[s[1], s[0]] != labels[g[1], g[0]]:
            raise UserError(
                f"team: seeker {i} has no path from start {ext(s)} to goal {ext(g)} "
                f"through cells with occupancy <= {phi_obs}"
            )


# --- random teams -----------------------------------------------------------


def random_team(
    occ: np.ndarray,
    n_seekers: int,
    trial: int,
    base_seed: int = 0,
    phi_obs: int = PHI_OBS,
    min_distance: int | None = None,
) -> Team:
    """The ``trial``-th random team (0-indexed cells) on ``occ``, the same for every caller.

    Starts and goals are traversable, start and goal of a seeker are
    4-connected through traversable cells and at least ``min_distance`` apart
    (Manhattan; default half the shorter map side), starts are pairwise
    distinct and so are goals. The supporter may start anywhere.
    """
    occ = np.asarray(occ)
    if occ.ndim != 2 or occ.size == 0:
        raise UserError(f"random team: the map must be a non-empty 2-D grid, got shape {occ.shape}")
    if not isinstance(n_seekers, (int, np.integer)) or n_seekers < 1:
        raise UserError(f"random team: need at least one seeker, got {n_seekers!r}")
    if trial < 0 or base_seed < 0:
        raise UserError(f"random team: trial and seed must be >= 0, got trial {trial}, seed {base_seed}")
    h, w = occ.shape
    if min_distance is None:
        min_distance = min(h, w) // 2
    rng = np.random.default_rng([int(base_seed), int(trial)])

    labels = components(occ, phi_obs)
    ys, xs = np.nonzero(labels)  # row-major, so the order is fixed
    comp = labels[ys, xs]
    # Manhattan distance is max(|d(x+y)|, |d(x-y)|): the farthest cell of a
    # region from p follows from the region's extremes of x+y and x-y.
    s, d = xs + ys, xs - ys
    n_labels = int(labels.max())
    s_max = ndimage.maximum(s, comp, np.arange(1, n_labels + 1)) if n_labels else []
    s_min = ndimage.minimum(s, comp, np.arange(1, n_labels + 1)) if n_labels else []
    d_max = ndimage.maximum(d, comp, np.arange(1, n_labels + 1)) if n_labels else []
    d_min = ndimage.minimum(d, comp, np.arange(1, n_labels + 1)) if n_labels else []
    if n_labels:
        k = comp - 1
        reach = np.maximum.reduce(
            [
                np.asarray(s_max)[k] - s,
                s - np.asarray(s_min)[k],
                np.asarray(d_max)[k] - d,
                d - np.asarray(d_min)[k],
            ]
        )
        eligible = reach >= min_distance
    else:
        eligible = np.zeros(0, dtype=bool)
    if not eligible.any():
        raise UserError(
            f"random team: the {w}x{h} map has no two connected traversable cells "
            f"(occupancy <= {phi_obs}) at least {min_distance} apart"
        )

    used_starts: set[int] = set()
    used_goals: set[int] = set()
    seekers = []
    for i in range(1, int(n_seekers) + 1):
        for _ in range(MAX_TRIES):
            free_starts = np.flatnonzero(eligible)
            free_starts = free_starts[~np.isin(free_starts, list(used_starts))]
            if free_starts.size == 0:
                break
            a = int(free_starts[rng.integers(free_starts.size)])
            dist = np.abs(xs - xs[a]) + np.abs(ys - ys[a])
            goals = np.flatnonzero((comp == comp[a]) & (dist >= min_distance))
            goals = goals[~np.isin(goals, list(used_goals))]
            if goals.size == 0:
                continue
            b = int(goals[rng.integers(goals.size)])
            used_starts.add(a)
            used_goals.add(b)
            seekers.append(
                {"start": (int(xs[a]), int(ys[a])), "goal": (int(xs[b]), int(ys[b]))}
            )
            break
        else:
            raise UserError(
                f"random team: could not place seeker {i} of {n_seekers} on the {w}x{h} map "
                f"(distinct start and goal, connected, >= {min_distance} apart) "
                f"in {MAX_TRIES} tries"
            )
        if len(seekers) < i:
            raise UserError(
                f"random team: the {w}x{h} map has only {int(eligible.sum())} possible start "
                f"cells (a connected goal >= {min_distance} away) for {n_seekers} seekers"
            )
    supporter = (int(rng.integers(w)), int(rng.integers(h)))
    return {"supporter": supporter, "seekers": seekers}
