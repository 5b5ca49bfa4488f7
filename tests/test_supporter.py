"""What to send (Sections III-D/E) and where to fly, driven through the Supporter."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.messages import PathRequest
from services.core.exploration import exploration_path
from services.core.params import Params
from services.core.supporter import Supporter
from sim_vehicles.world import World


def obs_cells(occ, cells):
    return [(int(occ[y, x]), x, y) for x, y in cells]


def window(occ, pos, n):
    return World(occ).sense(0, 0, pos, n).cells()


def voi_by_hand(occ, known, sent, upsilon, p: Params):
    """Eqs. (12)-(14) written out: iota (T(t-1) - o) on the supporter's explored cells."""
    h, w = occ.shape
    voi = np.zeros((h, w))
    for y in range(h):
        for x in range(w):
            if not known[y, x]:
                continue
            iota = p.beta + sum(p.alpha * k * math.exp(-((x - qx) ** 2 + (y - qy) ** 2) / (2 * p.sigma ** 2))
                                for k, (qx, qy) in enumerate(upsilon, 1))
            t_prev = occ[y, x] if sent[y, x] else p.phi_u
            voi[y, x] = iota * (float(t_prev) - float(occ[y, x]))
    return voi


# --- FI -------------------------------------------------------------------


def test_fi_sends_current_observation_to_every_active_seeker_every_step():
    rng = np.random.default_rng(0)
    occ = rng.integers(0, 101, size=(9, 9)).astype(np.int16)
    sup = Supporter((9, 9), (4, 4), Params(n_h=3), [1, 2, 3], "default", "fi")
    total = 0
    for step, (pos, active) in enumerate([((4, 4), [1, 2, 3]), ((0, 0), [1, 3]), ((8, 5), [3])]):
        sup.pos = pos
        obs = window(occ, pos, 3)
        sup.observe(obs)
        msgs, _ = sup.step(step, {}, active)
        assert [m.seeker for m in msgs] == active
        assert all(list(m.cells) == obs for m in msgs)  # the whole observation, values included
        assert all(m.step == step for m in msgs)
        total += len(obs) * len(active)
        assert sup.cells_sent == total
    assert sup.cells_sent_to == {1: 9 + 4, 2: 9, 3: 9 + 4 + 6}  # corner window clipped to 4
    # the same cells again next step: FI resends, it is unbudgeted and memoryless
    sup.observe(window(occ, (8, 5), 3))
    msgs, _ = sup.step(3, {}, [3])
    assert len(msgs) == 1 and len(msgs[0].cells) == 6


def test_fi_ignores_the_period_t():
    occ = np.zeros((9, 9), dtype=np.int16)
    sup = Supporter((9, 9), (1, 1), Params(n_h=3, T=2), [1], "default", "fi")
    for step, pos in enumerate([(1, 1), (7, 7)]):
        sup.pos = pos
        obs = window(occ, pos, 3)
        sup.observe(obs)
        msgs, _ = sup.step(step, {}, [1])
        assert [list(m.cells) for m in msgs] == [obs]


def test_ui_policy_sends_nothing():
    sup = Supporter((5, 5), (2, 2), Params(), [1], "default", "none")
    sup.observe(window(np.zeros((5, 5), dtype=np.int16), (2, 2), 7))
    req = PathRequest(1, 0, 1.0, (4, 4), ((4, 4),))
    assert sup.step(0, {1: req}, [1])[0] == [] and sup.cells_sent == 0  # UI: no messages at all


def test_constructor_rejects_bad_arguments():
    with pytest.raises(ValueError):
        Supporter((5, 5), (0, 0), Params(), [1], "default", "milp")  # no budget
    with pytest.raises(ValueError):
        Supporter((5, 5), (0, 0), Params(), [1], "sideways", "fi")
    with pytest.raises(ValueError):
        Supporter((5, 5), (0, 0), Params(), [1], "default", "all")


# --- MILP -----------------------------------------------------------------


@st.composite
def milp_runs(draw):
    h = draw(st.integers(3, 9))
    w = draw(st.integers(3, 9))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    occ = rng.choice([0, 10, 30, 50, 70, 100], size=(h, w)).astype(np.int16)
    r = draw(st.integers(1, 3))
    budget = draw(st.integers(0, 25))
    steps = []
    known = np.zeros((h, w), dtype=bool)
    for _ in range(draw(st.integers(1, 4))):
        # knowledge grows; path data mixes explored and unexplored way-points
        known = known | (rng.random((h, w)) < 0.35)
        reqs = {}
        for sid in range(1, r + 1):
            if rng.random() < 0.85:
                k = int(rng.integers(0, 6))
                wps = tuple((int(rng.integers(w)), int(rng.integers(h))) for _ in range(k))
                reqs[sid] = PathRequest(sid, 0, float(rng.choice([0.0, 0.25, 0.5, 1.0])), (0, 0), wps)
        active = [sid for sid in range(1, r + 1) if rng.random() < 0.9]
        steps.append((known.copy(), reqs, active))
    return occ, r, budget, steps


