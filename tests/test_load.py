"""A short version of the load benchmark: 128×128, 20 seekers over Zenoh, lockstep and 10 Hz."""
from __future__ import annotations

import json

from services.commands.cli import main


def test_short_load_run(tmp_path):
    out = tmp_path / "load"
    rc = main(["bench-load", "--size", "128", "--seekers", "20", "--mode", "both", "--runs", "2",
               "--minutes", "0", "--max-steps", "25", "--rate", "10", "--out", str(out)])
    assert rc == 0
    data = json.loads((out / "load.json").read_text())
    lock, free = data["modes"]["lockstep"], data["modes"]["free-running"]
    assert lock["missed_steps"] == 0 and free["missed_steps"] == 0  # lockstep never loses a step
    assert lock["steps"] == 2 * 25 and free["steps"] == 2 * 25
    assert free["jitter_ms_mean"] >= 0 and "overruns" in free  # jitter is reported, not asserted
    # memory does not climb run after run once warm (4 runs in one process)
    assert data["rss_mb"]["growth_after_warmup"] < 50
