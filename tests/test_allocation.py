"""Bandwidth allocation (eq. 15) against exhaustive search and a greedy oracle, on real HiGHS."""
from __future__ import annotations

import itertools
import math
import threading
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.allocation import allocate_bandwidth


def oracle_lower_bounds(min_cells, d, budget):
    lo = [min(math.ceil(m - 1e-9), di) for m, di in zip(min_cells, d)]
    if sum(lo) > budget:
        lo = [min(math.floor(m + 1e-9), di) for m, di in zip(min_cells, d)]
    return lo


def exhaustive(e, d, budget, min_cells):
    """Canonical optimum by enumeration, with exact rational objective values.

    Returns None when no allocation satisfies the lower bounds.
    """
    lo = oracle_lower_bounds(min_cells, d, budget)
    weights = [Fraction(x) for x in e]
    best_key, best = None, None
    for b in itertools.product(*(range(l, di + 1) for l, di in zip(lo, d))):
        if sum(b) > budget:
            continue
        key = (sum(w * bi for w, bi in zip(weights, b)), sum(b), b)
        if best_key is None or key > best_key:
            best_key, best = key, list(b)
    return best


def exact_objective(e, b):
    return sum(Fraction(x) * bi for x, bi in zip(e, b))


# Few distinct values, so that ties (the hard part) are frequent.
eps_values = st.one_of(
    st.sampled_from([0.0, 0.1, 0.2, 0.25, 0.3, 0.5, 1.0]),
    st.floats(0.0, 1.0, allow_nan=False),
)
min_values = st.one_of(
    st.sampled_from([0.0, 0.5, 1.0, 4.0 / 3.0, 2.0]),
    st.floats(0.0, 4.0, allow_nan=False),
)


@st.composite
def small_instances(draw):
    r = draw(st.integers(0, 4))
    e = draw(st.lists(eps_values, min_size=r, max_size=r))
    d = draw(st.lists(st.integers(0, 8), min_size=r, max_size=r))
    budget = draw(st.integers(0, 12))
    if draw(st.booleans()):
        m = draw(min_values)
        min_cells = m
        mins = [m] * r
    else:
        mins = draw(st.lists(min_values, min_size=r, max_size=r))
        min_cells = mins
    return e, d, budget, min_cells, mins


@settings(max_examples=400, deadline=None)
@given(small_instances())
def test_matches_exhaustive_canonical_optimum(inst):
    e, d, budget, min_cells, mins = inst
    expected = exhaustive(e, d, budget, mins)
    if expected is None:
        with pytest.raises(ValueError, match="budget"):
            allocate_bandwidth(e, d, budget, min_cells)
        return
    got = allocate_bandwidth(e, d, budget, min_cells)
    lo = oracle_lower_bounds(mins, d, budget)
    assert all(type(v) is int for v in got)
    assert sum(got) <= budget
    assert all(l <= g <= di for l, g, di in zip(lo, got, d))
    assert exact_objective(e, got) == exact_objective(e, expected)
    assert got == expected


def greedy(e, d, budget, lo):
    b = list(lo)
    left = budget - sum(lo)
    for i in sorted(range(len(e)), key=lambda i: (-e[i], i)):
        take = min(d[i] - b[i], left)
        b[i] += take
        left -= take
    return b


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_large_instances_match_greedy(data):
    """Numerics at scale (composite costs up to ~1e9): still the canonical optimum."""
    r = data.draw(st.integers(1, 20))
    e = data.draw(st.lists(eps_values, min_size=r, max_size=r))
    d = data.draw(st.lists(st.integers(0, 5000), min_size=r, max_size=r))
    budget = data.draw(st.integers(0, 40000))
    lo = [0] * r
    assert allocate_bandwidth(e, d, budget, 0) == greedy(e, d, budget, lo)


def test_hand_checked():
    # Highest epsilon first, up to its informative cells, then the next.
    assert allocate_bandwidth([0.5, 0.2, 0.9], [10, 10, 10], 15, 0) == [5, 0, 10]
    # Equal epsilons: lower seeker index first.
    assert allocate_bandwidth([0.5, 0.5, 0.5], [10, 10, 10], 15, 0) == [10, 5, 0]
    # All-zero epsilons: the objective is flat, still use the budget.
    assert allocate_bandwidth([0.0, 0.0], [3, 4], 5, 0) == [3, 2]
    # Zero epsilon still gets what the positive ones leave.
    assert allocate_bandwidth([0.0, 0.7], [6, 2], 5, 0) == [3, 2]
    # b_min = eps B / |R| style lower bounds, ceil'ed: 2.5 -> 3.
    assert allocate_bandwidth([0.1, 0.9], [10, 10], 8, 2.5) == [3, 5]
    # Budget larger than all informative cells.
    assert allocate_bandwidth([0.4, 0.6], [2, 3], 100, 0) == [2, 3]
    # Float budget: floor(7.9) = 7 cells.
    assert allocate_bandwidth([0.4, 0.6], [9, 9], 7.9, 0) == [0, 7]


