"""A scenario as the core sees it: the map, the paper's parameters, the team, the run settings.

Pure data and arithmetic (b0, the bits per cell of Section III-B); reading configs from files is
``services.runtime.config``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from protocol.errors import ConfigError
from services.core.params import Params

FRAMEWORKS = {
    # name: (policy, exploration)
    "ui": ("none", "default"),
    "fi0": ("fi", "default"),
    "fi1": ("fi", "utility"),
    "milp0": ("milp", "default"),
    "milp1": ("milp", "utility"),
}
FRAMEWORK_LABELS = {"ui": "UI", "fi0": "FI₀", "fi1": "FI₁", "milp0": "MILP₀", "milp1": "MILP₁"}


@dataclass
class Team:
    """0-indexed cells; seekers are numbered 1..r as in the paper."""

    supporter: tuple[int, int]
    seekers: list[tuple[tuple[int, int], tuple[int, int]]]  # (start, goal)


@dataclass
class SimSettings:
    max_steps: int | None = None
    budget_cells: int = 27
    trial_min_distance: int | None = None
    seed: int = 0


@dataclass
class Scenario:
    name: str
    map_path: Path
    occ: np.ndarray
    params: Params
    team: Team
    sim: SimSettings
    config_path: Path | None = None
    raw: dict[str, Any] = field(default_factory=dict)
    links: Any = None
    """protocol.faults.LinkPlan: the radio's faults (none by default: the paper's perfect links)."""
    map_offset: tuple[int, int] = (0, 0)
    """The map file's cell of cell (0, 0) (not (0, 0) when the map was cropped to its known area)."""
    map_resolution: float = 1.0
    """Metres per cell (the map file's ``resolution``)."""
    map_origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """World pose ``(x, y, yaw)`` of cell (0, 0)'s lower-left corner (map_server's ``origin``, moved by a crop)."""

    @property
    def width(self) -> int:
        return int(self.occ.shape[1])

    @property
    def height(self) -> int:
        return int(self.occ.shape[0])

    @property
    def max_steps(self) -> int:
        return self.sim.max_steps or 4 * self.width * self.height


def default_b0(width: int, height: int, phi_max: int) -> int:
    """Bits of an occupancy value plus twice the bits of a coordinate (17 on 32x32)."""
    occ_bits = max(1, math.ceil(math.log2(phi_max + 1)))
    coord_bits = max(1, math.ceil(math.log2(max(width, height))))
    return occ_bits + 2 * coord_bits


def scenario_b0(sc: Scenario) -> int:
    minimum = default_b0(sc.width, sc.height, sc.params.phi_max)
    if sc.params.b0_bits is None:
        return minimum
    if sc.params.b0_bits < minimum:
        raise ConfigError(f"params.b0_bits: {sc.params.b0_bits} bits cannot hold a cell of this map "
                          f"(needs at least {minimum})")
    return sc.params.b0_bits
