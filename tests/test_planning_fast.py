"""The compiled planners (and every other speed-up) change no result.

* ``plan_seeker`` (C, ``services/core/_astar.c``) returns the very path of
  ``plan_seeker_reference`` (pure Python): hypothesis maps with unknown cells,
  obstacles, walled-in goals, 1 x N strips, lambda1 != 1, raw costs with
  inf/NaN/negatives, other dtypes; plus hand-checked cases.
* Whole runs: every framework on the three shipped configs gives the same
  results (result.json's fields of commit 3d65b09, minus wall_s), trajectories,
  beliefs and masks as (a) the same run forced onto the pure-Python incremental
  planner and onto the from-scratch oracle ``plan_seeker_canonical`` (short
  horizon, so the oracle stays fast) and (b) the digests in GOLDEN below.

GOLDEN was first written by the unoptimised code (commit 3d65b09) and
re-baselined once, for issue 12, when the seekers moved from the one-shot A*
(ties: first pushed) to the incremental SeekerPlanner (ties: the canonical
descent +x, -x, +y, -y on the exact cost-to-goal, see services/core/planning.py):
equal-cost paths changed, so 24 of the 36 digests did (12 kept theirs); path
costs still equal the Dijkstra oracle's. Re-baselined a second time for issue 10 (eq. (11)'s keep
case, the terrain calibrated on the baselines, path requests carrying the seeker's position): every
terrain32/terrain64 digest and the index-1 maze30 ones changed; maze30's ui, fi0 and milp0 (no
terrain change, no eq. (11)) kept theirs. Regenerate only for an intended
change of behaviour:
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


# result.json as the unoptimised code wrote it (minus wall_s), so that fields added later
# (link statistics, acks, ...) do not count as a change of results.
RESULT_KEYS = ("framework", "budget_cells", "budget_bits", "b0_bits", "map", "trial", "total_cost",
               "cells_sent", "bits_sent", "wire_bytes", "all_reached", "steps")
SEEKER_KEYS = ("id", "start", "goal", "reached", "cost", "steps", "cells_received")


def run_digest(res) -> dict:
    """What must not change: result.json's results, every trajectory, every seeker's maps and masks."""
    full = res.to_json()
    doc = {k: full[k] for k in RESULT_KEYS}
    doc["seekers"] = [{k: s[k] for k in SEEKER_KEYS} for s in full["seekers"]]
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


# (config, framework, trial, budget cells) -> digest (the unoptimised code's until issue 12, see above).
GOLDEN_CASES = [(c, f, t, 27) for c in CONFIGS for f in FRAMEWORKS for t in (1, 3)] + [
    (c, f, 1, 4) for c in CONFIGS for f in ("milp0", "milp1")]
GOLDEN: dict[str, dict] = {
    'terrain32/ui/1/27': {'total_cost': 3082.0, 'cells_sent': 0, 'steps': 133, 'sha256': '318897bbd84edac215ea'},
    'terrain32/ui/3/27': {'total_cost': 1078.0, 'cells_sent': 0, 'steps': 72, 'sha256': '2bdfb49f70e7f3f6d53f'},
    'terrain32/fi0/1/27': {'total_cost': 1242.0, 'cells_sent': 11305, 'steps': 117, 'sha256': '4cbae665a121480d5fca'},
    'terrain32/fi0/3/27': {'total_cost': 714.0, 'cells_sent': 6468, 'steps': 76, 'sha256': '06e3326d487ba3066278'},
    'terrain32/fi1/1/27': {'total_cost': 1010.0, 'cells_sent': 9149, 'steps': 95, 'sha256': 'ce8bee239fc1ffa8e892'},
    'terrain32/fi1/3/27': {'total_cost': 373.0, 'cells_sent': 6202, 'steps': 74, 'sha256': '4477b6da438174adb7cd'},
    'terrain32/milp0/1/27': {'total_cost': 1253.0, 'cells_sent': 1792, 'steps': 117, 'sha256': '3d31b247ef65da9ce7af'},
    'terrain32/milp0/3/27': {'total_cost': 714.0, 'cells_sent': 849, 'steps': 76, 'sha256': 'f911e1fdbf715d8de8c8'},
    'terrain32/milp1/1/27': {'total_cost': 1011.0, 'cells_sent': 1247, 'steps': 95, 'sha256': '1f80578e45d89867433c'},
    'terrain32/milp1/3/27': {'total_cost': 641.0, 'cells_sent': 716, 'steps': 72, 'sha256': '0cfd91104366c1903b34'},
    'terrain64/ui/1/27': {'total_cost': 7174.0, 'cells_sent': 0, 'steps': 341, 'sha256': '892c9e4193dc0d6e0fbc'},
    'terrain64/ui/3/27': {'total_cost': 5995.0, 'cells_sent': 0, 'steps': 273, 'sha256': 'd963079832c8f53897d4'},
    'terrain64/fi0/1/27': {'total_cost': 1805.0, 'cells_sent': 103950, 'steps': 220, 'sha256': '9785a797268347e778d1'},
    'terrain64/fi0/3/27': {'total_cost': 3462.0, 'cells_sent': 96750, 'steps': 179, 'sha256': '6e95b152e250505dbffb'},
    'terrain64/fi1/1/27': {'total_cost': 3015.0, 'cells_sent': 99450, 'steps': 239, 'sha256': 'bae589df71b52c483220'},
    'terrain64/fi1/3/27': {'total_cost': 3090.0, 'cells_sent': 95910, 'steps': 191, 'sha256': '88cbdd918674910e9ac0'},
    'terrain64/milp0/1/27': {'total_cost': 2145.0, 'cells_sent': 6156, 'steps': 228, 'sha256': '88cd152e84eef67b61ca'},
    'terrain64/milp0/3/27': {'total_cost': 3721.0, 'cells_sent': 6075, 'steps': 225, 'sha256': 'd731b705fbeb1a6ed99f'},
    'terrain64/milp1/1/27': {'total_cost': 2660.0, 'cells_sent': 4651, 'steps': 219, 'sha256': '01f841df3958cc942133'},
    'terrain64/milp1/3/27': {'total_cost': 4360.0, 'cells_sent': 5913, 'steps': 219, 'sha256': '2e8688129b54e15b239d'},
    'maze30/ui/1/27': {'total_cost': 216.0, 'cells_sent': 0, 'steps': 105, 'sha256': '42f2b53dbc5ef2677b95'},
    'maze30/ui/3/27': {'total_cost': 221.0, 'cells_sent': 0, 'steps': 110, 'sha256': '264c0c8586bfc879042e'},
    'maze30/fi0/1/27': {'total_cost': 162.0, 'cells_sent': 7875, 'steps': 73, 'sha256': '8daf35023b9a03ed80a5'},
    'maze30/fi0/3/27': {'total_cost': 223.0, 'cells_sent': 10927, 'steps': 99, 'sha256': '57c0fb4c44660a89f390'},
    'maze30/fi1/1/27': {'total_cost': 112.0, 'cells_sent': 5425, 'steps': 43, 'sha256': '90395db77368814fff0e'},
    'maze30/fi1/3/27': {'total_cost': 133.0, 'cells_sent': 6517, 'steps': 54, 'sha256': 'f1ba8d42b637f8bb7a49'},
    'maze30/milp0/1/27': {'total_cost': 144.0, 'cells_sent': 1227, 'steps': 73, 'sha256': '3ef2addde62e94fcf37a'},
    'maze30/milp0/3/27': {'total_cost': 197.0, 'cells_sent': 1317, 'steps': 99, 'sha256': '325e2e599de246bf2c3e'},
    'maze30/milp1/1/27': {'total_cost': 128.0, 'cells_sent': 875, 'steps': 53, 'sha256': '607e36f5c2ad479a055d'},
    'maze30/milp1/3/27': {'total_cost': 153.0, 'cells_sent': 1035, 'steps': 58, 'sha256': 'a3c55a2b8b82b49bae02'},
    'terrain32/milp0/1/4': {'total_cost': 1922.0, 'cells_sent': 596, 'steps': 149, 'sha256': 'c4cc18d5457d893178ff'},
    'terrain32/milp1/1/4': {'total_cost': 1056.0, 'cells_sent': 516, 'steps': 129, 'sha256': '2b931ff3c24b052a5c37'},
    'terrain64/milp0/1/4': {'total_cost': 4431.0, 'cells_sent': 1276, 'steps': 319, 'sha256': 'a42be4a32bc317419070'},
    'terrain64/milp1/1/4': {'total_cost': 4040.0, 'cells_sent': 1200, 'steps': 300, 'sha256': 'e9d0dad91c7bdce02cf0'},
    'maze30/milp0/1/4': {'total_cost': 126.0, 'cells_sent': 228, 'steps': 57, 'sha256': 'a7faf872ea6ab5e0fe3d'},
    'maze30/milp1/1/4': {'total_cost': 146.0, 'cells_sent': 296, 'steps': 74, 'sha256': 'b4fe9765680712ed3dd5'},
}


def _run(config: str, framework: str, trial: int, budget: int, max_steps: int | None = None):
    from services.runtime.runs import run_one
    from services.runtime.config import load_config, trial_team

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

from services.core import planning  # noqa: E402
from services.core.planning import plan_seeker, plan_seeker_reference, seeker_step_costs  # noqa: E402


def test_extension_is_built():
    """``pip install -e .`` compiles services/core/_astar.c and _dstar.c; without them the tests check the fallbacks."""
    assert planning._astar is not None, "services.core._astar missing: run pip install -e . (needs gcc)"
    assert planning._dstar is not None, "services.core._dstar missing: run pip install -e . (needs gcc)"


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


@settings(max_examples=1000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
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


@settings(max_examples=500, deadline=None)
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
def _from_scratch(self):
    """Seeker._planned_path by the from-scratch oracle: Dijkstra from the goal on the whole belief."""
    p = self.params
    costs = seeker_step_costs(self.belief, self.known, p.phi_obs, p.phi_u, p.lambda1)
    return planning.plan_seeker_canonical(costs, self.pos, self.goal)


@pytest.mark.parametrize("config", CONFIGS)
def test_runs_match_the_reference_planner(config, monkeypatch):
    """Every framework, short horizon: the fast run equals runs forced onto the pure-Python
    incremental planner and onto the from-scratch oracle (no search kept between steps)."""
    import services.core.seeker

    horizon = {"terrain32": 20, "terrain64": 8, "maze30": 20}[config]
    fast = [run_digest(_run(config, fw, 2, 9, horizon)) for fw in FRAMEWORKS]
    with monkeypatch.context() as m:
        m.setattr(planning, "_dstar", None)
        m.setattr(planning, "_warned_dstar", True)
        fallback = [run_digest(_run(config, fw, 2, 9, horizon)) for fw in FRAMEWORKS]
    monkeypatch.setattr(services.core.seeker.Seeker, "_planned_path", _from_scratch)
    scratch = [run_digest(_run(config, fw, 2, 9, horizon)) for fw in FRAMEWORKS]
    assert fast == fallback == scratch


@pytest.mark.parametrize("case", GOLDEN_CASES, ids=lambda c: "/".join(map(str, c)))
def test_full_runs_match_the_golden_digests(case):
    key = "/".join(map(str, case))
    assert run_digest(_run(*case)) == GOLDEN[key], f"{key} changed: see the module docstring"
