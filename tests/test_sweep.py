"""flysend sweep: the run list, parallel execution, the resumable store, failures counted, the CLI checks."""
from __future__ import annotations

import csv
import json
import os
import shutil
import sys
from collections import Counter
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from protocol.errors import UserError
from services.commands import cmd_sweep
from services.experiments import sweep as experiments
from services.commands.cli import OneLineParser
from services.runtime.config import load_config
from services.experiments.sweep import RunSpec, parse_budgets, plan_runs, run_key, run_sweep

REPO = Path(__file__).resolve().parent.parent
MILP = {"milp0", "milp1"}


def cli(argv: list[str]) -> int:
    """The flysend CLI with only the sweep commands (services.commands.cli wires them in COMMAND_MODULES)."""
    parser = OneLineParser(prog="flysend")
    sub = parser.add_subparsers(dest="command", parser_class=OneLineParser)
    sub.required = True
    cmd_sweep.register(sub)
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except UserError as exc:
        print(f"flysend: error: {exc}", file=sys.stderr)
        return 2


@pytest.fixture
def maze_cfg(tmp_path) -> Path:
    """configs/maze30.yaml and its map, copied so a test may edit them."""
    shutil.copytree(REPO / "configs" / "maps", tmp_path / "cfg" / "maps")
    shutil.copy(REPO / "configs" / "maze30.yaml", tmp_path / "cfg" / "maze30.yaml")
    return tmp_path / "cfg" / "maze30.yaml"


def read_csv(path: Path) -> list[dict]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


# --- runners for the tests (module level: the spawned workers import them by name) ----------------


def fake_result(spec: RunSpec, reached: bool = True) -> dict:
    cost = 100.0 + (spec.budget or 0) + (spec.trial or 0)
    return {"total_cost": cost, "cells_sent": spec.budget or 0, "bits_sent": 17 * (spec.budget or 0),
            "wire_bytes": 0, "all_reached": reached, "steps": 5, "wall_s": 0.0,
            "seekers": [{"cost": cost / 2, "reached": reached}, {"cost": cost / 2, "reached": True}],
            "blas": os.environ.get("OPENBLAS_NUM_THREADS"), "pid": os.getpid()}


def flaky_runner(sc, spec: RunSpec) -> dict:
    if spec.framework == "milp0" and spec.budget == 9 and spec.trial == 1:
        raise RuntimeError("injected\nfailure")
    return fake_result(spec, reached=not (spec.framework == "ui" and spec.trial == 0))


class Recorder:
    def __init__(self, interrupt_at: int | None = None):
        self.calls: list[RunSpec] = []
        self.interrupt_at = interrupt_at

    def __call__(self, sc, spec: RunSpec) -> dict:
        if self.interrupt_at is not None and len(self.calls) == self.interrupt_at:
            raise KeyboardInterrupt
        self.calls.append(spec)
        return fake_result(spec)


def no_runs(sc, spec):  # pragma: no cover - must not be called
    raise AssertionError(f"{spec} should have come from the store")


# --- end to end -------------------------------------------------------------------------------------


