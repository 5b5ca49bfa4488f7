"""The compiled seeker A* (and every other speed-up) changes no result.

* ``plan_seeker`` (C, ``services/_astar.c``) returns the very path of
  ``plan_seeker_reference`` (pure Python): hypothesis maps with unknown cells,
  obstacles, walled-in goals, 1 x N strips, lambda1 != 1, raw costs with
  inf/NaN/negatives, other dtypes; plus hand-checked cases.
* Whole runs: every framework on the three shipped configs gives the same
  result.json (minus wall_s), trajectories and masks as (a) the same run forced
  onto the reference planner (short horizon, so the oracle stays fast) and
  (b) the unoptimised code, commit 3d65b09, whose full-run digests are in
  GOLDEN below. Regenerate those only for an intended change of behaviour:
  ``git archive <commit> | tar -x -C /tmp/base && cd /tmp/base &&
  PYTHONPATH=/tmp/base /work/main/.venv/bin/python /work/main/tests/test_planning_fast.py``
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ("terrain32", "terrain64", "maze30")
FRAMEWORKS = ("ui", "fi0", "fi1", "milp0", "milp1")


def run_digest(res) -> dict:
    """What must not change: result.json minus wall_s, every trajectory, every seeker's masks."""
    doc = res.to_json()
    doc.pop("wall_s", None)
    doc["supporter_trajectory"] = [list(c) for c in res.supporter_trajectory]
    doc["trajectories"] = [[list(c) for c in s.trajectory] for s in res.seekers]
    masks = hashlib.sha256()
    for s in res.seekers:
        for a in (s.sensed, s.received, s.belief, s.known):
            masks.update(np.ascontiguousarray(a).tobytes())
    doc["masks_sha256"] = masks.hexdigest()
    blob = json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()
    return {"total_cost": doc["total_cost"], "cells_sent": doc["cells_sent"], "steps": doc["steps"],
            "sha256": hashlib.sha256(blob).hexdigest()[:20]}


# (config, framework, trial, budget cells) -> digest of the unoptimised code (commit 3d65b09).
GOLDEN_CASES = [(c, f, t, 27) for c in CONFIGS for f in FRAMEWORKS for t in (1, 2)] + [
    (c, f, 1, 4) for c in CONFIGS for f in ("milp0", "milp1")]
