"""Calibrate the terrain generator on the paper's BASELINES only: UI and FI₁ on the Figure 8 team.

The paper's Table 1 (its terrain, the Figure 8 team): UI costs 3.35× FI₁ in total,
6.1× and 4.7× for seekers 2 and 3 (trapped without help) and 1.2× for seeker 1.
:func:`baseline_ratios` runs our UI and FI₁ (the simulator itself, eqs. 1-11: no
MILP, no VoI) on a candidate 32×32 terrain with that team; :func:`acceptable`
says whether it matches; :func:`search` walks the generator's seeds from 0.

MILP never enters the calibration, so MILP's results on the calibrated map stay
predictions (docs/decisions.md).

``python -m services.experiments.calibrate [--seeds A:B] [--verbose]`` prints the
(seed, trap) closest to the paper's ratios among those that match; sim_vehicles.worldgen records it
(TERRAIN_SEED, TRAPS, with SLOPE_EXPONENT = 6).
"""
from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.experiments.paper_tables import PAPER, PAPER_SEEKER_COSTS

PAPER_TOTAL = PAPER["ui"][0] / PAPER["fi1"][0]  # 3.35
PAPER_SEEKERS = tuple(u / f for u, f in zip(PAPER_SEEKER_COSTS["ui"], PAPER_SEEKER_COSTS["fi1"]))  # 1.16, 6.10, 4.69
TOTAL_TOLERANCE = 0.20
"""The total UI/FI₁ ratio must lie within ±20 % of the paper's 3.35."""
TRAPPED_MIN = 2.5
"""Seekers 2 and 3 count as trapped when UI costs them at least this many times FI₁."""
FREE_MAX = 2.0
"""Seeker 1 is not trapped: UI costs it at most this many times FI₁ (the paper: 1.2)."""
CONFIG = Path(__file__).resolve().parents[2] / "configs" / "terrain32.yaml"


@dataclass(frozen=True)
class Baselines:
    ui: tuple[float, ...]
    fi1: tuple[float, ...]
    all_reached: bool

    @property
    def total(self) -> float:
        return sum(self.ui) / sum(self.fi1)

    @property
    def per_seeker(self) -> tuple[float, ...]:
        return tuple(u / f if f > 0 else float("inf") for u, f in zip(self.ui, self.fi1))


def baseline_ratios(occ32: np.ndarray, config: Path = CONFIG) -> Baselines:
    """UI and FI₁ per-seeker costs on ``occ32`` with the config's (the paper's Figure 8) team and parameters."""
    from dataclasses import replace

    from services.core.simulator import run_simulation
    from services.runtime.config import load_config

    sc = replace(load_config(config), occ=np.asarray(occ32, dtype=np.int16))
    ui = run_simulation(sc, "ui")
    fi1 = run_simulation(sc, "fi1")
    return Baselines(tuple(s.cost for s in ui.seekers), tuple(s.cost for s in fi1.seekers),
                     ui.all_reached and fi1.all_reached)


def problems(b: Baselines) -> list[str]:
    """Why ``b`` does not match the paper's baselines (empty when it does)."""
    out = []
    if not b.all_reached:
        out.append("a seeker did not reach its goal")
    lo, hi = PAPER_TOTAL * (1 - TOTAL_TOLERANCE), PAPER_TOTAL * (1 + TOTAL_TOLERANCE)
    if not lo <= b.total <= hi:
        out.append(f"UI/FI₁ total {b.total:.2f} outside [{lo:.2f}, {hi:.2f}]")
    r = b.per_seeker
    for k in (1, 2):
        if r[k] < TRAPPED_MIN:
            out.append(f"seeker {k + 1} not trapped (UI/FI₁ {r[k]:.2f} < {TRAPPED_MIN})")
    if r[0] > FREE_MAX:
        out.append(f"seeker 1 trapped (UI/FI₁ {r[0]:.2f} > {FREE_MAX})")
    return out


def acceptable(b: Baselines) -> bool:
    return not problems(b)


TRAP_GRID = [(t, width, depth) for t in (0.3, 0.45, 0.6, 0.75) for width in (20, 30, 40) for depth in (10, 18, 26)]
"""Seeker 3's trap candidates (fraction of its route, width, depth in 64x64 cells), in search order."""


def evaluate(seed: int, traps: dict | None = None, slope: float | None = None) -> tuple[list[str], Baselines | None]:
    """Structural problems of the terrain (worldgen's checks), else its baseline problems."""
    from sim_vehicles import worldgen

    t64 = worldgen.terrain(seed, slope=slope, traps=traps if traps is not None else {})
    t32 = worldgen.downsample2(t64)
    structural = []
    for name, occ in (("terrain64", t64), ("terrain32", t32)):
        share = float(np.mean(occ > worldgen.PHI_OBS))
        lo, hi = worldgen.OBSTACLE_SHARE_RANGE
        if not lo <= share <= hi:
            structural.append(f"{name}: obstacle share {share:.3f}")
        structural += [f"{name}: {p}" for p in worldgen.team_problems(occ, worldgen.DEFAULT_TEAMS[name])]
    if structural:
        return structural, None
    b = baseline_ratios(t32)
    return problems(b), b


def distance(b: Baselines) -> float:
    """How far ``b`` is from the paper's baselines: sum of |log ratio| over the total and each seeker."""
    ours = (b.total, *b.per_seeker)
    paper = (PAPER_TOTAL, *PAPER_SEEKERS)
    return float(sum(abs(math.log(o / p)) for o, p in zip(ours, paper)))


def search(seeds, traps_for_seeker3=TRAP_GRID, log=None) -> tuple[int, dict, Baselines]:
    """The (seed, traps) closest to the paper's baselines (:func:`distance`) among those that match.

    For each seed: without traps, then with each of seeker 3's candidate traps;
    ties go to the earlier candidate.
    """
    best = None
    for seed in seeds:
        for trap in [None] + list(traps_for_seeker3):
            traps = {} if trap is None else {3: trap}
            why, b = evaluate(seed, traps)
            if log is not None:
                log(seed, traps, why, b)
            if not why and (best is None or distance(b) < best[0]):
                best = (distance(b), seed, traps, b)
            if b is None and trap is None:
                break  # structurally unfit without a trap: a trap only adds walls
    if best is None:
        raise RuntimeError("no terrain seed in the range matches the paper's baselines")
    return best[1], best[2], best[3]


def _fmt(b: Baselines) -> str:
    return (f"UI/FI₁ total {b.total:.2f} (paper {PAPER_TOTAL:.2f}); per seeker "
            + ", ".join(f"{r:.2f}" for r in b.per_seeker)
            + " (paper " + ", ".join(f"{r:.1f}" for r in PAPER_SEEKERS) + ")")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.experiments.calibrate", description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="0:81", help="terrain seeds to try, A:B (B exclusive) or A,B,C "
                                                   "(default: %(default)s, the search that chose the committed map)")
    p.add_argument("--verbose", action="store_true", help="one line per candidate tried")
    a = p.parse_args(argv)
    if ":" in a.seeds:
        lo, hi = (int(v) for v in a.seeds.split(":"))
        seeds = range(lo, hi)
    else:
        seeds = [int(v) for v in a.seeds.split(",")]

    def log(seed, traps, why, b):
        if a.verbose:
            print(f"seed {seed} traps {traps}: " + ("ok" if not why else "; ".join(why)) + (f" — {_fmt(b)}" if b else ""))

    seed, traps, b = search(seeds, log=log)
    print(f"closest match: seed {seed}, traps {traps} — {_fmt(b)} (distance {distance(b):.3f})")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
