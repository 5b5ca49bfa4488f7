"""The terrain calibration: on the paper's Figure 8 team, our UI and FI₁ (the baselines only, never MILP)
cost what the paper's do, within its tolerance (services.experiments.calibrate, docs/decisions.md)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from services.experiments import calibrate
from sim_vehicles import worldgen
from sim_vehicles.mapio import load_map
from pathlib import Path

MAPS = Path(__file__).resolve().parents[1] / "configs" / "maps"


@pytest.fixture(scope="module")
def committed():
    return calibrate.baseline_ratios(load_map(MAPS / "terrain32.yaml").occ)


def test_committed_terrain32_matches_the_papers_baselines(committed):
    b = committed
    assert b.all_reached
    assert abs(b.total / calibrate.PAPER_TOTAL - 1) <= 0.20  # UI/FI₁ within ±20 % of 3.35
    s1, s2, s3 = b.per_seeker
    assert s2 >= calibrate.TRAPPED_MIN and s3 >= calibrate.TRAPPED_MIN  # seekers 2 and 3 trapped
    assert s1 <= calibrate.FREE_MAX < min(s2, s3)  # seeker 1 not
    assert calibrate.problems(b) == []


def test_committed_map_is_the_calibrated_candidate(committed):
    why, b = calibrate.evaluate(worldgen.TERRAIN_SEED, worldgen.TRAPS)
    assert why == [] and b == committed


def test_paper_ratios_and_distance():
    assert round(calibrate.PAPER_TOTAL, 2) == 3.35
    assert [round(r, 1) for r in calibrate.PAPER_SEEKERS] == [1.2, 6.1, 4.7]
    exact = calibrate.Baselines(tuple(calibrate.PAPER_SEEKERS), (1.0, 1.0, 1.0), True)
    # per-seeker ratios equal to the paper's, total off by its own weighting
    assert calibrate.distance(exact) == pytest.approx(abs(math.log(exact.total / calibrate.PAPER_TOTAL)))


def test_problems_name_what_is_off():
    b = calibrate.Baselines((100.0, 100.0, 100.0), (100.0, 100.0, 100.0), True)
    why = calibrate.problems(b)
    assert any("total" in w for w in why) and any("seeker 2 not trapped" in w for w in why)
    assert calibrate.problems(calibrate.Baselines((120.0, 500.0, 400.0), (100.0, 100.0, 100.0), True)) == []
    assert "seeker 1 trapped" in " ".join(calibrate.problems(
        calibrate.Baselines((300.0, 450.0, 300.0), (100.0, 100.0, 100.0), True)))


def test_the_calibration_never_runs_milp(monkeypatch):
    """MILP's results on the calibrated map stay predictions: the calibration runs only UI and FI₁."""
    from services.core import simulator

    seen = []
    real = simulator.run_simulation

    def spy(sc, framework, *a, **kw):
        seen.append(framework)
        return real(sc, framework, *a, **kw)

    monkeypatch.setattr(simulator, "run_simulation", spy)
    calibrate.baseline_ratios(np.asarray(load_map(MAPS / "terrain32.yaml").occ))
    assert sorted(seen) == ["fi1", "ui"]
