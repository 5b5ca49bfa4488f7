"""The sweep's fast path (no decoding) gives exactly the full frame path's results."""
from __future__ import annotations

import pytest

from services.runtime.runs import run_one
from services.runtime.config import load_config, trial_team

FIELDS = ("seekers", "total_cost", "cells_sent", "bits_sent", "wire_bytes", "steps", "all_reached",
          "max_bits_per_period", "budget_refused")


@pytest.mark.parametrize("config", ["configs/terrain32.yaml", "configs/maze30.yaml"])
@pytest.mark.parametrize("framework", ["ui", "fi0", "fi1", "milp0", "milp1"])
def test_fast_path_equals_frames(config, framework):
    sc = load_config(config)
    for trial in (0, 5):
        team = trial_team(sc, trial)
        full = run_one(sc, framework, 12, team, trial, None, wire_log=False).to_json()
        fast = run_one(sc, framework, 12, team, trial, None, wire_log=False, fast=True).to_json()
        for key in FIELDS:
            assert fast[key] == full[key], (key, trial)
