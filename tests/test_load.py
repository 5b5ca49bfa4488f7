"""A short version of the load benchmark: 128×128, 20 seekers over Zenoh, lockstep and 10 Hz."""
from __future__ import annotations

import json

import pytest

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


# -- issue 14, finding 8 (memory): a long-lived session mesh stays flat run after run ---------------
#
# docs/security.md ("Memory over many runs") shows these commands; they are run here verbatim.

import os  # noqa: E402
import shlex  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def soak_commands() -> list[str]:
    text = (ROOT / "docs" / "security.md").read_text().split("<!-- soak-commands -->", 1)[1]
    body = text.split("```sh\n", 1)[1].split("```", 1)[0]
    return [ln for ln in body.splitlines() if ln.strip()]


def _run(line: str, cwd: Path) -> str:
    argv = shlex.split(line)
    if argv[0] == "flysend":
        argv = [sys.executable, "-m", "services.commands.cli", *argv[1:]]
    elif argv[0] == "python":
        argv = [sys.executable, *argv[1:]]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, (line, proc.stdout[-2000:], proc.stderr[-2000:])
    return proc.stdout


@pytest.mark.timeout(900)
def test_the_documented_soak_commands(tmp_path):
    lines = soak_commands()
    assert [ln.split()[:2] for ln in lines] == [["flysend", "bench-load"], ["flysend", "bench-load"],
                                                ["python", "bench/bench_zenoh_keys.py"]]
    (tmp_path / "bench").symlink_to(ROOT / "bench")
    # 1. 21 long-lived Zenoh sessions serving run after run: RSS (garbage collected, free pages returned)
    #    stays flat after the warm-up. Measured: +0.6 MB over the last 23 runs (0.04 MB per run).
    _run(lines[0], tmp_path)
    flat = json.loads((tmp_path / "out" / "soak" / "load.json").read_text())
    assert flat["modes"]["lockstep"]["missed_steps"] == 0
    mem = flat["rss_mb"]
    assert mem["growth_after_warmup"] < 10 and mem["mb_per_run_after_warmup"] < 0.5, mem
    objects = [r["py_objects"] for r in flat["runs"][mem["warmup_runs"]:]]
    assert max(objects) - min(objects) < 1000, objects  # nothing piles up in Python either
    # 2. The same soak with a fresh token key per subscription (the code before the fix): the check above
    #    would have failed (measured: 3.0 MB per run, +24.6 MB over the last 9 runs).
    _run(lines[1], tmp_path)
    fresh = json.loads((tmp_path / "out" / "soak-fresh" / "load.json").read_text())["rss_mb"]
    assert fresh["mb_per_run_after_warmup"] > 1.0 and fresh["growth_after_warmup"] > 10, fresh
    # 3. The cause is Zenoh's: with no flysend code, sessions that declare and undeclare the same keys stay
    #    flat; fresh keys grow for as long as it runs (eclipse-zenoh 1.10.2: +0.2 MB against +35.7 MB in 19 cycles).
    out = json.loads(_run(lines[2], tmp_path).strip().splitlines()[-1])
    assert out["same"]["growth_mb"] < 10 and out["fresh"]["growth_mb"] > 20, out
