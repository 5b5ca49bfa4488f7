"""Ground truth: the world map that simulated vehicles sense and move in."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol.messages import Cell, SensorPatch

MOVES_4 = ((1, 0), (-1, 0), (0, 1), (0, -1))
MOVES_8 = MOVES_4 + ((1, 1), (1, -1), (-1, 1), (-1, -1))


@dataclass
class World:
    occ: np.ndarray  # int, (H, W), [y, x], row 0 = bottom
    phi_obs: int = 50

    @property
    def shape(self) -> tuple[int, int]:
        return self.occ.shape

    @property
    def width(self) -> int:
        return self.occ.shape[1]

    @property
    def height(self) -> int:
        return self.occ.shape[0]

    def inside(self, cell: Cell) -> bool:
        return 0 <= cell[0] < self.width and 0 <= cell[1] < self.height

    def traversable(self, cell: Cell) -> bool:
        return self.inside(cell) and int(self.occ[cell[1], cell[0]]) <= self.phi_obs

    def sense(self, agent: int, step: int, pos: Cell, n: int) -> SensorPatch:
        """The n x n window centred on ``pos``, clipped to the map."""
        half = n // 2
        x0, y0 = max(pos[0] - half, 0), max(pos[1] - half, 0)
        x1, y1 = min(pos[0] + half, self.width - 1), min(pos[1] + half, self.height - 1)
        block = self.occ[y0:y1 + 1, x0:x1 + 1]
        return SensorPatch(agent, step, x0, y0, x1 - x0 + 1, y1 - y0 + 1, tuple(block.ravel().tolist()))

    def ground_move(self, pos: Cell, target: Cell) -> tuple[Cell, bool]:
        """A UGV's one-cell 4-connected move; it refuses to enter an obstacle."""
        d = (target[0] - pos[0], target[1] - pos[1])
        if d not in MOVES_4 or not self.traversable(target):
            return pos, False
        return target, True

    def air_move(self, pos: Cell, target: Cell) -> tuple[Cell, bool]:
        """A UAV's one-cell 8-connected move; occupancy does not matter."""
        d = (target[0] - pos[0], target[1] - pos[1])
        if (d not in MOVES_8 and d != (0, 0)) or not self.inside(target):
            return pos, False
        return target, True
