"""`flysend run` / `flysend demo` end to end: the paper's qualitative result, unseen maps, bad input."""
from __future__ import annotations

import json

import numpy as np
import pytest

from services.commands.cli import main
from sim_vehicles.mapio import GridMap, save_map

PAPER = "configs/terrain32.yaml"


def run(capsys, *argv):
    rc = main(list(argv))
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.fixture(scope="module")
def paper_results(tmp_path_factory):
    """Every framework on terrain32 with the paper's Figure 8 team, MILP at 27 cells."""
    out = tmp_path_factory.mktemp("paper")
    results = {}
    for fw in ("ui", "fi0", "fi1", "milp0", "milp1"):
        assert main(["run", "--config", PAPER, "--framework", fw, "--budget-cells", "27", "--out", str(out / fw)]) == 0
        results[fw] = json.loads((out / fw / "result.json").read_text())
        assert (out / fw / "frames.png").stat().st_size > 0
        assert (out / fw / "wire.mcap").stat().st_size > 0
    return results


def test_result_json_schema(paper_results):
    r = paper_results["milp1"]
    for key in ("framework", "budget_cells", "budget_bits", "b0_bits", "map", "trial", "seekers", "total_cost",
                "cells_sent", "bits_sent", "wire_bytes", "steps", "wall_s"):
        assert key in r
    assert r["b0_bits"] == 17 and r["budget_bits"] == 27 * 17
    assert r["bits_sent"] == r["cells_sent"] * 17
    assert [s["start"] for s in r["seekers"]] == [[17, 28], [9, 4], [27, 1]]  # the paper's 1-indexed cells
    assert [s["goal"] for s in r["seekers"]] == [[20, 13], [27, 31], [11, 27]]
    for s in r["seekers"]:
        assert set(s) >= {"id", "start", "goal", "reached", "cost", "steps", "cells_received"}
    assert r["total_cost"] == pytest.approx(sum(s["cost"] for s in r["seekers"]))
    assert r["wire_bytes"] > r["bits_sent"] / 8  # real frames carry headers and CRCs too



def test_eq11_keeps_its_path_on_the_papers_team(paper_results):
    """`flysend run --config configs/terrain32.yaml --framework milp1 --budget-cells 27`: every case of eq. (11) ran."""
    for fw in ("fi1", "milp1"):
        cases = paper_results[fw]["exploration"]
        assert cases["keep"] > 0 and cases["new"] > 0 and sum(cases.values()) == paper_results[fw]["steps"]
    for fw in ("ui", "fi0", "milp0"):
        assert "exploration" not in paper_results[fw]


def test_fi_data_under_the_papers_count(paper_results):
    for fw in ("fi0", "fi1"):
        r = paper_results[fw]
        assert r["cells_sent_paper"] == 7 * 7 * 3 * (r["steps"] + 1) > r["cells_sent"]
    assert paper_results["milp1"]["cells_sent_paper"] == paper_results["milp1"]["cells_sent"]


def test_table1_qualitative_result(paper_results):
    """Table 1's shape: everyone arrives; MILP₁ ≪ UI in cost, ≈ FI₁ in cost, a small fraction of FI₁'s data."""
    ui, fi1, milp1 = paper_results["ui"], paper_results["fi1"], paper_results["milp1"]
    for r in paper_results.values():
        assert all(s["reached"] for s in r["seekers"]), r["framework"]
    assert ui["cells_sent"] == 0
    assert milp1["total_cost"] < 0.7 * ui["total_cost"]
    assert milp1["total_cost"] < 1.15 * fi1["total_cost"]
    assert milp1["cells_sent"] < 0.25 * fi1["cells_sent"]
    # the budget holds every period: 27 cells of 17 bits
    assert max(1, milp1["max_bits_per_period"]) <= 27 * 17


