"""Faulty links and reliable delivery: loss, delay, duplication, reordering, outages."""
from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from protocol.bus import MemoryBus
from protocol.errors import ConfigError
from protocol.faults import FaultyBus, LinkModel, LinkPlan, link_plan_from_mapping, parse_outage
from services.runtime.runs import make_transport
from services.runtime.config import load_config, trial_team
from services.core.simulator import run_simulation

sys.path.insert(0, str(Path(__file__).parent))
from test_agents import run_services, same  # noqa: E402

KEY = "flysend/r/seeker/1/cells"


def deliveries(model: LinkModel, n: int, seed: int = 0, steps: int = 30):
    bus = MemoryBus()
    sub = bus.subscribe(KEY)
    radio = FaultyBus(bus, LinkPlan(model, seed=seed))
    got = []
    for step in range(steps):
        radio.set_step(step)
        got += [(step, f) for _, f in sub.drain()]
        if step < n:
            radio.publish(KEY, bytes([step]))
    radio.set_step(steps + model.delay + 2)
    got += [(steps, f) for _, f in sub.drain()]
    return got, radio


def test_perfect_link_delivers_everything_at_once():
    got, radio = deliveries(LinkModel(), 10)
    assert [f[0] for _, f in got] == list(range(10))
    assert radio.stats()["frames_lost"] == 0


def test_delay_outage_and_determinism():
    got, radio = deliveries(LinkModel(delay=2, outages=((3, 5),)), 10)
    frames = [f[0] for _, f in got]
    assert frames == [0, 1, 2, 6, 7, 8, 9]
    assert all(step == f[0] + 2 for step, f in got if step < 30)
    assert radio.frames_lost == 3
    again, _ = deliveries(LinkModel(delay=2, outages=((3, 5),)), 10)
    assert again == got


@settings(max_examples=60, deadline=None)
@given(loss=st.floats(0, 1), dup=st.floats(0, 1), reorder=st.floats(0, 1), seed=st.integers(0, 10))
def test_accounting_adds_up(loss, dup, reorder, seed):
    got, radio = deliveries(LinkModel(loss=loss, dup=dup, reorder=reorder), 20, seed)
    s = radio.stats()
    assert s["frames_sent"] == 20
    assert len(got) == 20 - s["frames_lost"] + s["frames_duplicated"]
    assert s["frames_held"] == 0


def test_link_plan_config_and_errors():
    plan = link_plan_from_mapping({"loss": 0.1, "outages": ["3:4"], "per_link": {"cells/2": {"delay": 1}}, "seed": 4})
    assert plan.model_for("flysend/r/seeker/2/cells").delay == 1
    assert plan.model_for("flysend/r/seeker/1/cells").loss == 0.1
    assert plan.model_for("flysend/r/clock/tick").perfect  # control traffic is never faulted
    for bad, field in [({"loss": 2}, "loss"), ({"delay": -1}, "delay"), ({"bogus": 1}, "bogus"),
                       ({"outages": ["5:1"]}, "outage"), ({"per_link": {"tick": {}}}, "tick")]:
        with pytest.raises(ConfigError, match=field):
            link_plan_from_mapping(bad)
    with pytest.raises(ConfigError, match="--outage"):
        parse_outage("x")


@pytest.fixture(scope="module")
def terrain():
    return load_config("configs/terrain32.yaml")


LOSSY = [LinkModel(loss=0.3), LinkModel(delay=2), LinkModel(dup=0.4, reorder=0.4), LinkModel(outages=((5, 25),)),
         LinkModel(loss=0.2, delay=1, dup=0.1, reorder=0.2)]


@pytest.mark.parametrize("model", LOSSY, ids=["loss", "delay", "dup-reorder", "outage", "all"])
def test_reliable_delivery_under_faults(terrain, model):
    sc = replace(terrain, links=LinkPlan(model, seed=3))
    res = run_simulation(sc, "milp1", 27, transport=make_transport(sc, "milp1", 27, sc.team))
    assert res.all_reached
    # the budget counts what was sent, lost or not, and is never exceeded
    # (checked by the gate: it refuses, so a run that finished stayed within it)
    link = res.extra["link"]
    assert link["cells_delivered"] <= res.cells_sent
    assert link["duplicates_ignored"] >= 0
    if model.loss:
        assert link["cells_resent"] > 0  # what was lost was sent again


def test_lossless_reliability_changes_nothing(terrain):
    ref = run_simulation(terrain, "milp1", 27)  # values handed over directly, T^s updated on send
    sc = replace(terrain, links=LinkPlan())
    got = run_simulation(sc, "milp1", 27, transport=make_transport(sc, "milp1", 27, sc.team))
    same(ref, got)
    assert got.extra["link"]["cells_resent"] == 0


@pytest.mark.parametrize("model", [LinkModel(loss=0.3), LinkModel(delay=1, dup=0.3, reorder=0.3, outages=((4, 9),))],
                         ids=["loss", "mixed"])
def test_services_equal_the_simulator_under_faults(model):
    maze = load_config("configs/maze30.yaml")
    team = trial_team(maze, 2)
    sc = replace(maze, links=LinkPlan(model, seed=7))
    from services.processes.agents import RunSpec

    ref = run_simulation(sc, "milp1", 9, team=team, transport=make_transport(sc, "milp1", 9, team))
    shared = MemoryBus()
    got = run_services(RunSpec(sc, "milp1", 9, team, 2, "faulty"), lambda: shared)
    same(ref, got)
    for k in ("frames_sent", "frames_lost", "frames_duplicated", "cells_resent", "cells_delivered"):
        assert got.extra["link"][k] == ref.extra["link"][k], k


def test_seeker_deems_a_silent_supporter_silent_and_resumes(terrain):
    sc = replace(terrain, links=LinkPlan(LinkModel(outages=((10, 20),))))
    res = run_simulation(sc, "milp1", 27, transport=make_transport(sc, "milp1", 27, sc.team))
    periods = res.extra["link"]["silent_periods"]
    assert periods, "an 11-step outage must be noticed"
    for spans in periods.values():
        for a, b in spans:
            assert 10 <= a and b <= 21
    assert res.all_reached