def test_lower_bound_clipped_to_informative_count():
    # lo_0 = min(ceil(3), 2) = 2: without clipping the model would be infeasible.
    assert allocate_bandwidth([0.1, 0.9], [2, 10], 8, [3, 0]) == [2, 6]
    assert allocate_bandwidth([0.1, 0.9], [0, 10], 8, [3, 0]) == [0, 8]


def test_floor_fallback_and_tolerance():
    # ceil(4/3) = 2 each sums to 6 > 4: floor to 1 each, the spare cell to seeker 0.
    assert allocate_bandwidth([0.3, 0.3, 0.3], [4, 4, 4], 4, 4 / 3) == [2, 1, 1]
    # 1e-9 tolerance: 2 + 1e-10 is 2 cells, not 3 (so seeker 1 keeps the rest).
    assert allocate_bandwidth([0.1, 0.9], [10, 10], 8, [2 + 1e-10, 0]) == [2, 6]
    # Floors that still exceed the budget are an error naming the sums.
    with pytest.raises(ValueError, match="above the budget of 3"):
        allocate_bandwidth([0.5, 0.5], [5, 5], 3, 2)


def test_edge_inputs():
    assert allocate_bandwidth([], [], 10, []) == []
    assert allocate_bandwidth([], [], 10, 0.5) == []
    assert allocate_bandwidth([0.3, 0.9], [4, 4], 0, 0) == [0, 0]
    assert allocate_bandwidth([0.3, 0.9], [4, 4], 0, [0.5, 0.2]) == [0, 0]
    assert allocate_bandwidth([0.3, 0.9], [0, 0], 10, 0) == [0, 0]
    got = allocate_bandwidth(np.array([0.3, 0.9]), np.array([4, 4], dtype=np.int64), np.int64(5), np.float64(1.0))
    assert got == [1, 4] and all(type(v) is int for v in got)
    assert allocate_bandwidth((0.3, 0.9), (4.0, 4.0), 5, (1, 1)) == [1, 4]


@pytest.mark.parametrize(
    "args, match",
    [
        (([0.5, 0.5], [3], 5, 0), "informative_counts has 1 entries"),
        (([0.5, 0.5], [3, 3], 5, [0]), "min_cells has 1 entries"),
        (([-0.1, 0.5], [3, 3], 5, 0), "epsilons contains negative"),
        (([1.5, 0.5], [3, 3], 5, 0), r"epsilons must lie in \[0, 1\]"),
        (([float("nan"), 0.5], [3, 3], 5, 0), "epsilons contains NaN"),
        (([float("inf"), 0.5], [3, 3], 5, 0), "epsilons contains NaN or inf"),
        (([0.5, 0.5], [-3, 3], 5, 0), "informative_counts contains negative"),
        (([0.5, 0.5], [3, float("inf")], 5, 0), "informative_counts contains NaN or inf"),
        (([0.5, 0.5], [3, 2.5], 5, 0), "informative_counts must be integers"),
        (([0.5, 0.5], [3, 3], 5, -1), "min_cells contains negative"),
        (([0.5, 0.5], [3, 3], 5, [0, float("nan")]), "min_cells contains NaN"),
        (([0.5, 0.5], [3, 3], -1, 0), "budget_cells must be >= 0"),
        (([0.5, 0.5], [3, 3], float("nan"), 0), "budget_cells must be finite"),
        (([0.5, 0.5], [3, 3], float("inf"), 0), "budget_cells must be finite"),
        (([0.5, 0.5], [3, 3], 1, 1), "above the budget of 1"),
        (([[0.5]], [3], 1, 0), "1-D"),
    ],
)
def test_value_errors(args, match):
    with pytest.raises(ValueError, match=match):
        allocate_bandwidth(*args)


def test_silent_and_thread_safe(capfd):
    rng = np.random.default_rng(7)
    cases = []
    for _ in range(40):
        r = int(rng.integers(1, 8))
        e = rng.choice([0.0, 0.2, 0.5, 0.9], r).tolist()
        d = rng.integers(0, 30, r).tolist()
        budget = int(rng.integers(0, 100))
        cases.append((e, d, budget))
    expected = [greedy(e, d, b, [0] * len(e)) for e, d, b in cases]
    results = {}

    def worker(k):
        results[k] = [allocate_bandwidth(e, d, b, 0) for e, d, b in cases]

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(results[k] == expected for k in range(4))
    out, err = capfd.readouterr()
    assert out == "" and err == ""


def test_refuses_instances_beyond_exact_float_range():
    # Composite costs ~ r * C per rank step; objective values must stay below 2**53.
    with pytest.raises(ValueError, match="too large to solve exactly"):
        allocate_bandwidth([0.5, 0.9] * 10, [10**9] * 20, 10**8, 0)