def test_run_prints_a_table1_row(capsys, tmp_path):
    rc, out, err = run(capsys, "run", "--config", "configs/maze30.yaml", "--framework", "milp0",
                       "--budget-cells", "9", "--out", str(tmp_path))
    assert rc == 0 and err == ""
    assert "Seeker 1 Cost" in out and "MILP₀" in out and "Supporter Data" in out


def test_an_unseen_map_runs_end_to_end(capsys, tmp_path):
    """A map the tests have never seen, in map_server format (trinary PGM), with a random team."""
    rng = np.random.default_rng(12345)
    occ = np.where(rng.random((20, 24)) < 0.12, 100, 0).astype(np.int16)
    occ[::5, :] = 0  # corridors keep it connected
    occ[:, ::6] = 0
    save_map(GridMap(occ, 0.5, (1.0, 2.0, 0.0), "unseen"), tmp_path / "unseen.yaml", mode="trinary")
    for fw in ("ui", "milp1"):
        rc, out, err = run(capsys, "run", "--config", "configs/terrain32.yaml", "--map", str(tmp_path / "unseen.yaml"),
                           "--trial", "3", "--framework", fw, "--budget-cells", "12", "--out", str(tmp_path / fw))
        assert rc == 0, err
        r = json.loads((tmp_path / fw / "result.json").read_text())
        assert r["trial"] == 3 and all(s["reached"] for s in r["seekers"])


def exit_code(argv) -> int:
    try:
        return main(argv)
    except SystemExit as exc:  # argparse usage errors
        return int(exc.code)


@pytest.mark.parametrize("argv,needle", [
    (["run", "--config", "nope.yaml", "--framework", "ui", "--out", "X"], "nope.yaml"),
    (["run", "--framework", "zz", "--out", "X"], "framework"),
    (["run", "--framework", "milp1", "--budget-cells", "-3", "--out", "X"], "budget-cells"),
    (["run", "--framework", "ui", "--map", "missing_map.yaml", "--out", "X"], "missing_map.yaml"),
    (["run", "--framework", "ui", "--trial", "x", "--out", "X"], "trial"),
])
def test_bad_input_is_one_line_and_exit_2(capsys, tmp_path, argv, needle):
    argv = [str(tmp_path / a) if a == "X" else a for a in argv]
    assert exit_code(argv) == 2
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1 and "Traceback" not in err


def test_team_on_an_obstacle_is_a_user_error(capsys, tmp_path):
    occ = np.zeros((8, 8), dtype=np.int16)
    occ[0, 0] = 100
    save_map(GridMap(occ), tmp_path / "m.yaml")
    cfg = tmp_path / "c.yaml"
    cfg.write_text("map: m.yaml\nparams: {n_h: 3}\nteam:\n  supporter: [2, 2]\n  seekers:\n"
                   "    - {start: [1, 1], goal: [8, 8]}\n")
    assert exit_code(["run", "--config", str(cfg), "--framework", "ui", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "seeker 1 start (1, 1) is on an obstacle" in err and err.count("\n") == 1


def test_signed_run_equals_unsigned_and_every_frame_is_signed(tmp_path, monkeypatch):
    from protocol.codec import frame_info
    from protocol.wirelog_read import read_log

    args = ["run", "--config", "configs/maze30.yaml", "--framework", "milp1", "--budget-cells", "6"]
    assert main(args + ["--out", str(tmp_path / "plain")]) == 0
    monkeypatch.setenv("FLYSEND_SIGNING_KEY", "ab" * 32)
    assert main(args + ["--out", str(tmp_path / "signed")]) == 0
    plain = json.loads((tmp_path / "plain" / "result.json").read_text())
    signed = json.loads((tmp_path / "signed" / "result.json").read_text())
    for r in (plain, signed):
        r.pop("wall_s"), r.pop("wire_bytes"), r.pop("wire_bytes_total")
    assert plain == signed
    frames = [r.data for r in read_log(tmp_path / "signed" / "wire.mcap").records if r.encoding == "mavlink2"]
    assert frames and all(frame_info(f).signed for f in frames)
    assert signed["rejections"] == {}