GOLDEN: dict[str, dict] = {
    'terrain32/ui/1/27': {'total_cost': 811.0, 'cells_sent': 0, 'steps': 35, 'sha256': '10c1a1585781b297c34c'},
    'terrain32/ui/2/27': {'total_cost': 767.0, 'cells_sent': 0, 'steps': 47, 'sha256': '97373a5aa0e026d88bb5'},
    'terrain32/fi0/1/27': {'total_cost': 811.0, 'cells_sent': 3661, 'steps': 35, 'sha256': '0a7de2fada6c8aa7b183'},
    'terrain32/fi0/2/27': {'total_cost': 469.0, 'cells_sent': 5292, 'steps': 53, 'sha256': '1f355403332194d779c9'},
    'terrain32/fi1/1/27': {'total_cost': 804.0, 'cells_sent': 3759, 'steps': 37, 'sha256': '5f70bce55e7867ae2cb2'},
    'terrain32/fi1/2/27': {'total_cost': 1039.0, 'cells_sent': 6664, 'steps': 77, 'sha256': '410562f12ffa935775f0'},
    'terrain32/milp0/1/27': {'total_cost': 811.0, 'cells_sent': 581, 'steps': 35, 'sha256': '1488df39857b07084812'},
    'terrain32/milp0/2/27': {'total_cost': 469.0, 'cells_sent': 861, 'steps': 53, 'sha256': '0333d3331c26514e4445'},
    'terrain32/milp1/1/27': {'total_cost': 804.0, 'cells_sent': 651, 'steps': 37, 'sha256': 'be4304ae2b7575de7a8b'},
    'terrain32/milp1/2/27': {'total_cost': 1616.0, 'cells_sent': 1051, 'steps': 65, 'sha256': 'ce93fc97225265a24525'},
    'terrain64/ui/1/27': {'total_cost': 1916.0, 'cells_sent': 0, 'steps': 65, 'sha256': '70799296cc1bac1a1ecb'},
    'terrain64/ui/2/27': {'total_cost': 1915.0, 'cells_sent': 0, 'steps': 112, 'sha256': '92b8b4945208bade68ab'},
    'terrain64/fi0/1/27': {'total_cost': 1834.0, 'cells_sent': 35550, 'steps': 69, 'sha256': '41c45689ba77d657a4cf'},
    'terrain64/fi0/2/27': {'total_cost': 2022.0, 'cells_sent': 64755, 'steps': 164, 'sha256': 'a06f2cf88294a7b9cc88'},
    'terrain64/fi1/1/27': {'total_cost': 1647.0, 'cells_sent': 37320, 'steps': 71, 'sha256': '4c4504114dc2a16333e2'},
    'terrain64/fi1/2/27': {'total_cost': 3607.0, 'cells_sent': 64830, 'steps': 164, 'sha256': '50124081dc7cfd944d90'},
    'terrain64/milp0/1/27': {'total_cost': 1847.0, 'cells_sent': 1809, 'steps': 67, 'sha256': 'a0b81485a99fc7997df7'},
    'terrain64/milp0/2/27': {'total_cost': 2313.0, 'cells_sent': 3964, 'steps': 170, 'sha256': '50dd24d00be1b1cd13cf'},
    'terrain64/milp1/1/27': {'total_cost': 1690.0, 'cells_sent': 1863, 'steps': 69, 'sha256': '0d762d6f2ed8d7d9ab2f'},
    'terrain64/milp1/2/27': {'total_cost': 4343.0, 'cells_sent': 3528, 'steps': 170, 'sha256': 'e6248563aeebc9714ef8'},
    'maze30/ui/1/27': {'total_cost': 216.0, 'cells_sent': 0, 'steps': 105, 'sha256': 'e4e8a1880f4b5b5ab899'},
    'maze30/ui/2/27': {'total_cost': 199.0, 'cells_sent': 0, 'steps': 118, 'sha256': 'df6e3b7fcc903ec30fee'},
    'maze30/fi0/1/27': {'total_cost': 156.0, 'cells_sent': 7581, 'steps': 73, 'sha256': 'a75c5fdb9e092a12cef1'},
    'maze30/fi0/2/27': {'total_cost': 175.0, 'cells_sent': 8575, 'steps': 74, 'sha256': 'fdf9746c49e36eebe69a'},
    'maze30/fi1/1/27': {'total_cost': 116.0, 'cells_sent': 5621, 'steps': 45, 'sha256': '04bf48553f088399b365'},
    'maze30/fi1/2/27': {'total_cost': 129.0, 'cells_sent': 5901, 'steps': 52, 'sha256': '060a5c680578b26851ef'},
    'maze30/milp0/1/27': {'total_cost': 142.0, 'cells_sent': 1211, 'steps': 73, 'sha256': '0822ac736d78e0f4140e'},
    'maze30/milp0/2/27': {'total_cost': 175.0, 'cells_sent': 1330, 'steps': 74, 'sha256': '60f5daca14aec488a955'},
    'maze30/milp1/1/27': {'total_cost': 116.0, 'cells_sent': 919, 'steps': 45, 'sha256': '01026d730b9bb55fdce5'},
    'maze30/milp1/2/27': {'total_cost': 129.0, 'cells_sent': 1004, 'steps': 52, 'sha256': '49f34419b15ca2b6b46e'},
    'terrain32/milp0/1/4': {'total_cost': 811.0, 'cells_sent': 140, 'steps': 35, 'sha256': '85cdd776d0c490e50b2c'},
    'terrain32/milp1/1/4': {'total_cost': 804.0, 'cells_sent': 148, 'steps': 37, 'sha256': '7a708847432f11134c26'},
    'terrain64/milp0/1/4': {'total_cost': 1847.0, 'cells_sent': 268, 'steps': 67, 'sha256': '18f9f4fa5f431dbab1c0'},
    'terrain64/milp1/1/4': {'total_cost': 1709.0, 'cells_sent': 268, 'steps': 67, 'sha256': 'd37dd966ea3d0cc53756'},
    'maze30/milp0/1/4': {'total_cost': 142.0, 'cells_sent': 228, 'steps': 57, 'sha256': 'bdd262993c0cb256d33f'},
    'maze30/milp1/1/4': {'total_cost': 148.0, 'cells_sent': 304, 'steps': 76, 'sha256': 'df089b1391232016ec33'},
}


