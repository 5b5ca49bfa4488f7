"""Scenario configs: one YAML file names the map and holds every parameter.

Layout (every key validated; unknown keys are errors)::

    map: maps/terrain32.yaml      # ROS map_server YAML, relative to this file
    unknown: occupied             # the map's unknown cells: occupied (default), free or error
    crop_known: false             # true: cut the map to the smallest box holding its known cells
    params: {...}                 # services.core.params.Params; defaults = the paper's box
    team:                         # the paper's 1-indexed (x, y) cells
      supporter: [8, 8]
      seekers:
        - {start: [17, 28], goal: [20, 13]}
    sim:
      max_steps: null             # null = 4 * W * H
      budget_cells: 27            # default budget when the CLI gives none
      trial_min_distance: null    # null = half the map side
      seed: 0                     # base seed of the random trial teams
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import yaml

from protocol.errors import ConfigError, UserError
from protocol.ids import MAX_MAP_SIDE, MAX_SEEKERS
from protocol.safeio import short_repr
from services.core.params import Params
from services.core.scenario import Scenario, SimSettings, Team

TOP_KEYS = {"map", "unknown", "crop_known", "params", "team", "sim", "name", "links"}
SIM_KEYS = {"max_steps", "budget_cells", "trial_min_distance", "seed"}

def _cell(value: Any, where: str) -> tuple[int, int]:
    if (not isinstance(value, (list, tuple)) or len(value) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in value)):
        raise ConfigError(f"{where}: must be a pair of integers [x, y] (got {short_repr(value)})")
    return int(value[0]), int(value[1])


def parse_team(data: Any, where: str = "team") -> tuple[tuple[int, int], list[tuple[tuple[int, int], tuple[int, int]]]]:
    """Parse a 1-indexed team mapping (still 1-indexed)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: must be a mapping with 'supporter' and 'seekers'")
    extra = sorted(set(data) - {"supporter", "seekers"})
    if extra:
        raise ConfigError(f"{where}: unknown key {extra[0]!r}")
    if "supporter" not in data or "seekers" not in data:
        raise ConfigError(f"{where}: needs 'supporter' and 'seekers'")
    sup = _cell(data["supporter"], f"{where}.supporter")
    seekers = data["seekers"]
    if not isinstance(seekers, list) or not seekers:
        raise ConfigError(f"{where}.seekers: must be a non-empty list")
    if len(seekers) > MAX_SEEKERS:
        raise ConfigError(f"{where}.seekers: {len(seekers)} seekers; at most {MAX_SEEKERS} "
                          "(one MAVLink system id each, below the clock's)")
    out = []
    for i, s in enumerate(seekers, 1):
        w = f"{where}.seekers[{i}]"
        if not isinstance(s, dict) or set(s) != {"start", "goal"}:
            raise ConfigError(f"{w}: must be a mapping with exactly 'start' and 'goal'")
        out.append((_cell(s["start"], f"{w}.start"), _cell(s["goal"], f"{w}.goal")))
    return sup, out


def check_team(team: Team, occ: np.ndarray, phi_obs: int) -> None:
    """Every cell on the map; seekers' starts and goals traversable (1-indexed in messages)."""
    h, w = occ.shape

    def on_map(c: tuple[int, int], what: str) -> None:
        if not (0 <= c[0] < w and 0 <= c[1] < h):
            raise ConfigError(f"team: {what} ({c[0] + 1}, {c[1] + 1}) is off the {w}x{h} map "
                              f"(cells are 1-indexed, 1..{w} x 1..{h})")

    on_map(team.supporter, "supporter")
    for i, (s, g) in enumerate(team.seekers, 1):
        for c, what in ((s, "start"), (g, "goal")):
            on_map(c, f"seeker {i} {what}")
            o = int(occ[c[1], c[0]])
            if o > phi_obs:
                raise ConfigError(f"team: seeker {i} {what} ({c[0] + 1}, {c[1] + 1}) is on an obstacle "
                                  f"(occupancy {o} > phi_obs {phi_obs})")


def world_map(map_path: Path, unknown: str, crop: bool):
    """The map file as a world: cut to its known area when ``crop``, then unknown cells per ``unknown``.

    Returns ``(grid, offset)``, ``offset`` the map-file cell of the world's cell (0, 0).
    """
    from sim_vehicles.mapio import crop_known, fill_unknown, load_map

    grid = load_map(map_path)
    offset = (0, 0)
    if crop:
        grid, offset = crop_known(grid)
    return fill_unknown(grid, unknown, source=map_path, cropped=crop), offset


def _unknown_choice(data: dict, unknown: str | None, crop_known: bool | None) -> tuple[str, bool]:
    from sim_vehicles.mapio import DEFAULT_UNKNOWN_POLICY, check_unknown_policy

    if unknown is None:
        unknown = data.get("unknown", DEFAULT_UNKNOWN_POLICY)
        try:
            check_unknown_policy(unknown, "unknown")
        except UserError as exc:
            raise ConfigError(str(exc)) from None
    else:
        check_unknown_policy(unknown, "--unknown")
    if crop_known is None:
        crop_known = data.get("crop_known", False)
        if not isinstance(crop_known, bool):
            raise ConfigError(f"crop_known: must be true or false (got {crop_known!r})")
    return unknown, bool(crop_known)