# -- one kept model (issue 12) -------------------------------------------------
def fill(e, d, budget, mins):
    """The closed-form canonical optimum: the lower bounds, then fill by (-e, index) up to d."""
    return greedy(e, d, budget, oracle_lower_bounds(mins, d, budget))


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 12), st.integers(0, 2**32 - 1)), min_size=1, max_size=25))
def test_one_model_across_calls_matches_the_fill(calls):
    """Sequences of calls with growing and shrinking seeker counts edit one HiGHS model, never
    rebuild it, and every answer equals the closed-form fill (an oracle, not the implementation)."""
    from services.core import allocation

    model = allocation._model()
    highs = model.h
    for r, seed in calls:
        rng = np.random.default_rng(seed)
        e = rng.choice([0.0, 0.1, 0.25, 0.5, 0.9, 1.0], r).tolist()
        d = rng.integers(0, 40, r).tolist()
        budget = int(rng.integers(0, 120))
        mins = (rng.random(r) * 3 * (rng.random() < 0.5)).tolist()
        if sum(oracle_lower_bounds(mins, d, budget)) > budget:
            continue
        assert allocate_bandwidth(e, d, budget, mins) == fill(e, d, budget, mins)
    assert allocation._model() is model and model.h is highs  # the same solver and model throughout
    assert highs.getNumCol() == model.n  # grown to the most seekers this thread saw, never rebuilt
    assert highs.getNumRow() == 3


def exhaustive_bits(e, d, w, budget, mins):
    lo = [min(math.ceil(m - 1e-9), di) for m, di in zip(mins, d)]
    if sum(wi * li for wi, li in zip(w, lo)) > budget:
        lo = [min(math.floor(m + 1e-9), di) for m, di in zip(mins, d)]
    weights = [Fraction(x) for x in e]
    best_key, best = None, None
    for b in itertools.product(*(range(l, di + 1) for l, di in zip(lo, d))):
        if sum(wi * bi for wi, bi in zip(w, b)) > budget:
            continue
        key = (sum(x * bi for x, bi in zip(weights, b)), sum(b), b)
        if best_key is None or key > best_key:
            best_key, best = key, list(b)
    return best


@st.composite
def bit_instances(draw):
    r = draw(st.integers(0, 4))
    e = draw(st.lists(st.sampled_from([0.0, 0.1, 0.2, 0.25, 0.3, 0.5, 1.0]), min_size=r, max_size=r))
    d = draw(st.lists(st.integers(0, 6), min_size=r, max_size=r))
    w = draw(st.lists(st.sampled_from([1, 2, 3, 5, 17, 24]), min_size=r, max_size=r))
    budget = draw(st.integers(0, 60))
    mins = draw(st.lists(st.sampled_from([0.0, 0.5, 1.0, 2.0]), min_size=r, max_size=r))
    return e, d, w, budget, mins


@settings(max_examples=300, deadline=None)
@given(bit_instances())
def test_bit_costs_match_exhaustive_canonical_optimum(inst):
    from services.core.allocation import allocate_bits

    e, d, w, budget, mins = inst
    expected = exhaustive_bits(e, d, w, budget, mins)
    if expected is None:
        with pytest.raises(ValueError, match="budget"):
            allocate_bits(e, d, w, budget, mins)
        return
    got = allocate_bits(e, d, w, budget, mins)
    assert all(type(v) is int for v in got)
    assert sum(wi * g for wi, g in zip(w, got)) <= budget
    assert got == expected


def test_bit_costs_hand_checked_and_equal_costs():
    from services.core.allocation import allocate_bits

    # 17 bits a cell for seeker 0, 34 for seeker 1; 68 bits: eps 0.5*4 = 2.0 beats 0.9*2 = 1.8
    assert allocate_bits([0.5, 0.9], [10, 10], [17, 34], 68, 0) == [4, 0]
    # ... but 0.6 per cell at twice the price loses to 0.5: 0.5 * 2 = 1.0 > 0.6
    assert allocate_bits([0.5, 0.6], [2, 10], [17, 34], 68, 0) == [2, 1]
    # equal costs are allocate_bandwidth with floor(B / w) cells
    rng = np.random.default_rng(1)
    for _ in range(50):
        r = int(rng.integers(1, 6))
        e, d = rng.choice([0.0, 0.3, 0.5, 1.0], r).tolist(), rng.integers(0, 20, r).tolist()
        bits, wbits = int(rng.integers(0, 500)), int(rng.integers(1, 30))
        assert allocate_bits(e, d, [wbits] * r, bits, 0) == allocate_bandwidth(e, d, bits // wbits, 0)
    with pytest.raises(ValueError, match="cell_bits must be positive integers"):
        allocate_bits([0.5], [3], [0], 10, 0)
    with pytest.raises(ValueError, match="cell_bits has 1 entries"):
        allocate_bits([0.5, 0.5], [3, 3], [2], 10, 0)
    with pytest.raises(ValueError, match="above the budget of 10 bits"):
        allocate_bits([0.5, 0.5], [3, 3], [4, 5], 10, 2)
    with pytest.raises(ValueError, match="budget_bits must be >= 0"):
        allocate_bits([0.5], [3], [4], -1, 0)
    assert allocate_bits([], [], [], 10, 0) == []


def test_public_import_keeps_its_signature():
    import inspect

    import services.allocation

    params = list(inspect.signature(services.allocation.allocate_bandwidth).parameters)
    assert params == ["epsilons", "informative_counts", "budget_cells", "min_cells"]
    assert services.allocation.allocate_bits is not None