def _run(config: str, framework: str, trial: int, budget: int, max_steps: int | None = None):
    from services.cmd_run import run_one
    from services.config import load_config, trial_team

    sc = load_config(str(ROOT / "configs" / f"{config}.yaml"))
    if max_steps is not None:
        sc = dataclasses.replace(sc, sim=dataclasses.replace(sc.sim, max_steps=max_steps))
    return run_one(sc, framework, budget, trial_team(sc, trial), trial, None)


if __name__ == "__main__":  # print GOLDEN for the code on sys.path (see the module docstring)
    print("GOLDEN = {")
    for case in GOLDEN_CASES:
        print(f"    {'/'.join(map(str, case))!r}: {run_digest(_run(*case))!r},")
    print("}")
    sys.exit(0)

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from services import planning  # noqa: E402
from services.planning import plan_seeker, plan_seeker_reference, seeker_step_costs  # noqa: E402


def test_extension_is_built():
    """``pip install -e .`` compiles services/_astar.c; without it every test below checks the fallback."""
    assert planning._astar is not None, "services._astar missing: run pip install -e . (needs gcc)"


# -- hand-checked ------------------------------------------------------------
def test_hand_checked_small_cases():
    ones = np.ones((2, 2))
    # equal-cost tie: +x is pushed before +y, so the path goes right first
    assert plan_seeker(ones, (0, 0), (1, 1), 1.0) == [(0, 0), (1, 0), (1, 1)]
    assert plan_seeker(ones, (1, 1), (0, 0), 1.0) == [(1, 1), (0, 1), (0, 0)]
    strip = np.array([[1.0, 5.0, 1.0, 1.0]])
    assert plan_seeker(strip, (0, 0), (3, 0), 1.0) == [(0, 0), (1, 0), (2, 0), (3, 0)]
    strip[0, 2] = math.inf
    assert plan_seeker(strip, (0, 0), (3, 0), 1.0) is None
    assert plan_seeker(strip, (3, 0), (3, 0), 1.0) == [(3, 0)]
    # a detour through the cheap column beats the straight expensive row
    c = np.array([[1.0, 1.0, 1.0], [1.0, 100.0, 1.0]])  # row 0 is y = 0
    assert plan_seeker(c, (0, 1), (2, 1), 1.0) == [(0, 1), (0, 0), (1, 0), (2, 0), (2, 1)]


def test_out_of_map_is_the_same_error():
    c = np.ones((3, 4))
    for fn in (plan_seeker, plan_seeker_reference):
        with pytest.raises(ValueError, match=r"outside the 4x3 map"):
            fn(c, (4, 0), (0, 0), 1.0)
        with pytest.raises(ValueError, match=r"outside the 4x3 map"):
            fn(c, (0, 0), (0, -1), 1.0)


# -- hypothesis: identical paths ------------------------------------------------
LAMBDAS = st.sampled_from([1.0, 0.1, 0.5, 1 / 3, 2.0, 3.7, 1e-3, 12.5]) | st.floats(1e-3, 20.0)


def _cells(rng_seed, h, w, n):
    rng = np.random.default_rng(rng_seed)
    return [((int(rng.integers(w)), int(rng.integers(h))), (int(rng.integers(w)), int(rng.integers(h))))
            for _ in range(n)]


SIZES = st.tuples(st.integers(1, 16), st.integers(1, 16)) | st.sampled_from([(1, 1), (1, 2), (1, 9), (7, 1), (1, 30)])


@st.composite
def belief_cases(draw):
    """A belief (occupancy values with many ties, unknown cells, walls) and a few start/goal pairs."""
    h, w = draw(SIZES)
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    values = np.array(draw(st.sampled_from([(0, 100), (0, 10, 50, 51, 100), (0, 0, 0, 100), (7, 33, 49, 50)])))
    occ = rng.choice(values, (h, w)).astype(np.int16)
    known = rng.random((h, w)) < draw(st.sampled_from([0.0, 0.3, 0.7, 1.0]))
    phi_u = draw(st.sampled_from([0, 50]))
    lam = draw(LAMBDAS)
    return seeker_step_costs(occ, known, 50, phi_u, lam), _cells(seed + 1, h, w, 4), lam


