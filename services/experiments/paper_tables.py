"""The paper's own numbers: its Tables 1-2, one run of the Figure 8 team on its 32x32 terrain, B = 27.

Written once here for the report (our ratios beside the paper's) and the terrain calibration
(UI and FI₁ only).
"""
from __future__ import annotations

PAPER = {"ui": (6637.6, 0), "fi1": (1979.0, 9996), "milp1": (1957.3, 1041),
         "fi0": (2038.0, 9114), "milp0": (2155.5, 925)}
"""framework -> (total cost, supporter data in cells)."""
PAPER_SEEKER_COSTS = {"ui": (1060.1, 2599.7, 2977.8), "fi1": (917.7, 426.5, 634.8)}
"""framework -> the cost of seekers 1, 2 and 3 (they sum to the totals above)."""
