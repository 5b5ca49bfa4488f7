"""`flysend launch` (separate processes, Zenoh bus, SITL vehicles over MAVLink/UDP) equals `flysend run`.

The guard of the architecture: the same algorithm code and the same frames, so a
multi-process run gives the in-process run's numbers — costs, steps, cells,
trajectories — for every framework.
"""
from __future__ import annotations

import json

import pytest

from services.commands.cli import build_parser
from services.commands.scenario_args import resolve_scenario
from services.runtime.runs import run_one
from services.commands.cmd_launch import cmd_launch

CASES = [
    # the paper's Figure 8 team on terrain32
    ("configs/terrain32.yaml", "ui", None),
    ("configs/terrain32.yaml", "fi1", None),
    ("configs/terrain32.yaml", "milp1", None),
    # two random trials (the lawn-mower supporter on one, the maze on the other)
    ("configs/terrain32.yaml", "milp0", 4),
    ("configs/maze30.yaml", "milp1", 7),
    # every extension beyond the paper (--profile beyond): the positions in the path requests, the plan band
    ("configs/terrain32.yaml", "milp1", "beyond"),
]
COMPARED = ("seekers", "total_cost", "cells_sent", "bits_sent", "steps", "all_reached", "budget_cells",
            "budget_bits", "b0_bits", "trial", "wire_bytes", "max_bits_per_period", "exploration",
            "cells_sent_paper", "bits_sent_paper")


@pytest.mark.parametrize("config,framework,trial", CASES)
def test_launch_equals_run(tmp_path, capsys, monkeypatch, config, framework, trial):
    argv = ["launch", "--config", config, "--framework", framework, "--budget-cells", "27",
            "--out", str(tmp_path / "launch"), "--watchdog-s", "240"]
    if trial == "beyond":
        argv += ["--profile", "beyond"]
        trial = None
    elif trial is not None:
        argv += ["--trial", str(trial)]
    args = build_parser().parse_args(argv)
    monkeypatch.delenv("FLYSEND_SIGNING_KEY", raising=False)
    import services.processes.supervisor as supervisor

    real, seen = supervisor.Supervisor.__init__, {}

    def spy(self, specs, out_dir, **kw):  # the per-run key the launcher made (docs/security.md)
        seen["key"] = kw["environ"]["FLYSEND_SIGNING_KEY"]
        real(self, specs, out_dir, **kw)

    monkeypatch.setattr(supervisor.Supervisor, "__init__", spy)
    rc = cmd_launch(args)
    out = capsys.readouterr().out
    assert rc == 0, out[-3000:]
    sc, team, budget = resolve_scenario(args)
    # The launch signed every frame with a fresh key of its own (the default, docs/security.md);
    # the in-process run signs when given a key: then its wire bytes are the launch's, byte for byte.
    monkeypatch.setenv("FLYSEND_SIGNING_KEY", "cd" * 32)
    ref = run_one(sc, framework, budget, team, trial, tmp_path / "run")
    got = json.loads((tmp_path / "launch" / "result.json").read_text())
    want = json.loads((tmp_path / "run" / "result.json").read_text())
    for key in COMPARED:
        assert got.get(key) == want.get(key), key
    # the lockstep's wall time (tick 0 to the last report) and the wait for every agent's READY
    assert isinstance(got["wall_s"], float) and got["wall_s"] > 0
    assert isinstance(got["ready_s"], float) and got["ready_s"] >= 0
    assert got["rejections"] == want["rejections"] == {}
    # trajectories too, cell for cell (arrays.npz)
    from services.runtime.results import load_run

    lr = load_run(tmp_path / "launch")
    assert [s.trajectory for s in lr.seekers] == [s.trajectory for s in ref.seekers]
    assert lr.supporter_trajectory == ref.supporter_trajectory or framework == "ui"
    # the wire log holds the vehicle links' traffic too (both directions of every vehicle)
    from protocol.wirelog_read import read_log

    records = read_log(tmp_path / "launch" / "wire.mcap").records
    # Every frame of the run, bus and vehicle links, was signed with the launcher's key, which no
    # file of the run contains.
    from protocol.codec import frame_info

    assert all(frame_info(r.data).signed for r in records if r.encoding == "mavlink2")
    key = seen["key"]
    for p in (tmp_path / "launch").rglob("*"):
        if p.is_file():
            data = p.read_bytes()
            assert key.encode() not in data and bytes.fromhex(key) not in data, p
    topics = {r.topic for r in records if r.encoding == "mavlink2"}
    n_vehicles = len(team.seekers) + (framework != "ui")
    assert len({t for t in topics if "/vehicle/" in t}) == 2 * n_vehicles