@settings(max_examples=60, deadline=None)
@given(milp_runs(), st.sampled_from(["default", "utility"]))
def test_milp_budget_no_resend_only_explored_top_voi(run, exploration):
    occ, r, budget, steps = run
    h, w = occ.shape
    p = Params(n_h=3, request_max_age=0)  # only this step's requests count
    sup = Supporter((h, w), (0, 0), p, list(range(1, r + 1)), exploration, "milp", budget)
    sent = {sid: np.zeros((h, w), dtype=bool) for sid in range(1, r + 1)}
    total = 0
    for step, (known, reqs, active) in enumerate(steps):
        sup.observe(obs_cells(occ, [(x, y) for y in range(h) for x in range(w) if known[y, x]]))
        msgs, report = sup.step(step, reqs, active)
        n = sum(len(m.cells) for m in msgs)
        assert n <= budget  # never more than B / b0 cells per period, all seekers together
        served = [sid for sid in active if sid in reqs]
        # exactly one message per active seeker (empty when nothing is sent)
        assert [m.seeker for m in msgs] == sorted(active)
        assert {m.seeker for m in msgs if m.cells} <= set(served)
        assert sorted(report.allocation) == sorted(served)
        for sid in served:
            req = reqs[sid]
            upsilon = [q for q in req.waypoints if known[q[1], q[0]]]
            voi = voi_by_hand(occ, known, sent[sid], upsilon, p)
            informative = np.abs(voi) > 1e-9
            assert report.informative[sid] == int(informative.sum())
            b = report.allocation[sid]
            assert 0 <= b <= report.informative[sid]
            got = [c for m in msgs if m.seeker == sid for c in m.cells]
            assert len(got) == b
            for o, x, y in got:
                assert known[y, x]  # only explored cells ...
                assert o == occ[y, x]  # ... with the supporter's observed value
                assert not sent[sid][y, x]  # never resent to the same seeker
            chosen = {(x, y) for _, x, y in got}
            assert len(chosen) == len(got)
            # X^s(t): the b cells of largest |VoI| (ties: lower row-major index first)
            order = sorted(((-abs(voi[y, x]), y * w + x) for y in range(h) for x in range(w)
                            if informative[y, x]))
            expected = {(i % w, i // w) for _, i in order[:b]}
            if chosen != expected:  # float noise may only reorder exact ties
                mags = sorted((abs(voi[y, x]) for x, y in chosen))
                rest = [abs(voi[y, x]) for y in range(h) for x in range(w)
                        if informative[y, x] and (x, y) not in chosen]
                assert not rest or not mags or mags[0] >= max(rest) - 1e-6
            for x, y in chosen:
                sent[sid][y, x] = True
        total += n
    assert sup.cells_sent == total
    assert sum(sup.cells_sent_to.values()) == total


def test_milp_hand_checked_small_case():
    # 1x4 strip, all explored; one way-point explored at x = 0
    occ = np.array([[0, 100, 50, 20]], dtype=np.int16)
    p = Params(n_h=3, sigma=1.0, alpha=10.0, beta=1.0)
    sup = Supporter((1, 4), (0, 0), p, [1], "default", "milp", budget_cells=2)
    sup.observe(obs_cells(occ, [(0, 0), (1, 0), (2, 0), (3, 0)]))
    req = PathRequest(1, 0, 1.0, (3, 0), ((0, 0),))
    msgs, rep = sup.step(0, {1: req}, [1])
    # iota = 1 + 10 exp(-x^2/2); VoI = iota (50 - o):
    # x=0: 11*50 = 550, x=1: (1+10e^-0.5)*(-50) ~ -353, x=2: 0 (o = phi_u), x=3: (1+10e^-4.5)*30 ~ 33
    assert rep.informative == {1: 3} and rep.allocation == {1: 2}
    assert [c for m in msgs for c in m.cells] == [(0, 0, 0), (100, 1, 0)]
    msgs, rep = sup.step(1, {1: req}, [1])
    assert [c for m in msgs for c in m.cells] == [(20, 3, 0)]  # only what is left
    msgs, rep = sup.step(2, {1: req}, [1])
    assert [m.cells for m in msgs] == [()] and rep.informative == {1: 0}
    assert sup.cells_sent == 3


def test_milp_respects_period_t():
    rng = np.random.default_rng(5)
    occ = rng.choice([0, 100], size=(12, 12)).astype(np.int16)
    sup = Supporter((12, 12), (0, 0), Params(n_h=3, T=3), [1], "default", "milp", budget_cells=2)
    send_steps = []
    for step in range(10):
        sup.observe(window(occ, (step, step), 3))
        req = PathRequest(1, step, 1.0, (11, 11), ((step, step),))
        msgs, _ = sup.step(step, {1: req}, [1])
        if any(m.cells for m in msgs):
            send_steps.append(step)
            assert sum(len(m.cells) for m in msgs) <= 2
    assert send_steps == [0, 3, 6, 9]


def test_milp_skips_seekers_without_request():
    occ = np.full((5, 5), 100, dtype=np.int16)
    sup = Supporter((5, 5), (2, 2), Params(n_h=5), [1, 2], "default", "milp", budget_cells=10)
    sup.observe(window(occ, (2, 2), 5))
    msgs, rep = sup.step(0, {2: PathRequest(2, 0, 1.0, (0, 0), ())}, [1, 2])
    assert [(m.seeker, len(m.cells)) for m in msgs] == [(1, 0), (2, 10)]
    assert list(rep.allocation) == [2]
    assert sum(len(m.cells) for m in msgs) == 10


def test_message_numbering_per_seeker():
    """One message per active seeker per step; (step, seq) never repeats for a seeker."""
    rng = np.random.default_rng(11)
    occ = rng.choice([0, 100], size=(10, 10)).astype(np.int16)
    sup = Supporter((10, 10), (0, 0), Params(n_h=3), [1, 2], "default", "milp", budget_cells=3)
    seen = {1: set(), 2: set()}
    nonempty_seqs = {1: [], 2: []}
    for step in range(12):
        sup.observe(window(occ, (step % 10, step % 10), 3))
        reqs = {1: PathRequest(1, step, 1.0, (9, 9), ((step % 10, step % 10),))}
        active = [1, 2] if step < 6 else [2]
        msgs, _ = sup.step(step, reqs, active)
        assert [m.seeker for m in msgs] == active
        for m in msgs:
            assert (m.step, m.seq) not in seen[m.seeker]
            seen[m.seeker].add((m.step, m.seq))
            if m.cells:
                nonempty_seqs[m.seeker].append(m.seq)
    for seqs in nonempty_seqs.values():
        assert seqs == list(range(len(seqs)))  # messages that carry cells: 0, 1, 2, ...


# --- where to fly, through the supporter ------------------------------------


def drive(sup, occ, requests_at, steps):
    """Sense, step, move, as the simulator does; returns the positions flown."""
    world = World(occ)
    for step in range(steps):
        sup.observe(world.sense(0, step, sup.pos, sup.params.n_h).cells())
        sup.step(step, requests_at(step, sup), [1])
        new, ok = world.air_move(sup.pos, sup.next_cell())
        assert ok
        sup.moved(new)
    return sup.trajectory


@pytest.mark.parametrize("policy", ["fi", "milp"])
def test_index0_never_leaves_the_lawnmower_path(policy):
    occ = np.zeros((16, 16), dtype=np.int16)
    sup = Supporter((16, 16), (5, 9), Params(n_h=3), [1], "default", policy, budget_cells=5)

    def far_request(step, s):  # unexplored way-points far from the default path
        return {1: PathRequest(1, step, 1.0, (15, 15), ((8, 8), (14, 14)))}

    cyc = sup.nav.cycle
    traj = drive(sup, occ, far_request, 3 * len(cyc))
    first = next(i for i, c in enumerate(traj) if c in sup.nav.waypoints)
    assert first <= 16
    k = cyc.index(traj[first])
    assert traj[first:] == [cyc[(k + i) % len(cyc)] for i in range(len(traj) - first)]


def test_index1_explores_unexplored_waypoints_then_defaults():
    occ = np.zeros((16, 16), dtype=np.int16)
    sup = Supporter((16, 16), (1, 1), Params(n_h=3), [1], "utility", "milp", budget_cells=5)
    target = (12, 13)

    def req(step, s):
        return {1: PathRequest(1, step, 1.0, (15, 15), ((10, 1), target))}

    known_at = {}

    def req_and_watch(step, s):
        for c in ((10, 1), target):
            if s.known[c[1], c[0]]:
                known_at.setdefault(c, step)
        return req(step, s)

    traj = drive(sup, occ, req_and_watch, 30)
    # eq. (10): q_v first, on an optimal supporter path, until it is explored
    planned = exploration_path((1, 1), ((10, 1), target))
    assert traj[1:12] == planned[:11]
    assert known_at[target] == 11  # (11, 12): the 3x3 window reaches q_v
    assert known_at[target] < known_at[(10, 1)]  # ... and only then q_1
    # once both are explored, chi* is empty: eq. (11) falls back to the default path
    assert sup.nav.mode == "default"


def test_all_waypoints_explored_means_default():
    occ = np.zeros((16, 16), dtype=np.int16)
    sup = Supporter((16, 16), (8, 8), Params(n_h=7), [1], "utility", "milp", budget_cells=5)
    sup.observe(window(occ, (8, 8), 7))
    # every way-point inside the supporter's explored window: chi (eq. 8) is empty
    req = PathRequest(1, 0, 1.0, (15, 15), ((6, 6), (10, 11)))
    _, rep = sup.step(0, {1: req}, [1])
    assert rep.chi_star_seeker is None and rep.mode == "default"
    req = PathRequest(1, 1, 1.0, (15, 15), ((6, 6), (15, 15)))
    _, rep = sup.step(1, {1: req}, [1])
    assert rep.chi_star_seeker == 1 and rep.mode == "explore"
    assert sup.nav.queue[-1] == (15, 15)  # chi = ((15, 15),): only the unexplored one
