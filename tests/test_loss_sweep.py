"""`flysend loss-sweep`: the cost-of-loss table and figure."""
from __future__ import annotations

import csv

import pytest

from protocol.errors import UserError
from services.commands.cli import main
from services.commands.cmd_loss import parse_rates


def test_loss_sweep_end_to_end(tmp_path):
    out = tmp_path / "loss"
    assert main(["loss-sweep", "--config", "configs/maze30.yaml", "--trials", "1", "--jobs", "1",
                 "--loss", "0,0.4", "--frameworks", "ui,milp1", "--budget-cells", "6", "--no-progress",
                 "--out", str(out)]) == 0
    rows = list(csv.DictReader((out / "loss.csv").open()))
    assert {(r["loss"], r["framework"]) for r in rows} == {("0.0", "ui"), ("0.0", "milp1"), ("0.4", "ui"),
                                                          ("0.4", "milp1")}
    lossy = next(r for r in rows if r["loss"] == "0.4" and r["framework"] == "milp1")
    clean = next(r for r in rows if r["loss"] == "0.0" and r["framework"] == "milp1")
    assert int(lossy["frames_lost"]) > 0 and int(clean["frames_lost"]) == 0
    assert int(lossy["cells_resent"]) > 0
    assert (out / "loss.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("text", ["", "x", "1.0", "-0.1"])
def test_bad_rates(text):
    with pytest.raises(UserError, match="--loss"):
        parse_rates(text)