def load_config(path: str | Path, map_override: str | Path | None = None, *, validate_team: bool = True,
                unknown: str | None = None, crop_known: bool | None = None) -> Scenario:
    """Load and validate a scenario config; ``validate_team=False`` when a --trial team replaces it.

    ``unknown`` / ``crop_known`` (the command line's ``--unknown`` / ``--crop-known``) override
    the config's ``unknown:`` / ``crop_known:``. The team's cells are the map file's cells; with
    ``crop_known`` they move with the crop (and must lie in the known area).
    """

    from protocol.safeio import InputFileError, read_text_file, safe_load_yaml

    path = Path(path)
    try:
        text = read_text_file(path)  # regular files of at most 1 MiB of UTF-8 only
    except InputFileError as exc:
        raise ConfigError(f"{path}: config file {'not found' if str(exc) == 'does not exist' else exc}") from None
    try:
        data = safe_load_yaml(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        if mark is None and str(exc):
            raise ConfigError(f"{path}: {exc}") from None
        at = f" at line {mark.line + 1}" if mark else ""
        raise ConfigError(f"{path}: not valid YAML{at}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: must be a YAML mapping")
    extra_keys = sorted(set(data) - TOP_KEYS)
    if extra_keys:
        raise ConfigError(f"{path}: unknown key {extra_keys[0]!r} (known: {', '.join(sorted(TOP_KEYS))})")
    try:
        if map_override is not None:
            map_path = Path(map_override)
        else:
            if "map" not in data or not isinstance(data["map"], str):
                raise ConfigError("map: must name a map_server YAML file")
            map_path = (path.parent / data["map"]).resolve()
        policy, crop = _unknown_choice(data, unknown, crop_known)
        grid, offset = world_map(map_path, policy, crop)
        occ = np.asarray(grid.occ)
        if max(occ.shape) > MAX_MAP_SIDE:
            raise ConfigError(f"map {map_path} is {occ.shape[1]}x{occ.shape[0]} cells; at most {MAX_MAP_SIDE} "
                              "cells a side (the dialect's uint16 cell coordinates)")
        params = Params.from_mapping(data.get("params"))
        if occ.max() > params.phi_max:
            raise ConfigError(f"params.phi_max: map {map_path} has occupancy {int(occ.max())} > phi_max {params.phi_max}")
        for name in ("n_h", "n_s"):
            n = getattr(params, name)
            if n > max(occ.shape):
                raise ConfigError(f"params.{name}: a {n}-cell window is larger than the "
                                  f"{occ.shape[1]}x{occ.shape[0]} map")
        sim_data = data.get("sim") or {}
        if not isinstance(sim_data, dict):
            raise ConfigError("sim: must be a mapping")
        bad = sorted(set(sim_data) - SIM_KEYS)
        if bad:
            raise ConfigError(f"sim: unknown key {bad[0]!r} (known: {', '.join(sorted(SIM_KEYS))})")
        sim = SimSettings(**sim_data)
        for k in ("max_steps", "trial_min_distance"):
            v = getattr(sim, k)
            if v is not None and (not isinstance(v, int) or isinstance(v, bool) or v < 1):
                raise ConfigError(f"sim.{k}: must be a positive integer or null (got {short_repr(v)})")
        if not isinstance(sim.budget_cells, int) or isinstance(sim.budget_cells, bool) or sim.budget_cells < 0:
            raise ConfigError(f"sim.budget_cells: must be an integer >= 0 (got {short_repr(sim.budget_cells)})")
        if not isinstance(sim.seed, int) or isinstance(sim.seed, bool) or sim.seed < 0:
            raise ConfigError(f"sim.seed: must be an integer >= 0 (got {short_repr(sim.seed)})")
        from protocol.faults import link_plan_from_mapping

        links = link_plan_from_mapping(data.get("links"))
        if "team" not in data:
            raise ConfigError("team: missing (supporter and seekers, 1-indexed)")
        sup, seekers = parse_team(data["team"])
        ox, oy = offset
        if validate_team and crop:
            _check_in_crop(sup, seekers, offset, occ.shape)
        team = Team((sup[0] - 1 - ox, sup[1] - 1 - oy),
                    [((s[0] - 1 - ox, s[1] - 1 - oy), (g[0] - 1 - ox, g[1] - 1 - oy)) for s, g in seekers])
        if validate_team:
            try:
                check_team(team, occ, params.phi_obs)
            except ConfigError as exc:
                if map_override is None:
                    raise
                raise ConfigError(f"{exc} (the config's team on the --map map: give --trial K for a random "
                                  "team on it, or a config with a team for it)") from None
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    name = data.get("name") or path.stem
    return Scenario(str(name), map_path, occ.astype(np.int16), params, team, sim, path, data, links,
                    map_offset=offset, map_resolution=grid.resolution, map_origin=grid.origin)


def _check_in_crop(sup, seekers, offset: tuple[int, int], shape: tuple[int, int]) -> None:
    """Every 1-indexed map-file cell of the team inside the box crop_known kept."""
    (ox, oy), (h, w) = offset, shape
    cells = [("supporter", sup)] + [(f"seeker {i} {what}", c) for i, (s, g) in enumerate(seekers, 1)
                                    for what, c in (("start", s), ("goal", g))]
    for what, (x, y) in cells:
        if not (ox < x <= ox + w and oy < y <= oy + h):
            raise ConfigError(f"team: {what} ({x}, {y}) is outside the known area that crop_known keeps "
                              f"(cells {ox + 1}..{ox + w} x {oy + 1}..{oy + h} of the map file)")


def trial_team(sc: Scenario, trial: int, seed: int | None = None) -> Team:
    """The trial-th seeded random team: same for every framework and budget."""
    from sim_vehicles.teams import random_team

    if trial < 0:
        raise UserError(f"--trial: must be >= 0 (got {trial})")
    team = random_team(sc.occ, len(sc.team.seekers), trial,
                       base_seed=sc.sim.seed if seed is None else seed,
                       phi_obs=sc.params.phi_obs, min_distance=sc.sim.trial_min_distance)
    return Team(tuple(team["supporter"]), [(tuple(s["start"]), tuple(s["goal"])) for s in team["seekers"]])