@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(belief_cases())
def test_same_path_as_reference_on_beliefs(case):
    costs, pairs, lam = case
    for start, goal in pairs:
        assert plan_seeker(costs, start, goal, lam) == plan_seeker_reference(costs, start, goal, lam)


@st.composite
def raw_cost_cases(draw):
    h, w = draw(st.tuples(st.integers(1, 9), st.integers(1, 9)))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    pool = np.array([0.0, 0.1, 1.0, 1.0, 2.5, 51.0, math.inf, -1.5, math.nan, 1e300, 3e-320])
    costs = rng.choice(pool, (h, w))
    dtype = draw(st.sampled_from([np.float64, np.float32]))
    with np.errstate(over="ignore"):
        costs = costs.astype(dtype)
    if draw(st.booleans()):
        costs = costs.T.copy().T  # Fortran order
    lam = draw(st.sampled_from([1.0, 0.3, 0.0, 2.0]))
    return costs, _cells(seed + 1, h, w, 4), lam


@settings(max_examples=800, deadline=None)
@given(raw_cost_cases())
def test_same_path_as_reference_on_raw_costs(case):
    """Beyond eq. (1): inf, NaN, negative and huge costs, float32, Fortran order; still the same pops."""
    costs, pairs, lam = case
    for start, goal in pairs:
        assert plan_seeker(costs, start, goal, lam) == plan_seeker_reference(costs, start, goal, lam)


def test_integer_and_bool_costs_and_int_lambda():
    rng = np.random.default_rng(5)
    for _ in range(200):
        c = rng.integers(1, 4, (6, 7))
        c_list = [c, c.astype(np.int16), c.astype(bool), c.astype(np.float32)]
        s, g = (int(rng.integers(7)), int(rng.integers(6))), (int(rng.integers(7)), int(rng.integers(6)))
        for arr in c_list:
            assert plan_seeker(arr, s, g, 1) == plan_seeker_reference(arr, s, g, 1)


def test_same_path_on_large_random_maps():
    rng = np.random.default_rng(11)
    for size, n in ((64, 12), (100, 4)):
        for _ in range(n):
            occ = np.where(rng.random((size, size)) < rng.uniform(0.05, 0.4), 100,
                           rng.integers(0, 50, (size, size))).astype(np.int16)
            known = rng.random((size, size)) < rng.uniform(0.0, 1.0)
            lam = float(rng.choice([1.0, 0.25, 3.0]))
            costs = seeker_step_costs(occ, known, 50, 50, lam)
            s = (int(rng.integers(size)), int(rng.integers(size)))
            g = (int(rng.integers(size)), int(rng.integers(size)))
            assert plan_seeker(costs, s, g, lam) == plan_seeker_reference(costs, s, g, lam)


def test_fallback_warns_once_and_agrees(monkeypatch):
    monkeypatch.setattr(planning, "_astar", None)
    monkeypatch.setattr(planning, "_warned", False)
    c = np.ones((5, 5))
    with pytest.warns(RuntimeWarning, match="_astar"):
        a = planning.plan_seeker(c, (0, 0), (4, 4), 1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        b = planning.plan_seeker(c, (0, 0), (4, 3), 1.0)
    assert a == plan_seeker_reference(c, (0, 0), (4, 4), 1.0)
    assert b == plan_seeker_reference(c, (0, 0), (4, 3), 1.0)


# -- whole runs ---------------------------------------------------------------
@pytest.mark.parametrize("config", CONFIGS)
def test_runs_match_the_reference_planner(config, monkeypatch):
    """Every framework, short horizon: the fast run equals a run forced onto plan_seeker_reference."""
    import services.seeker

    horizon = {"terrain32": 40, "terrain64": 14, "maze30": 40}[config]
    fast = [run_digest(_run(config, fw, 3, 9, horizon)) for fw in FRAMEWORKS]
    monkeypatch.setattr(services.seeker, "plan_seeker", plan_seeker_reference)
    slow = [run_digest(_run(config, fw, 3, 9, horizon)) for fw in FRAMEWORKS]
    assert fast == slow


@pytest.mark.parametrize("case", GOLDEN_CASES, ids=lambda c: "/".join(map(str, c)))
def test_full_runs_match_the_unoptimised_code(case):
    key = "/".join(map(str, case))
    assert run_digest(_run(*case)) == GOLDEN[key], f"{key} changed: see the module docstring"
