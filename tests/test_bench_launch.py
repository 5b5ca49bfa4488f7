"""The README's launch benchmark command, run verbatim: `flysend run` and `flysend launch` side by side
on the same trial, with the same numbers (the bench refuses to report when they disagree), and the
measurements the README quotes. No timing bound is asserted: the machine is shared."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def bench_lines() -> list[str]:
    text = README.split("<!-- launch-bench-command", 1)[1]
    body = text.split("```sh\n", 1)[1].split("```", 1)[0]
    return [ln for ln in body.splitlines() if ln.strip()]


def test_the_readme_launch_benchmark_runs_as_written(tmp_path):
    lines = bench_lines()
    assert lines == [".venv/bin/python bench/bench_launch.py --repeat 3 --out out/bench/launch.json"]
    # A checkout as the README assumes it: `.venv/bin/python` (this interpreter) and bench/.
    venv = tmp_path / ".venv" / "bin"
    venv.mkdir(parents=True)
    (venv / "python").write_text(f'#!/bin/sh\nexec {sys.executable} "$@"\n')
    (venv / "python").chmod(0o755)
    (tmp_path / "bench").symlink_to(ROOT / "bench")
    p = subprocess.run(["bash", "-c", lines[0]], cwd=tmp_path, capture_output=True, text=True, timeout=1200,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    doc = json.loads((tmp_path / "out" / "bench" / "launch.json").read_text())
    assert doc["repeat"] == 3 and len(doc["runs"]) == 3
    assert (doc["config"], doc["framework"], doc["budget_cells"]) == ("configs/terrain32.yaml", "milp1", 27)
    med = doc["median"]
    for key in ("run_wall_s", "launch_wall_s", "wall_ratio", "cpu_ratio", "start_to_step0_s", "lockstep_s",
                "run_step_ms", "launch_step_ms", "overhead_step_ms", "zenoh_rtt_ms", "launcher_cpu_s"):
        assert isinstance(med[key], (int, float)), key
    assert med["wall_ratio"] > 0 and 0 < med["start_to_step0_s"] < med["launch_wall_s"]
    names = {"clock", "uav", "ugv1", "ugv2", "ugv3", "supporter", "seeker1", "seeker2", "seeker3"}
    assert set(med["process_cpu_s"]) == names
    assert all(set(r["process_cpu_s"]) == names for r in doc["runs"])
    last = p.stdout.strip().splitlines()[-1]
    assert last.startswith("median of 3: run ") and "launch start to step 0" in last