def test_tiny_sweep_end_to_end_then_resume_and_rerun_on_change(maze_cfg, tmp_path, capsys):
    out = tmp_path / "out"
    rc = cli(["sweep", "--config", str(maze_cfg), "--trials", "2", "--budget-cells", "9,27", "--jobs", "2",
              "--out", str(out), "--no-progress"])
    stdout, stderr = capsys.readouterr()
    assert rc == 0, stderr
    rows = read_csv(out / "summary.csv")
    assert len(rows) == 2 * (3 + 2 * 2)  # trials x (UI, FI0, FI1 + MILP0, MILP1 x budgets)
    assert Counter(r["framework"] for r in rows) == {"ui": 2, "fi0": 2, "fi1": 2, "milp0": 4, "milp1": 4}
    assert {(r["framework"], r["budget_cells"]) for r in rows if r["framework"] in MILP} == {
        (f, b) for f in MILP for b in ("9", "27")}
    assert all(r["budget_cells"] == "" for r in rows if r["framework"] not in MILP)
    for r in rows:
        assert r["status"] == ("ok" if r["all_reached"] == "True" else "unreached") and r["error"] == ""
        assert int(r["bits_sent"]) == 17 * int(r["cells_sent"])  # b0 = 7 + 2 x 5 bits on 30x30
        assert float(r["total_cost"]) == pytest.approx(sum(float(r[f"seeker{k}_cost"]) for k in (1, 2, 3)))
        if r["framework"] in MILP:
            assert int(r["cells_sent"]) <= int(r["budget_cells"]) * int(r["steps"])  # B cells per period, T = 1
        if r["framework"] == "ui":
            assert r["cells_sent"] == "0" and r["wire_bytes"] == "0"
        else:
            assert int(r["wire_bytes"]) > 0
    # one team per trial, the same for every framework and budget; different trials differ
    recs = [json.loads(p.read_text()) for p in (out / "runs").glob("*.json")]
    teams = {}
    for rec in recs:
        team = [(s["start"], s["goal"]) for s in rec["result"]["seekers"]]
        teams.setdefault(rec["trial"], set()).add(json.dumps(team))
    assert sorted(teams, key=str) == [0, 1, None] and all(len(v) == 1 for v in teams.values())
    assert teams[0] != teams[1]
    assert len(read_csv(out / "team.csv")) == 5  # the config's own team: UI, FI0, FI1, MILP0 and MILP1 at B=27
    with Image.open(out / "tradeoff.png") as im:
        im.verify()
    table = (out / "table.md").read_text()
    assert "MILP at B = 27" in table and "2 random trial teams" in table
    assert table.count("| MILP₁ |") == 2 and table.count("| FI₀ |") == 2  # trial means + config team
    assert "All runs of this sweep: 19, unreached " in table and "failed 0" in table
    for name in ("summary.csv", "team.csv", "table.md", "tradeoff.png"):
        assert str(out / name) in stdout

    sc = load_config(maze_cfg)
    again = run_sweep(sc, out, frameworks=["ui", "fi0", "fi1", "milp0", "milp1"], budgets=[9, 27], trials=2,
                      jobs=1, runner=no_runs, progress=False)
    assert (again.ran, again.reused, again.failed) == (0, 19, 0)
    assert [r["result"] for r in again.records] == [r["result"] for r in again.records if r["status"] != "failed"]

    maze_cfg.write_text(maze_cfg.read_text() + "\n# changed\n")
    rec = Recorder()
    changed = run_sweep(load_config(maze_cfg), out, frameworks=["ui", "fi0", "fi1", "milp0", "milp1"],
                        budgets=[9, 27], trials=2, jobs=1, runner=rec, progress=False)
    assert changed.ran == len(rec.calls) == 19 and changed.reused == 0


def test_failed_and_unreached_runs_are_counted_not_dropped(maze_cfg, tmp_path, capsys):
    sc = load_config(maze_cfg)
    out = tmp_path / "out"
    before = os.environ.get("OPENBLAS_NUM_THREADS")
    res = run_sweep(sc, out, frameworks=["ui", "milp0"], budgets=[9, 27], trials=2, jobs=2,
                    runner=flaky_runner, progress=False)
    assert os.environ.get("OPENBLAS_NUM_THREADS") == before  # only the workers get 1
    err = capsys.readouterr().err
    assert res.planned == 2 * (1 + 2) + 2 and res.ran == res.planned
    assert (res.failed, res.unreached) == (1, 1)
    failed = [r for r in res.records if r["status"] == "failed"]
    assert len(failed) == 1 and failed[0]["error"].startswith("RuntimeError: injected failure [test_sweep.py:")
    assert "failed: maze30 milp0 B=9 trial 1: RuntimeError: injected failure" in err
    assert "unreached: maze30 ui trial 0" in err
    ok = [r for r in res.records if r["status"] == "ok"]
    assert {r["result"]["blas"] for r in ok} == {"1"}
    assert len({r["result"]["pid"] for r in ok + res.team_records}) >= 1 and os.getpid() not in {
        r["result"]["pid"] for r in ok}

    cmd_sweep.write_outputs(res, sc)
    rows = read_csv(out / "summary.csv")
    assert len(rows) == 6 and Counter(r["status"] for r in rows) == {"ok": 4, "failed": 1, "unreached": 1}
    bad = next(r for r in rows if r["status"] == "failed")
    assert (bad["framework"], bad["budget_cells"], bad["trial"], bad["total_cost"]) == ("milp0", "9", "1", "")
    table = (out / "table.md").read_text()
    assert "unreached 1, failed 1" in table and "- failed: milp0 B=9 trial 1: RuntimeError" in table
    # failed runs are not stored: a rerun retries exactly that one
    rec = Recorder()
    rerun = run_sweep(sc, out, frameworks=["ui", "milp0"], budgets=[9, 27], trials=2, jobs=1, runner=rec,
                      progress=False)
    assert rec.calls == [RunSpec("milp0", 9, 1, 0)] and rerun.failed == 0 and rerun.reused == res.planned - 1


