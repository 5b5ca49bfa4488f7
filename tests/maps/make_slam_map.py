"""Writes ``configs/maps/turtlebot3_world.pgm`` / ``.yaml``: a map shaped like the one map_saver saves
after SLAM in the TurtleBot3 world (a hexagonal arena with a 3 x 3 grid of pillars).

As map_saver writes it: P5, trinary, free 254, occupied 0, unknown 205; unknown space all
around the mapped arena, inside the pillars (the lidar never sees in) and in a few unobserved
specks near the walls; a ragged, one-to-two-pixel wall. Deterministic (seeded), so the committed
files are what ``python tests/maps/make_slam_map.py`` writes.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

W, H = 140, 120          # cells (0.05 m each: 7 m x 6 m), like map_saver's padded image
RES = 0.05
CX, CY = 68.5, 61.0      # arena centre (pixels, image rows from the top)
R = 42.0                 # hexagon circumradius (2.1 m)
PILLAR_R = 3.2           # 0.16 m pillars
PILLAR_GAP = 21.0        # 1.05 m apart
FREE, OCC, UNKNOWN = 254, 0, 205

YAML = """image: turtlebot3_world.pgm
mode: trinary
resolution: 0.05
origin: [-3.42, -3.0, 0]
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
"""


def hexagon_distance(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Distance-like measure: 1 on the hexagon's edge (flat top and bottom)."""
    ax, ay = np.abs(x), np.abs(y)
    return np.maximum(ay / (R * math.sqrt(3) / 2), (ax + ay / math.sqrt(3)) / R)


def make() -> np.ndarray:
    rng = np.random.default_rng(3)
    yy, xx = np.mgrid[0:H, 0:W].astype(float)
    d = hexagon_distance(xx - CX, yy - CY)
    jitter = rng.normal(0.0, 0.004, size=d.shape)
    img = np.full((H, W), UNKNOWN, dtype=np.uint8)
    inside = d + jitter < 0.965
    img[inside] = FREE
    wall = (d + jitter >= 0.965) & (d + jitter < 1.0 + rng.uniform(0.0, 0.02, size=d.shape))
    img[wall] = OCC
    for i in (-1, 0, 1):
        for j in (-1, 0, 1):
            px, py = CX + i * PILLAR_GAP, CY + j * PILLAR_GAP
            r = np.hypot(xx - px, yy - py)
            img[r < PILLAR_R + 0.8] = OCC
            img[r < PILLAR_R - 0.6] = UNKNOWN  # never seen from outside
    # unobserved specks in the free space just inside the wall
    specks = inside & (d > 0.9) & (rng.random(d.shape) < 0.04)
    img[specks] = UNKNOWN
    return img


def main() -> None:
    here = Path(__file__).resolve().parents[2] / "configs" / "maps"
    img = make()
    (here / "turtlebot3_world.pgm").write_bytes(b"P5\n%d %d\n255\n" % (W, H) + img.tobytes())
    (here / "turtlebot3_world.yaml").write_text(YAML)


if __name__ == "__main__":
    main()
