"""`flysend reproduce` end to end (small), and the committed reproduction against today's code.

The full command (`flysend reproduce --trials 50 --jobs 2 --out docs/reproduction`) takes tens of
minutes; here it runs with one trial team and two budgets, which goes through every stage: the
sweeps of all three maps, the beyond-profile sweeps, the figures, report.md, and resuming.
"""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
MAPS = ("terrain32", "terrain64", "maze30")
COMMITTED = ROOT / "docs" / "reproduction"


def _reproduce(out: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "services.commands.cli", "reproduce", "--trials", "1",
                           "--budget-cells", "9,27", "--jobs", "2", "--no-progress", "--out", str(out)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    p = _reproduce(out)
    assert p.returncode == 0, p.stderr[-3000:]
    return out, p


def test_every_map_figure_and_section(small):
    out, _ = small
    report = (out / "report.md").read_text()
    for heading in ("## Ratios against the paper", "## The paper's observations, tested on our data",
                    "## Beyond the paper: the paper profile against the beyond profile",
                    *(f"## {m}" for m in MAPS)):
        assert heading in report, heading
    assert "MILP₁/FI₁ data, paper's count" in report and "MILP₁/FI₁ data, as sent" in report
    for png in [out / "profiles.png", *(out / m / "tradeoff.png" for m in MAPS)]:
        with Image.open(png) as im:
            assert im.format == "PNG" and min(im.size) >= 300, png
    for m in MAPS:
        for f in ("summary.csv", "table.md", "team.csv", "beyond/summary.csv"):
            assert (out / m / f).stat().st_size > 0, (m, f)
    # the profile table: both profiles on every map at the table's budget
    rows = re.findall(r"^\| (terrain32|terrain64|maze30) \| 27 \| .*? \| (paper|beyond) \|", report, re.M)
    assert sorted(rows) == sorted((m, p) for m in MAPS for p in ("paper", "beyond")), rows


def test_a_second_run_reuses_every_run(small, tmp_path):
    out, _ = small
    p = _reproduce(out)
    assert p.returncode == 0, p.stderr[-3000:]
    head = (out / "report.md").read_text().splitlines()[2]
    n = re.search(r"(\d+) of (\d+) runs were reused", head)
    assert n and n.group(1) == n.group(2), head


def test_the_committed_report_is_the_50_trial_reproduction():
    report = (COMMITTED / "report.md").read_text()
    assert report.splitlines()[2].startswith("50 random trial teams per map, MILP budgets B = 3, 6, 9, 12, 15, 18, "
                                             "21, 24, 27, 30, 40, 50, 60 cells per period")
    for m in MAPS:
        assert re.search(rf"^## {m}\n\n\d+ runs \(0 unreached, 0 failed\)", report, re.M), m


def test_the_committed_config_team_rows_are_what_the_code_computes():
    """The committed report's terrain32 config-team rows (the paper's Figure 8 team, B = 27) equal a
    fresh in-process run of today's code: the reproduction is not stale."""
    from services.runtime.config import load_config
    from services.runtime.runs import run_one

    report = (COMMITTED / "report.md").read_text()
    section = report.split("## terrain32", 1)[1].split("## terrain64", 1)[0]
    team1 = section.split("index 1\n", 1)[1].split("###", 1)[0]
    want = {}
    for label, fw in (("UI", "ui"), ("FI₁", "fi1"), ("MILP₁", "milp1")):
        cells = [c.strip() for c in re.search(rf"^\| {label} \|(.*)$", team1, re.M).group(1).split("|")]
        want[fw] = (float(cells[3]), int(cells[4]))
    sc = load_config(str(ROOT / "configs" / "terrain32.yaml"))
    for fw, (cost, cells) in want.items():
        got = run_one(sc, fw, 27, sc.team, None, None).to_json()
        assert (got["total_cost"], got["cells_sent"]) == (cost, cells), fw
