"""``flysend bench --quick``: the shape of bench.json and bench.md (not the speed), and the part timer."""
from __future__ import annotations

import argparse
import json
import time

import pytest

from services.commands import cmd_bench
from services.experiments import bench


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    p = argparse.ArgumentParser()
    cmd_bench.register(p.add_subparsers())
    args = p.parse_args(["bench", "--quick", "--out", str(out)])
    assert args.func(args) == 0
    return out, json.loads((out / "bench.json").read_text()), (out / "bench.md").read_text()


def _is_stats(d):
    return set(d) == {"n", "mean_ms", "median_ms", "p95_ms", "max_ms"} and d["n"] >= 1 and \
        0 <= d["median_ms"] <= d["max_ms"] and d["p95_ms"] <= d["max_ms"] and d["mean_ms"] <= d["max_ms"]


def test_quick_bench_json_shape(quick):
    _, doc, _ = quick
    m = doc["machine"]
    assert m["cores"] >= 1 and m["python"].startswith("3.") and m["numpy"] and m["compiled_astar"] is True and m["compiled_dstar"] is True
    assert doc["quick"] is True and doc["total_s"] > 0
    plan = doc["plan"]
    assert set(doc["frameworks"]) == set(plan["configs"]) == set(doc["step_parts"])
    for config, row in doc["frameworks"].items():
        assert set(row) == set(bench.FRAMEWORKS)
        for fw, w in row.items():
            assert w["trials"] == plan["trials"] and 0 < w["min_s"] <= w["mean_s"] <= w["max_s"]
            assert w["mean_steps"] > 0 and w["ms_per_step"] > 0
        parts = doc["step_parts"][config]
        assert "supporter_step" not in parts["ui"] or parts["ui"]["supporter_step"]["n"] == 0
        for fw in ("milp0", "milp1"):
            for part in bench.PARTS:
                assert _is_stats(parts[fw][part]), (fw, part)
        assert parts["fi1"]["allocation"]["mean_ms"] == 0  # FI allocates nothing
        assert _is_stats(parts["ui"]["seeker_planning_per_call"])
    grid = {(r["size"], r["seekers"]) for r in doc["scaling"]}
    assert grid == {(s, k) for s in plan["sizes"] for k in plan["teams"]}
    for r in doc["scaling"]:
        assert r["steps"] == plan["scale_steps"] and r["wall_ms_per_step"] > 0 and r["cpu_ms_per_step"] > 0
        assert _is_stats(r["supporter_step"]) and r["supporter_step"]["n"] == r["steps"]
        # the parts happen inside the supporter's step
        assert r["voi"]["mean_ms"] + r["allocation"]["mean_ms"] <= r["supporter_step"]["mean_ms"] + 1e-3
        sp = r["split_ms"]
        assert set(sp) == set(bench.SCALE_PARTS) | {"first_step_ms"}
        assert all(sp[k] >= 0 for k in bench.SCALE_PARTS) and sp["whole"] > 0 and sp["first_step_ms"] > 0
        # the split adds up to the whole step (bookkeeping is the rest)
        assert sp["planning"] + sp["voi"] + sp["allocation"] + sp["bookkeeping"] == pytest.approx(sp["whole"], abs=0.01)
    st = doc["startup"]
    for kind in ("compiled", "no_bytecode"):
        assert st[kind]["wall_s"] > 0 and st[kind]["cpu_s"] > 0 and len(st[kind]["wall_s_all"]) == st["repeats"]
    assert {t["target"].split(":")[0] for t in doc["targets"]} >= {"256x256, 20 seekers, MILP1", "flysend run, paper's team, whole process incl. frames.png"}
    assert all(t["met"] is None for t in doc["targets"])  # --quick judges nothing
    s = doc["sweep"]
    assert s["runs"] >= s["runs_per_trial"] * s["trials"] and s["runs_per_s"] > 0 and s["trials_per_s"] > 0
    m = s["milp1_terrain32"]
    assert m["runs"] == len(plan["sweep_budgets"]) * plan["milp1_trials"] + 1 and m["runs_per_s"] > 0
    assert s["reproduction_runs"] == 50 * 3 * 29


def test_quick_bench_markdown(quick):
    out, doc, md = quick
    assert "| map | ui | fi0 | fi1 | milp0 | milp1 |" in md
    assert md.count("\n| terrain32 |") == 2  # the wall-time row and the per-step row
    assert sum(line.startswith("| 32 | ") or line.startswith("| 64 | ") for line in md.splitlines()) == 4
    assert f"{doc['machine']['cores']} cores" in md and "runs/s" in md
    assert "| side | seekers | planning | VoI | allocation | bookkeeping | whole step | first step |" in md
    assert "**Targets**" in md and md.count("| not measured |") == len(doc["targets"])


def test_instrumentation_restores_and_changes_nothing():
    import services.core.seeker
    import services.core.supporter
    from services.runtime.runs import run_one
    from services.runtime.config import load_config, trial_team

    before = (services.core.seeker.Seeker.plan, services.core.supporter.allocate_bandwidth, services.core.supporter.Supporter.step)
    sc = load_config(bench.ROOT / "configs" / "terrain32.yaml")
    team = trial_team(sc, 1)
    plain = run_one(sc, "milp1", 9, team, 1, None, wire_log=False).to_json()
    timer = bench.PartTimer()
    with bench.instrumented(timer):
        timed = run_one(sc, "milp1", 9, team, 1, None, wire_log=False).to_json()
    assert (services.core.seeker.Seeker.plan, services.core.supporter.allocate_bandwidth,
            services.core.supporter.Supporter.step) == before
    assert "plan" in services.core.seeker.Seeker.__dict__ and not hasattr(services.core.seeker.Seeker.plan, "__wrapped__")
    plain.pop("wall_s"), timed.pop("wall_s")
    assert plain == timed
    assert len(timer.per_step("supporter_step")) == timed["steps"]
    assert len(timer.walls) == timed["steps"] and all(w > 0 for w in timer.walls)


def test_part_timer_sums_per_step():
    t = bench.PartTimer()
    f = bench._timed(lambda: time.sleep(0), t, "voi")
    g = bench._timed(lambda: None, t, "supporter_step", step_boundary=True)
    g(), f(), f(), g(), f()
    t.end_step()
    assert len(t.steps) == 2 and len(t.calls["voi"]) == 3
    assert t.per_step("voi")[0] == pytest.approx(sum(t.calls["voi"][:2]))
    assert bench._stats([]) == {"n": 0, "mean_ms": None, "median_ms": None, "p95_ms": None, "max_ms": None}
    assert bench._stats([0.001, 0.003, 0.002])["median_ms"] == 2.0
