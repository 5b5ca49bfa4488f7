"""services.experiments.report: statistics, the trade-off points, Tables 1-2, and the paper's observations decided from data."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from services.experiments import report

BUDGETS = [3, 9, 27]


def row(fw, budget, cost, data, trial=0, status="ok", seekers=None, map_name="m"):
    seekers = seekers if seekers is not None else [cost / 2, cost / 2]
    return {"map": map_name, "framework": fw, "budget_cells": budget, "trial": trial, "seed": 0, "status": status,
            "error": "RuntimeError: boom" if status == "failed" else None,
            "total_cost": None if status == "failed" else cost, "cells_sent": None if status == "failed" else data,
            "bits_sent": None if status == "failed" else data * 17, "cells_sent_paper": None, "wire_bytes": 0, "all_reached": status == "ok",
            "steps": 10, "wall_s": 0.1, "seeker_costs": [] if status == "failed" else seekers,
            "seeker_reached": [] if status == "failed" else [status == "ok"] * len(seekers), "key": "k"}


def sweep_rows(*, ui=1000.0, fi=(500.0, 450.0), fi_data=(10000, 11000), milp_cost=None, milp_data=None, trials=2,
               map_name="m"):
    """Rows of a synthetic sweep; milp_cost/milp_data map index -> {B: value}. Every trial gets the same value."""
    milp_cost = milp_cost or {0: {3: 900.0, 9: 700.0, 27: 550.0}, 1: {3: 850.0, 9: 650.0, 27: 480.0}}
    milp_data = milp_data or {0: {3: 300, 9: 800, 27: 1500}, 1: {3: 320, 9: 850, 27: 1600}}
    rows = []
    for t in range(trials):
        rows.append(row("ui", None, ui, 0, t, map_name=map_name))
        for i in (0, 1):
            rows.append(row(f"fi{i}", None, fi[i], fi_data[i], t, map_name=map_name))
            for b in milp_cost[i]:
                rows.append(row(f"milp{i}", b, milp_cost[i][b], milp_data[i][b], t, map_name=map_name))
    return rows


def by_name(obs):
    return {o.name: o for o in obs}


# --- statistics ----------------------------------------------------------------


@given(st.lists(st.floats(0, 1e5), min_size=1, max_size=12), st.integers(0, 3), st.integers(0, 3))
@settings(max_examples=60, deadline=None)
def test_group_stats_mean_sd_match_numpy_and_count_failed_and_unreached(costs, n_failed, n_unreached):
    n_unreached = min(n_unreached, len(costs))
    rows = [row("fi1", None, c, int(c), t, status="unreached" if t < n_unreached else "ok")
            for t, c in enumerate(costs)]
    rows += [row("fi1", None, 0, 0, 100 + k, status="failed") for k in range(n_failed)]
    s = report.group_stats(rows)[("fi1", None)]
    assert (s.runs, s.failed, s.unreached, s.n) == (len(costs) + n_failed, n_failed, n_unreached, len(costs))
    assert s.cost[0] == pytest.approx(np.mean(costs), rel=1e-9, abs=1e-6)
    assert s.cost[1] == pytest.approx(np.std(costs, ddof=1) if len(costs) > 1 else 0.0, rel=1e-6, abs=1e-6)
    assert s.seekers[0][0] == pytest.approx(np.mean(costs) / 2, rel=1e-9, abs=1e-6)


def test_summary_csv_round_trip(tmp_path):
    rows = sweep_rows() + [row("milp1", 9, 0, 0, 5, status="failed"), row("fi0", None, 77.5, 3, 6, status="unreached")]
    path = report.write_summary_csv(rows, tmp_path / "summary.csv")
    back = report.read_summary_csv(path)
    assert len(back) == len(rows)
    for a, b in zip(rows, back):
        for k in report.BASE_FIELDS + ["seeker_costs", "seeker_reached", "key"]:
            assert b[k] == a[k], k
    header = path.read_text().splitlines()[0].split(",")
    assert header[:len(report.BASE_FIELDS)] == report.BASE_FIELDS
    assert {"seeker1_cost", "seeker2_cost", "seeker2_reached"} <= set(header)


# --- the trade-off figure ------------------------------------------------------


def test_tradeoff_points_hand_checked():
    # UI 200; FI0 cost 100 with 1000 cells; MILP0 B=3: cost 150 and 100 cells -> (0.75, 0.1)
    rows = [row("ui", None, 200, 0), row("fi0", None, 100, 1000), row("milp0", 3, 150, 100),
            row("milp0", 6, 120, 300, trial=0), row("milp0", 6, 140, 500, trial=1)]
    pts = report.tradeoff_points(report.group_stats(rows), 0)
    assert pts["ui"] == (1.0, 0.0)
    assert pts["fi"] == (0.5, 1.0)
    assert pts["milp"] == [(3, 0.75, 0.1), (6, pytest.approx(0.65), pytest.approx(0.4))]
    assert pts["x_normalised"] and pts["y_normalised"]
    none = report.tradeoff_points(report.group_stats([row("milp1", 3, 150, 100)]), 1)
    assert none["milp"] == [(3, 150, 100)] and not none["x_normalised"] and none["fi"] is None


def test_draw_tradeoff_writes_a_png(tmp_path):
    p = report.draw_tradeoff(sweep_rows(), tmp_path / "t.png", title="x")
    with Image.open(p) as im:
        im.verify()
    with Image.open(p) as im:
        assert im.format == "PNG" and im.size[0] > im.size[1] > 200  # two panels side by side
    empty = report.draw_tradeoff([row("ui", None, 1, 0)], tmp_path / "e.png")
    with Image.open(empty) as im:
        im.verify()


# --- Tables 1-2 -----------------------------------------------------------------


def test_table_markdown_hand_checked():
    rows = [row("ui", None, 100, 0, 0, seekers=[40, 60]), row("ui", None, 200, 0, 1, seekers=[80, 120]),
            row("fi1", None, 50, 1000, 0), row("fi1", None, 50, 3000, 1),
            row("milp1", 27, 60, 100, 0), row("milp1", 27, 0, 0, 1, status="failed"),
            row("milp1", 9, 90, 10, 0)]
    team = [row("ui", None, 300, 0, None, seekers=[100, 200]),
            row("milp1", 27, 70, 120, None, status="unreached", seekers=[30, 40])]
    md = report.table_markdown(rows, team, 27, map_name="terrain32")
    lines = md.splitlines()
    ui = next(ln for ln in lines if ln.startswith("| UI |"))
    assert ui == "| UI | 60.0 ± 28.3 | 90.0 ± 42.4 | 150.0 ± 70.7 | 0 ± 0 | 2 | 0 | 0 |"
    assert "| FI₁ | 25.0 ± 0.0 | 25.0 ± 0.0 | 50.0 ± 0.0 | 2000 ± 1414 | 2 | 0 | 0 |" in lines
    assert "| MILP₁ | 30.0 ± 0.0 | 30.0 ± 0.0 | 60.0 ± 0.0 | 100 ± 0 | 2 | 0 | 1 |" in lines  # B=9 not in it
    assert "| MILP₁ | 30.0* | 40.0* | 70.0 | 120 | 1 | 1 | 0 |" in lines
    assert "Figure 8 team" in md and "2 random trial teams" in md
    assert "failed 1" in md and "- failed: milp1 B=27 trial 1: RuntimeError: boom" in md
    assert "Table 2 shape" in md  # UI is in both tables even without index-0 runs
    assert "FI₀" not in md


# --- ratios ---------------------------------------------------------------------


def test_paper_ratios_are_the_papers():
    p = report.paper_ratios()
    assert round(p["UI/FI₁ cost"], 2) == 3.35
    assert round(p["MILP₁/FI₁ cost"], 2) == 0.99 and round(p["MILP₀/FI₀ cost"], 2) == 1.06
    assert round(p["MILP₁/FI₁ data, paper's count"] * 100, 1) == 10.4
    assert round(p["MILP₀/FI₀ data, paper's count"] * 100, 1) == 10.1
    assert p["MILP₁/FI₁ data, as sent"] is None  # the paper reports only its own count


def test_ratio_set_from_stats():
    r = report.ratio_set(report.group_stats(sweep_rows()), 27)
    assert r["UI/FI₁ cost"] == pytest.approx(1000 / 450)
    assert r["MILP₁/FI₁ data, as sent"] == pytest.approx(1600 / 11000)
    assert r["MILP₁/FI₁ data, paper's count"] == pytest.approx(1600 / 11000)  # rows without the paper's count
    assert r["MILP₀/FI₀ cost"] == pytest.approx(550 / 500)
    assert report.ratio_set(report.group_stats(sweep_rows()), 60)["MILP₀/FI₀ cost"] is None


def test_ratio_set_under_both_accountings():
    rows = [row("fi1", None, 100, 7000), row("milp1", 27, 100, 1000)]
    rows[0]["cells_sent_paper"] = 10000
    rows[1]["cells_sent_paper"] = 1000
    r = report.ratio_set(report.group_stats(rows), 27)
    assert r["MILP₁/FI₁ data, as sent"] == pytest.approx(1000 / 7000)
    assert r["MILP₁/FI₁ data, paper's count"] == pytest.approx(1000 / 10000)


# --- observations ----------------------------------------------------------------


def test_observations_all_shown():
    maze = sweep_rows(map_name="maze30", milp_cost={0: {3: 900.0, 9: 420.0, 27: 480.0}, 1: {3: 800.0, 9: 400.0, 27: 440.0}})
    obs = by_name(report.observations({"terrain32": sweep_rows(map_name="terrain32"), "maze30": maze}))
    assert [o.holds for o in obs.values()] == [True] * 5, [o.sentence for o in obs.values()]
    assert "12 of 12" in obs["less data than FI"].sentence
    assert "15.0%" in obs["less data than FI"].sentence  # 1500 / 10000 (MILP0 B=27 over FI0), the largest
    assert "maze30: B=9" in obs["more information is not always better"].sentence
    assert "4 of 4 curves pass" in obs["smooth trade-off as B grows"].sentence


def test_observation_less_data_than_fi_false():
    rows = sweep_rows(milp_data={0: {3: 300, 9: 800, 27: 10000}, 1: {3: 320, 9: 850, 27: 1600}})
    o = by_name(report.observations({"t": rows}))["less data than FI"]
    assert o.holds is False and "t MILP₀ B=27" in o.sentence and "5 of 6" in o.sentence


def test_observation_lower_cost_than_ui_false():
    rows = sweep_rows(milp_cost={0: {3: 1000.0, 9: 700.0, 27: 550.0}, 1: {3: 850.0, 9: 650.0, 27: 480.0}})
    o = by_name(report.observations({"t": rows}))["lower cost than UI"]
    assert o.holds is False and "t MILP₀ B=3" in o.sentence


def test_observation_utility_false_when_index1_costs_more():
    rows = sweep_rows(fi=(450.0, 500.0))
    o = by_name(report.observations({"t": rows}))["utility-based exploration lowers cost"]
    assert o.holds is False and "FI₁/FI₀ 1.11" in o.sentence
    rows = sweep_rows(milp_cost={0: {3: 900.0, 9: 700.0, 27: 550.0}, 1: {3: 950.0, 9: 750.0, 27: 480.0}})
    o = by_name(report.observations({"t": rows}))["utility-based exploration lowers cost"]
    assert o.holds is False and "MILP₁ lower at 1" in o.sentence


def test_observation_smooth_tradeoff_false_cases():
    drop = sweep_rows(milp_data={0: {3: 300, 9: 800, 27: 600}, 1: {3: 320, 9: 850, 27: 1600}})
    o = by_name(report.observations({"t": drop}))["smooth trade-off as B grows"]
    assert o.holds is False and "drops at B=27" in o.sentence
    small = sweep_rows(milp_data={0: {3: 300, 9: 800, 27: 750}, 1: {3: 320, 9: 850, 27: 1600}})  # 50 < 1% of 10000
    assert by_name(report.observations({"t": small}))["smooth trade-off as B grows"].holds is True
    rising = sweep_rows(milp_cost={0: {3: 500.0, 9: 700.0, 27: 900.0}, 1: {3: 850.0, 9: 650.0, 27: 480.0}})
    o = by_name(report.observations({"t": rising}))["smooth trade-off as B grows"]
    assert o.holds is False and "ρ=+1.00" in o.sentence


def test_observation_more_information_false_and_maze_scope():
    mono = sweep_rows(map_name="maze30")  # MILP0 cost falls with B and never beats FI0 (500)
    o = by_name(report.observations({"maze30": mono}))["more information is not always better"]
    assert o.holds is False and "maze30: none" in o.sentence
    # only the maze decides when there is one; a terrain dip does not count for it
    dip = sweep_rows(map_name="t", milp_cost={0: {3: 900.0, 9: 420.0, 27: 480.0}, 1: {3: 850.0, 9: 650.0, 27: 480.0}})
    o = by_name(report.observations({"maze30": mono, "t": dip}))["more information is not always better"]
    assert o.holds is False and "on the maze" in o.sentence and "t: B=9" in o.sentence


def test_observations_not_testable_without_the_frameworks():
    obs = report.observations({"t": [row("ui", None, 100, 0)]})
    assert [o.holds for o in obs] == [None] * 5
    assert all("not testable" in o.sentence.lower() for o in obs)


def test_report_markdown_compares_ratios_not_absolute_costs(tmp_path):
    rows = sweep_rows(map_name="terrain32")
    team = [dict(r, trial=None) for r in rows if r["trial"] == 0 and r["budget_cells"] in (None, 27)]
    table = report.write_text(tmp_path / "terrain32" / "table.md", report.table_markdown(rows, team, 27,
                                                                                          map_name="terrain32"))
    png = report.draw_tradeoff(rows, tmp_path / "terrain32" / "tradeoff.png")
    mr = report.MapResult("terrain32", rows, team, 27, tmp_path / "terrain32",
                          {"table.md": table, "tradeoff.png": png}, 12.0)
    md = report.report_markdown([mr], tmp_path, trials=2, budgets=BUDGETS, elapsed_s=60.0, code="abc")
    assert "compare the ratios" in md and "differ" in md
    assert "| UI/FI₁ cost | 3.35 | 2.22 | 2.22 |" in md
    assert "| MILP₁/FI₁ data, paper's count | 10.4% | 14.5% | 14.5% |" in md
    assert "| MILP₁/FI₁ data, as sent | – | 14.5% | 14.5% |" in md
    assert "the accounting the paper used" in md
    assert "![terrain32 trade-off](terrain32/tradeoff.png)" in md
    assert md.count("- **") == 5 and "Table 1 shape" in md
    assert not math.isnan(report.group_stats(rows)[("ui", None)].cost[0])


def test_profile_section_compares_milp1_under_both_profiles_against_fi1(tmp_path):
    paper = sweep_rows(map_name="terrain32")
    for r in paper:
        r["cells_sent_paper"] = r["cells_sent"] * 2 if r["framework"].startswith("fi") else r["cells_sent"]
    beyond = [dict(r, cells_sent=r["cells_sent"] // 4, bits_sent=r["bits_sent"] // 4,
                   cells_sent_paper=r["cells_sent"] // 4, total_cost=r["total_cost"] * 0.9)
              for r in paper if r["framework"] == "milp1"]
    pts = report.profile_points(paper, beyond)
    # FI₁: cost 450, 11000 cells sent, 22000 under the paper's count; MILP₁ B=27: 480 and 1600 cells
    assert pts["paper"][-1] == (27, pytest.approx(480 / 450), pytest.approx(1600 / 11000), pytest.approx(1600 / 22000))
    assert pts["beyond"][-1] == (27, pytest.approx(432 / 450), pytest.approx(400 / 11000), pytest.approx(400 / 22000))
    mr = report.MapResult("terrain32", paper, [], 27, tmp_path / "terrain32")
    br = report.MapResult("terrain32", beyond, [], 27, tmp_path / "terrain32" / "beyond")
    md = report.report_markdown([mr], tmp_path, trials=2, budgets=BUDGETS, beyond=[br])
    assert "## Beyond the paper: the paper profile against the beyond profile" in md
    assert "![profiles](profiles.png)" in md and (tmp_path / "profiles.png").is_file()
    # every trial team has the same costs, so the paired standard error is 0
    assert "| terrain32 | 27 | 450.0 | 187,000 / 374,000 | beyond | 0.960 ± 0.000 | 3.6% | 1.8% | met |" in md
    assert ("| terrain32 | 27 | 450.0 | 187,000 / 374,000 | paper | 1.067 ± 0.000 | 14.5% | 7.3% | "
            "cost missed, bits missed |") in md
    assert "MILP₁ beyond costs 0.960× FI₁ with 1.8% of the paper's FI₁ bits" in md
    assert "The goal is met. Reading: the goal is met at B = 27;" in md
    assert "the cost side is resolved" in md


def test_paired_ratio_se_pairs_by_trial_team():
    fi = [row("fi1", None, c, 100, t) for t, c in enumerate((100.0, 200.0, 300.0))]
    same = [row("milp1", 27, c * 1.1, 10, t) for t, c in enumerate((100.0, 200.0, 300.0))]
    assert report.paired_ratio_se(fi, same, 27) == pytest.approx(0.0, abs=1e-12)  # a constant ratio: no spread
    noisy = [row("milp1", 27, c, 10, t) for t, c in enumerate((110.0, 180.0, 330.0))]
    # R = 620 / 600; d = m - R f; se = sd(d) / sqrt(3) / 200
    r = 620 / 600
    d = [110 - r * 100, 180 - r * 200, 330 - r * 300]
    m = sum(d) / 3
    sd = math.sqrt(sum((x - m) ** 2 for x in d) / 2)
    assert report.paired_ratio_se(fi, noisy, 27) == pytest.approx(sd / math.sqrt(3) / 200)
    assert report.paired_ratio_se(fi, noisy, 9) is None  # no MILP run at that budget
    assert report.paired_ratio_se(fi[:1], noisy, 27) is None  # one pair: no spread to measure


def test_goal_reading_says_whether_the_budget_binds_and_what_a_lower_budget_costs():
    # (B, cost / FI₁, bits / FI₁ as sent, bits / FI₁ paper's count)
    pts = {"beyond": [(9, 1.10, 0.06, 0.045), (27, 1.01, 0.08, 0.058), (60, 1.00, 0.08, 0.059)]}
    text = report.goal_reading(pts, 27, 0.03)
    assert "the goal is met at no swept budget" in text
    assert "B no longer binds at B = 27" in text and "98% of those at B = 60" in text
    assert "B = 9 (4.5%), costs 1.100× FI₁: withholding informative cells raises the cost" in text
    cheap = {"beyond": [(9, 1.00, 0.06, 0.045), (27, 0.99, 0.08, 0.058), (60, 1.00, 0.08, 0.059)]}
    assert "costs 1.000× FI₁, within the cost goal too" in report.goal_reading(cheap, 27, 0.03)
    assert "needs 14% fewer bits" in text
    assert "the cost side is not resolved: 1.010 ± 0.030" in text
    binds = {"beyond": [(27, 1.05, 0.02, 0.02), (60, 1.00, 0.04, 0.04)]}
    text = report.goal_reading(binds, 27, 0.001)
    assert "B still binds at B = 27: its bits are 50% of those at B = 60" in text
    assert "the smallest budget within 1.02× FI₁'s cost is B = 60 (1.000×, 4.0% of the bits)" in text
    assert "the goal is met at B = 60" in text and "the cost side is resolved" in text
    assert report.goal_reading(binds, 12, None) == ""