def test_interrupt_keeps_finished_runs_and_a_rerun_resumes(maze_cfg, tmp_path, capsys):
    sc = load_config(maze_cfg)
    kw = dict(frameworks=["fi1", "milp1"], budgets=[3, 6, 9], trials=2, jobs=1, progress=False)
    res = run_sweep(sc, tmp_path, runner=Recorder(interrupt_at=3), **kw)
    assert res.interrupted and res.stored == 3 and len(res.records) == 3
    assert f"interrupted: kept 3 finished runs in {tmp_path / 'runs'} (3 new)" in capsys.readouterr().err
    assert experiments.RunStore(tmp_path).count() == 3
    rec = Recorder()
    again = run_sweep(sc, tmp_path, runner=rec, **kw)
    assert not again.interrupted and again.reused == 3 and len(rec.calls) == again.planned - 3 == 8 + 2 - 3


def test_a_torn_store_file_is_run_again(maze_cfg, tmp_path):
    sc = load_config(maze_cfg)
    kw = dict(frameworks=["ui"], budgets=[3], trials=2, jobs=1, progress=False)
    first = run_sweep(sc, tmp_path, runner=Recorder(), **kw)
    path = experiments.RunStore(tmp_path).path(first.records[0]["key"])
    path.write_text('{"trunc')
    rec = Recorder()
    again = run_sweep(sc, tmp_path, runner=rec, **kw)
    assert rec.calls == [RunSpec("ui", None, 0, 0)] and again.reused == 2


# --- keys ---------------------------------------------------------------------------------------------


def test_keys_change_with_config_map_code_and_spec(maze_cfg):
    sc = load_config(maze_cfg)
    fp = experiments.scenario_fingerprint(sc)
    spec = RunSpec("milp1", 27, 3, 0)
    base = run_key(fp, spec)
    assert run_key(dict(fp), RunSpec("milp1", 27, 3, 0)) == base
    for k in ("config", "map", "code"):
        assert run_key({**fp, k: "other"}, spec) != base
    for other in (RunSpec("milp0", 27, 3, 0), RunSpec("milp1", 24, 3, 0), RunSpec("milp1", 27, 4, 0),
                  RunSpec("milp1", 27, 3, 1), RunSpec("milp1", 27, None, 0)):
        assert run_key(fp, other) != base
    image = maze_cfg.parent / "maps" / "maze30.pgm"
    data = bytearray(image.read_bytes())
    data[-1] ^= 1
    image.write_bytes(bytes(data))
    assert experiments.map_digest(Path(sc.map_path)) != fp["map"]
    code = experiments.code_version()
    assert len(code) == 16 and code == experiments.code_version()


# --- the run list and the parsers --------------------------------------------------------------------


@given(st.lists(st.sampled_from(["ui", "fi0", "fi1", "milp0", "milp1"]), min_size=1, max_size=5, unique=True),
       st.lists(st.integers(0, 80), min_size=1, max_size=6, unique=True), st.integers(1, 6), st.integers(0, 9))
@settings(max_examples=80, deadline=None)
def test_plan_runs_counts_and_uniqueness(frameworks, budgets, trials, seed):
    runs = plan_runs(frameworks, budgets, trials, seed, config_team_budget=27)
    n_milp = sum(f in MILP for f in frameworks)
    assert len(runs) == trials * (len(frameworks) - n_milp + n_milp * len(budgets)) + len(frameworks)
    assert len(set(runs)) == len(runs)
    assert all((r.budget is not None) == (r.framework in MILP) and r.seed == seed for r in runs)
    assert [r.trial for r in runs if r.trial is not None] == sorted(r.trial for r in runs if r.trial is not None)


item = st.one_of(
    st.integers(0, 200).map(lambda v: (str(v), {v})),
    st.tuples(st.integers(0, 100), st.integers(0, 60), st.integers(1, 12)).map(
        lambda t: (f"{t[0]}:{t[0] + t[1]}:{t[2]}", set(range(t[0], t[0] + t[1] + 1, t[2])))),
    st.tuples(st.integers(0, 100), st.integers(0, 20)).map(
        lambda t: (f"{t[0]}:{t[0] + t[1]}", set(range(t[0], t[0] + t[1] + 1)))),
)


