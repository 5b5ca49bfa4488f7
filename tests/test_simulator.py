"""The lockstep simulator end to end on small synthetic maps."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter, label

from services.core.scenario import FRAMEWORKS, Scenario, SimSettings, Team
from services.core.params import Params
from services.core.simulator import DirectTransport, run_simulation

MOVES4 = {(1, 0), (-1, 0), (0, 1), (0, -1)}
TEAM = Team((3, 3), [((11, 0), (13, 15)), ((12, 1), (12, 13)), ((11, 15), (12, 8))])
BUDGET = 5


def terrain16():
    """A 16x16 terrain map (0..100, obstacles 100) whose seekers share one component."""
    rng = np.random.default_rng(2)
    z = gaussian_filter(rng.random((16, 16)), 1.5)
    z = (z - z.min()) / (z.max() - z.min()) * 100
    occ = z.astype(np.int16)
    occ[occ > 75] = 100
    return occ


def scenario(params=None, team=TEAM, occ=None, max_steps=None):
    occ = terrain16() if occ is None else occ
    return Scenario("t16", None, occ, params or Params(), team, SimSettings(max_steps=max_steps))


class Recorder(DirectTransport):
    def __init__(self):
        super().__init__()
        self.sent = []
        self.requests = []

    def send_request(self, req):
        self.requests.append(req)
        super().send_request(req)

    def send_cells(self, msg):
        self.sent.append(msg)
        super().send_cells(msg)


@pytest.fixture(scope="module")
def runs():
    sc = scenario()
    out = {}
    for fw in FRAMEWORKS:
        tr = Recorder()
        out[fw] = (run_simulation(sc, fw, BUDGET, transport=tr), tr)
    return out


def test_map_is_connected_for_the_team():
    occ = terrain16()
    lab, _ = label(occ <= 50)
    comps = {lab[c[1], c[0]] for s, g in TEAM.seekers for c in (s, g)}
    assert len(comps) == 1 and 0 not in comps


@pytest.mark.parametrize("fw", list(FRAMEWORKS))
def test_every_framework_reaches_all_goals(runs, fw):
    r, _ = runs[fw]
    assert r.framework == fw and r.all_reached
    for s in r.seekers:
        assert s.trajectory[0] == s.start and s.trajectory[-1] == s.goal
        assert s.steps == len(s.trajectory) - 1 > 0
    assert r.steps == max(s.steps for s in r.seekers)


@pytest.mark.parametrize("fw", ["milp1", "fi1", "milp0"])
def test_determinism(fw):
    sc = scenario()
    a = run_simulation(sc, fw, BUDGET)
    b = run_simulation(sc, fw, BUDGET)
    assert a.to_json() == b.to_json()
    assert a.supporter_trajectory == b.supporter_trajectory
    for sa, sb in zip(a.seekers, b.seekers):
        assert sa.trajectory == sb.trajectory
        for name in ("sensed", "received", "belief", "known"):
            np.testing.assert_array_equal(getattr(sa, name), getattr(sb, name))


def test_ui_sends_nothing(runs):
    r, tr = runs["ui"]
    assert r.cells_sent == 0 and tr.sent == [] and tr.requests == []
    assert all(s.cells_received == 0 and not s.received.any() for s in r.seekers)


def test_requests_in_every_framework_but_ui(runs):
    for fw in ("fi0", "fi1", "milp0", "milp1"):
        r, tr = runs[fw]
        steps = [q.step for q in tr.requests]
        # one request per active seeker per step
        assert len(steps) == sum(s.steps for s in r.seekers)


@pytest.mark.parametrize("idx", ["0", "1"])
def test_fi_sends_more_than_milp(runs, idx):
    assert runs["fi" + idx][0].cells_sent > runs["milp" + idx][0].cells_sent > 0


@pytest.mark.parametrize("fw", list(FRAMEWORKS))
def test_cells_accounting(runs, fw):
    r, tr = runs[fw]
    assert r.cells_sent == sum(len(m.cells) for m in tr.sent)
    assert r.cells_sent == sum(s.cells_received for s in r.seekers)
    assert r.bits_sent == r.cells_sent * r.b0_bits
    for s in r.seekers:
        mask = np.zeros_like(s.received)
        for m in tr.sent:
            if m.seeker == s.id:
                for _, x, y in m.cells:
                    mask[y, x] = True
        np.testing.assert_array_equal(mask, s.received)


@pytest.mark.parametrize("fw", ["fi0", "fi1"])
def test_fi_sends_its_window_to_every_active_seeker_each_step(runs, fw):
    r, tr = runs[fw]
    occ = terrain16()
    h, w = occ.shape
    half = Params().n_h // 2
    expected = 0
    for t in range(r.steps):
        x, y = r.supporter_trajectory[t]
        area = (min(x + half, w - 1) - max(x - half, 0) + 1) * (min(y + half, h - 1) - max(y - half, 0) + 1)
        active = sum(1 for s in r.seekers if s.steps > t)  # every active seeker moves each step
        expected += area * active
        msgs = [m for m in tr.sent if m.step == t]
        assert len(msgs) == active and all(len(m.cells) == area for m in msgs)
    assert r.cells_sent == expected


@pytest.mark.parametrize("fw", ["milp0", "milp1"])
def test_milp_budget_no_resend_only_explored(runs, fw):
    r, tr = runs[fw]
    occ = terrain16()
    h, w = occ.shape
    half = Params().n_h // 2
    explored = np.zeros((h, w), dtype=bool)
    sent = {s.id: set() for s in r.seekers}
    for t in range(r.steps):
        x, y = r.supporter_trajectory[t]
        explored[max(y - half, 0):y + half + 1, max(x - half, 0):x + half + 1] = True
        msgs = [m for m in tr.sent if m.step == t]
        assert sum(len(m.cells) for m in msgs) <= BUDGET
        for m in msgs:
            for o, cx, cy in m.cells:
                assert explored[cy, cx] and o == occ[cy, cx]
                assert (cx, cy) not in sent[m.seeker]
                sent[m.seeker].add((cx, cy))


def test_index0_supporter_paths_do_not_depend_on_requests(runs):
    a = runs["fi0"][0].supporter_trajectory
    b = runs["milp0"][0].supporter_trajectory
    n = min(len(a), len(b))
    assert a[:n] == b[:n]


@pytest.mark.parametrize("fw", list(FRAMEWORKS))
def test_motion_rules_and_true_costs(runs, fw):
    r, _ = runs[fw]
    occ = terrain16()
    p = Params()
    for s in r.seekers:
        for a, b in zip(s.trajectory, s.trajectory[1:]):
            assert (b[0] - a[0], b[1] - a[1]) in MOVES4
            assert occ[b[1], b[0]] <= p.phi_obs  # never onto an obstacle
        true = sum(float(occ[y, x]) + p.lambda1 for x, y in s.trajectory[1:])  # eq. (3), TRUE map
        assert s.cost == pytest.approx(true)
        # sensed and received cells are ground truth; sensed covers the n_s window along the way
        np.testing.assert_array_equal(s.belief[s.known], occ[s.known])
        assert s.known.sum() == (s.sensed | s.received).sum()
        assert all(s.sensed[y, x] for x, y in s.trajectory)
    traj = r.supporter_trajectory
    if fw != "ui":
        assert len(traj) == r.steps + 1
        for a, b in zip(traj, traj[1:]):
            assert max(abs(a[0] - b[0]), abs(a[1] - b[1])) <= 1
            assert 0 <= b[0] < 16 and 0 <= b[1] < 16


def test_true_costs_with_a_one_cell_sensor():
    """With n_s = 1 the goal cell is known only once the seeker stands on it; its o_G still counts."""
    r = run_simulation(scenario(Params(n_s=1)), "ui")
    occ = terrain16()
    assert r.all_reached
    for s in r.seekers:
        assert s.cost == pytest.approx(sum(float(occ[y, x]) + 1.0 for x, y in s.trajectory[1:]))


def walled_map():
    occ = np.zeros((10, 10), dtype=np.int16)
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            if dx or dy:
                occ[7 + dy, 7 + dx] = 100
    return occ


@pytest.mark.parametrize("fw", ["ui", "milp1"])
def test_unreachable_goal_ends_the_run(fw):
    team = Team((0, 0), [((0, 0), (7, 7)), ((0, 9), (9, 0))])
    sc = scenario(team=team, occ=walled_map())
    tr = Recorder()
    r = run_simulation(sc, fw, BUDGET, transport=tr)
    walled, free = r.seekers
    assert not walled.reached and free.reached
    assert not r.all_reached
    assert r.steps < sc.max_steps  # ended once the walled seeker was stuck, not at the limit
    assert r.to_json()["all_reached"] is False
    assert r.to_json()["seekers"][0]["goal"] == [8, 8]  # 1-indexed in result.json
    if fw != "ui":
        # a seeker that gave up left R_a: no more requests from it, no more messages to it
        last_req = max(q.step for q in tr.requests if q.seeker == walled.id)
        assert last_req < r.steps - 1
        assert all(m.step <= last_req for m in tr.sent if m.seeker == walled.id)
        assert any(q.step > last_req for q in tr.requests if q.seeker == free.id)


def test_step_limit_ends_the_run():
    sc = scenario(max_steps=4)
    r = run_simulation(sc, "milp1", BUDGET)
    assert r.steps == 4
    assert not any(s.reached for s in r.seekers)
    assert all(s.steps <= 4 for s in r.seekers)
    assert len(r.supporter_trajectory) == 5


def test_unknown_framework():
    with pytest.raises(ValueError):
        run_simulation(scenario(), "fi2")


@pytest.mark.parametrize("fw", list(FRAMEWORKS))
def test_paper_accounting_beside_what_was_sent(runs, fw):
    """FI: the paper's count is a full n_h² window to all |R| seekers at every step 0..steps; others: as sent."""
    r, tr = runs[fw]
    n_h = scenario().params.n_h
    extra = r.to_json()
    if fw.startswith("fi"):
        assert extra["cells_sent_paper"] == n_h * n_h * len(r.seekers) * (r.steps + 1)
        assert extra["cells_sent_paper"] >= r.cells_sent  # clipped windows, nothing to arrived seekers
    else:
        assert extra["cells_sent_paper"] == r.cells_sent
    assert extra["bits_sent_paper"] == extra["cells_sent_paper"] * r.b0_bits
    assert extra["cells_sent"] == sum(len(m.cells) for m in tr.sent)