@given(st.lists(item, min_size=1, max_size=6))
def test_parse_budgets_matches_an_oracle(items):
    text = ",".join(t for t, _ in items)
    expect = set().union(*(s for _, s in items))
    assert parse_budgets(text) == sorted(expect)


def test_parse_budgets_hand_checked_and_errors():
    assert parse_budgets("3:12:3,40,50") == [3, 6, 9, 12, 40, 50]
    assert parse_budgets("3:60:3")[-1] == 60 and len(parse_budgets("3:60:3")) == 20
    assert parse_budgets(" 27 , 3 ,27") == [3, 27]
    assert parse_budgets("5:5:7") == [5]
    for bad, why in [("", "give budgets"), ("3,,4", "empty item"), ("x", "not an integer"), ("3:1", "stop < start"),
                     ("3:9:0", "step >= 1"), ("1:2:3:4", "not a range"), ("-3", ">= 0"), ("-3:4", ">= 0"),
                     ("2.5", "not an integer")]:
        with pytest.raises(UserError, match=why) as exc:
            parse_budgets(bad)
        assert "\n" not in str(exc.value) and str(exc.value).startswith("--budget-cells")


@pytest.mark.parametrize("argv, why", [
    (["--frameworks", "ui,foo"], "--frameworks: unknown framework 'foo'"),
    (["--budget-cells", "9:3"], "--budget-cells: range '9:3' has stop < start"),
    (["--config", "nope.yaml"], "nope.yaml: config file not found"),
])
def test_cli_user_errors_are_one_line(argv, why, tmp_path, capsys, maze_cfg):
    base = ["sweep", "--out", str(tmp_path / "o"), "--config", str(maze_cfg), "--no-progress"]
    assert cli(base + argv) == 2
    err = capsys.readouterr().err
    assert err.strip() == f"flysend: error: {why}" or why in err and err.count("\n") == 1
    assert not (tmp_path / "o" / "runs").exists()


@pytest.mark.parametrize("argv, why", [(["--trials", "0"], "--trials must be >= 1"),
                                       (["--jobs", "0"], "--jobs must be >= 1"),
                                       (["--jobs", "two"], "--jobs must be an integer"),
                                       (["--executor", "slurm"], "invalid choice")])
def test_cli_argument_errors_are_one_line(argv, why, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        cli(["sweep", "--out", str(tmp_path)] + argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert why in err and err.count("\n") == 1


def test_run_sweep_validates(maze_cfg, tmp_path):
    sc = load_config(maze_cfg)
    for kw, why in [({"trials": 0}, "--trials"), ({"jobs": 0}, "--jobs"), ({"scheduler": "tcp://x:1"}, "--scheduler"),
                    ({"executor": "slurm"}, "--executor")]:
        args = {"frameworks": ["ui"], "budgets": [3], "trials": 1, "progress": False, **kw}
        with pytest.raises(UserError, match=why):
            run_sweep(sc, tmp_path, **args)


def test_table_budget_choice():
    assert experiments.choose_table_budget([3, 27, 60], None) == 27
    assert experiments.choose_table_budget([3, 24, 30], None) == 24  # closest to 27, lower on a tie
    assert experiments.choose_table_budget([3, 9], 12) == 12
    assert plan_runs(["milp0"], [3], 1, 0, config_team_budget=12)[-1] == RunSpec("milp0", 12, None, 0)


# --- beyond one machine --------------------------------------------------------------------------------


def test_dask_local_cluster_sweep(maze_cfg, tmp_path):
    pytest.importorskip("distributed", reason="dask[distributed] not installed (the optional [cluster] extra)")
    sc = load_config(maze_cfg)
    res = run_sweep(sc, tmp_path, frameworks=["ui", "milp1"], budgets=[9], trials=1, jobs=2, executor="dask",
                    progress=False)
    assert (res.ran, res.failed) == (4, 0)
    assert {r["framework"] for r in res.records} == {"ui", "milp1"}
    assert res.records[1]["result"]["budget_cells"] == 9
    local = run_sweep(sc, tmp_path / "local", frameworks=["ui", "milp1"], budgets=[9], trials=1, jobs=1,
                      progress=False)
    strip = lambda r: {k: v for k, v in r["result"].items() if k != "wall_s"}  # noqa: E731
    assert [strip(r) for r in res.records] == [strip(r) for r in local.records]