@pytest.mark.parametrize("fw", list(FRAMEWORKS))
def test_exploration_cases_count_every_index1_step(runs, fw):
    r, _ = runs[fw]
    cases = r.to_json().get("exploration")
    if FRAMEWORKS[fw] in (("fi", "utility"), ("milp", "utility")):
        assert set(cases) == {"default", "keep", "new"} and sum(cases.values()) == r.steps
    else:
        assert cases is None


def _window(pos, n):
    r = n // 2
    return {(pos[0] + dx, pos[1] + dy) for dx in range(-r, r + 1) for dy in range(-r, r + 1)}


@pytest.mark.parametrize("fw", ["milp0", "milp1"])
def test_seeker_knowledge_never_sends_what_the_seeker_sensed(fw):
    """Oracle: no cell sent at step t lies in the n_s window of a position the seeker reported up to t."""
    p = Params(seeker_knowledge=True)
    tr = Recorder()
    r = run_simulation(scenario(p), fw, BUDGET, transport=tr)
    assert r.cells_sent > 0
    reported: dict[int, set] = {}
    by_step: dict[int, list] = {}
    for q in tr.requests:
        by_step.setdefault(q.step, []).append(q)
    for m in sorted(tr.sent, key=lambda m: m.step):
        for q in by_step.get(m.step, []):
            if q.pos is not None:
                reported.setdefault(q.seeker, set()).update(_window(q.pos, p.n_s))
        for _, x, y in m.cells:
            assert (x, y) not in reported.get(m.seeker, set()), (m.step, m.seeker, (x, y))
    # and the paper's supporter does send such cells: the extension changes something
    tr0 = Recorder()
    run_simulation(scenario(), fw, BUDGET, transport=tr0)
    windows = {q.seeker: set() for q in tr0.requests}
    sent_in_windows = 0
    for q in sorted(tr0.requests, key=lambda q: q.step):
        windows[q.seeker].update(_window(q.pos, p.n_s))
    for m in tr0.sent:
        sent_in_windows += sum((x, y) in windows[m.seeker] for _, x, y in m.cells)
    assert sent_in_windows > 0


@pytest.mark.parametrize("plan_band", [0, 1, 2])
def test_plan_band_sends_only_cells_near_the_reported_path(plan_band):
    """Oracle: every cell sent at step t lies within Chebyshev plan_band·⌊n_h/2⌋ of that step's request
    (pos, rho, goal)."""
    tr = Recorder()
    p = Params(plan_band=plan_band)
    band = plan_band * (p.n_h // 2)
    run_simulation(scenario(p), "milp1", BUDGET, transport=tr)
    reqs = {(q.seeker, q.step): q for q in tr.requests}
    for m in tr.sent:
        q = reqs[(m.seeker, m.step)]
        pts = list(q.waypoints) + [q.goal, q.pos]
        for _, x, y in m.cells:
            assert min(max(abs(x - a), abs(y - b)) for a, b in pts) <= band
