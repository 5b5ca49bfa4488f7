"""How much to send: the supporter's bandwidth allocation MILP (Section III-E).

Pure code: no sockets, clocks or files. The solver is HiGHS (``highspy``); one
silent ``Highs`` instance and one model are kept per thread: a call changes the
model's costs, bounds and coefficients instead of building a new one.
"""
from __future__ import annotations

import math
import threading
from collections.abc import Sequence

import highspy
import numpy as np

__all__ = ["allocate_bandwidth", "allocate_bits"]

_TOL = 1e-9
_EXACT_LIMIT = 2.0**53  # every integer below this is a float64 exactly

_local = threading.local()


class _Model:
    """The allocation MILP, built once per thread and then only edited (costs, bounds, coefficients).

    Columns ``b_0 .. b_{n-1}`` are integer; the model only ever grows to the
    largest seeker count seen, columns beyond this call's ``r`` are fixed to 0
    with cost 0. Row 0 is the budget ``sum_i w_i b_i <= cap`` (``w_i`` = 1 cell,
    or the bits of a cell); row 1 is the objective floor ``sum_i e_i b_i >= v``
    and row 2 the count floor ``sum_i b_i >= s`` of the bit-costed stages,
    free (-inf, inf) otherwise.
    """

    def __init__(self) -> None:
        # The core class, not ``highspy.Highs``: the wrapper's constructor prints the
        # HiGHS banner before output_flag can be switched off.
        h = highspy._Highs()
        h.setOptionValue("output_flag", False)
        h.setOptionValue("mip_rel_gap", 0.0)
        h.setOptionValue("mip_abs_gap", 0.0)
        h.setOptionValue("threads", 1)
        h.changeObjectiveSense(highspy.ObjSense.kMaximize)
        inf = highspy.kHighsInf
        h.addRows(3, np.full(3, -inf), np.full(3, inf), 0, np.zeros(0, dtype=np.int32),
                  np.zeros(0, dtype=np.int32), np.zeros(0))
        self.h = h
        self.n = 0
        self.coef = [np.zeros(0), np.zeros(0), np.zeros(0)]  # rows 0-2 as HiGHS holds them

    def _grow(self, r: int) -> None:
        k = r - self.n
        if k <= 0:
            return
        h = self.h
        starts = np.arange(k, dtype=np.int32)
        # each new column: coefficient 1 in row 0 (a cell) and in row 2 (the count)
        status = h.addCols(k, np.zeros(k), np.zeros(k), np.zeros(k), 2 * k, 2 * starts,
                           np.tile(np.array([0, 2], dtype=np.int32), k), np.ones(2 * k))
        if status != highspy.HighsStatus.kOk:
            raise RuntimeError(f"HiGHS rejected the allocation columns: {status}")
        idx = np.arange(self.n, r, dtype=np.int32)
        h.changeColsIntegrality(k, idx, np.full(k, int(highspy.HighsVarType.kInteger), dtype=np.uint8))
        self.coef = [np.concatenate([self.coef[0], np.ones(k)]), np.concatenate([self.coef[1], np.zeros(k)]),
                     np.concatenate([self.coef[2], np.ones(k)])]
        self.n = r

    def _set_row(self, row: int, values: np.ndarray) -> None:
        have = self.coef[row]
        for j in np.flatnonzero(have != values).tolist():
            self.h.changeCoeff(row, j, float(values[j]))
        self.coef[row] = values.copy()

    def solve(self, cost: np.ndarray, lo: np.ndarray, up: np.ndarray, weights: np.ndarray, cap: float,
              floor_coef: np.ndarray | None = None, floor: float | None = None,
              count: float | None = None) -> np.ndarray:
        """Maximise cost.b over lo <= b <= up integer, weights.b <= cap (floor_coef.b >= floor, sum b >= count)."""
        r = cost.shape[0]
        self._grow(r)
        n, h, inf = self.n, self.h, highspy.kHighsInf
        pad = n - r
        idx = np.arange(n, dtype=np.int32)
        h.changeColsCost(n, idx, np.concatenate([cost, np.zeros(pad)]))
        h.changeColsBounds(n, idx, np.concatenate([lo, np.zeros(pad)]), np.concatenate([up, np.zeros(pad)]))
        self._set_row(0, np.concatenate([weights, np.zeros(pad)]))
        h.changeRowBounds(0, -inf, float(cap))
        if floor_coef is None:
            h.changeRowBounds(1, -inf, inf)
        else:
            self._set_row(1, np.concatenate([floor_coef, np.zeros(pad)]))
            h.changeRowBounds(1, float(floor), inf)
        h.changeRowBounds(2, -inf if count is None else float(count), inf)
        h.run()
        model_status = h.getModelStatus()
        if model_status != highspy.HighsModelStatus.kOptimal:
            raise RuntimeError(f"HiGHS did not solve the allocation: {h.modelStatusToString(model_status)}")
        return np.asarray(h.getSolution().col_value, dtype=float)[:r]


def _model() -> _Model:
    m = getattr(_local, "model", None)
    if m is None:
        m = _local.model = _Model()
    return m


def _as_vector(name: str, values, r: int | None) -> np.ndarray:
    arr = np.asarray(values, dtype=float)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be a 1-D sequence, got shape {arr.shape}")
    if r is not None and arr.shape[0] != r:
        raise ValueError(f"{name} has {arr.shape[0]} entries but epsilons has {r}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf: {arr.tolist()}")
    if np.any(arr < 0):
        raise ValueError(f"{name} contains negative values: {arr.tolist()}")
    return arr


def _lower_bounds(min_cells: np.ndarray, d: np.ndarray, budget: int) -> np.ndarray:
    lo = np.minimum(np.ceil(min_cells - _TOL), d)
    if lo.sum() > budget:
        lo = np.minimum(np.floor(min_cells + _TOL), d)
        if lo.sum() > budget:
            raise ValueError(
                f"minimum allocations sum to {int(lo.sum())} cells (floored, clipped to "
                f"|D|), above the budget of {budget} cells"
            )
    return lo


def allocate_bandwidth(
    epsilons: Sequence[float] | np.ndarray,
    informative_counts: Sequence[int] | np.ndarray,
    budget_cells: float,
    min_cells: float | Sequence[float] | np.ndarray,
) -> list[int]:
    """Cells to send to each active seeker this period: the MILP of eq. (15).

    maximize  sum_i e_i b_i   s.t.  sum_i b_i <= B,  lo_i <= b_i <= d_i,  b_i integer,

    with ``e = epsilons`` (eq. 6, in [0, 1]), ``d = informative_counts``
    (|D^s|), ``B = floor(budget_cells)`` and ``lo_i = ceil(min_cells[i])``
    clipped to ``d_i`` (the paper's b_min = eps^s B / |R| is real-valued; a
    seeker cannot be given more cells than it has informative ones). If the
    ceil'ed bounds exceed B (rounding only), floors are used; if those still do,
    ValueError. ``min_cells`` may be a scalar. Returns plain ``int``s.

    Among optimal allocations the result is the canonical one: largest total
    sum b, then the lexicographically largest b (cells to lower seeker index
    first). HiGHS finds it in one solve of an integer-scaled composite
    objective; the argument that this is exact:

    1. Unit costs and box bounds (a totally unimodular system): b is optimal for
       weights w >= 0 iff no pair has w_i > w_j, b_i < d_i, b_j > lo_j, and
       sum b = B whenever some b_i < d_i has w_i > 0 (complementary slackness
       with the budget row's dual). These conditions depend only on the order
       of the weights and on which are zero, so replacing e by integer ranks
       k_i (0 for e_i = 0, then 1, 2, ... over the distinct positive values,
       ties by exact float equality) keeps the set of optimal b unchanged.
    2. Composite cost c_i = M k_i + (r - i), M = r C + 1, C = min(B, sum d)
       >= sum b. For integer feasible b, b': if k.b > k.b' then k.b >= k.b' + 1,
       while the tie part sum (r - i) b_i lies in [0, r C], so c.b - c.b' >=
       M - r C > 0. Hence every composite optimum is a rank (= paper) optimum.
    3. The c_i are distinct and positive, so the composite optimum is unique:
       fill by descending (rank, -index) up to d_i or the budget. That has the
       largest possible sum b and, within each tie class, lower indices first,
       i.e. the canonical optimum.
    All costs and objective values are integers below 2**53, so exact in
    floats; the returned b is checked against the condition in (1) for c.

    Per-seeker bit costs (a budget in bits): :func:`allocate_bits`.
    """
    e, d, m = _check_inputs(epsilons, informative_counts, min_cells)
    r = e.shape[0]
    budget = _whole_budget("budget_cells", budget_cells)
    if r == 0:
        return []

    lo = _lower_bounds(m, d, budget)
    cap = int(min(budget, d.sum()))
    if cap <= lo.sum():  # b = lo is the only feasible allocation
        return [int(v) for v in lo]

    positive = np.unique(e[e > 0])
    rank = np.searchsorted(positive, e, side="left") + (e > 0)  # 0 iff e == 0
    big_m = r * cap + 1
    cost = big_m * rank.astype(float) + np.arange(r, 0, -1, dtype=float)
    if float(rank.max()) * big_m * cap + r * cap >= _EXACT_LIMIT:
        raise ValueError(f"allocation too large to solve exactly: r={r}, capacity {cap} cells")

    x = _model().solve(cost, lo, d, np.ones(r), float(cap))
    b = np.round(x)
    _check_canonical(b, x, cost, lo, d, cap)
    return [int(v) for v in b]


def _whole_budget(name: str, value) -> int:
    """A budget as a whole number: finite, >= 0, rounded down (within HiGHS's tolerance)."""
    b = float(value)
    if not math.isfinite(b):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if b < 0:
        raise ValueError(f"{name} must be >= 0, got {value!r}")
    return math.floor(b + _TOL)


def _check_inputs(epsilons, informative_counts, min_cells) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    e = _as_vector("epsilons", epsilons, None)
    r = e.shape[0]
    if np.any(e > 1):
        raise ValueError(f"epsilons must lie in [0, 1], got {e.tolist()}")
    d = _as_vector("informative_counts", informative_counts, r)
    if np.any(d != np.round(d)):
        raise ValueError(f"informative_counts must be integers, got {d.tolist()}")
    if np.ndim(min_cells) == 0:
        m = _as_vector("min_cells", np.full(r, float(min_cells)), r)
    else:
        m = _as_vector("min_cells", min_cells, r)
    return e, d, m


def allocate_bits(
    epsilons: Sequence[float] | np.ndarray,
    informative_counts: Sequence[int] | np.ndarray,
    cell_bits: Sequence[int] | np.ndarray,
    budget_bits: float,
    min_cells: float | Sequence[float] | np.ndarray,
) -> list[int]:
    """Cells to send to each active seeker when their cells cost different bits: eq. (15) in bits.

    maximize  sum_i e_i b_i   s.t.  sum_i w_i b_i <= B,  lo_i <= b_i <= d_i,  b_i integer,

    with ``w = cell_bits`` (positive integers: the bits one cell costs seeker
    i under its encoding), ``B = floor(budget_bits)`` and ``e``, ``d``,
    ``lo`` as in :func:`allocate_bandwidth` (``lo`` in cells; if the ceil'ed
    bounds cost more than B bits, floors; if those still do, ValueError).

    Equal ``w`` is :func:`allocate_bandwidth` with ``floor(B / w)`` cells,
    exactly. Otherwise the system is a knapsack, not totally unimodular, and
    the canonical optimum (the largest e.b, then the largest sum b, then the
    lexicographically largest b) is found on the same kept HiGHS model in
    stages: max e.b; max sum b with e.b held at its optimum; then each b_i in
    turn at its largest with the earlier ones fixed. Objective values within
    HiGHS's feasibility tolerance (1e-7) of the optimum count as ties.
    """
    e, d, m = _check_inputs(epsilons, informative_counts, min_cells)
    r = e.shape[0]
    w = _as_vector("cell_bits", cell_bits, r)
    if np.any(w != np.round(w)) or np.any(w < 1):
        raise ValueError(f"cell_bits must be positive integers, got {w.tolist()}")
    budget = _whole_budget("budget_bits", budget_bits)
    if r == 0:
        return []
    if np.all(w == w[0]):
        return allocate_bandwidth(e, d, budget // int(w[0]), m)
    lo = np.minimum(np.ceil(m - _TOL), d)
    if float(w @ lo) > budget:
        lo = np.minimum(np.floor(m + _TOL), d)
        if float(w @ lo) > budget:
            raise ValueError(f"minimum allocations cost {int(w @ lo)} bits (floored, clipped to |D|), "
                             f"above the budget of {budget} bits")
    if float(w @ d) * float(w.max()) >= _EXACT_LIMIT or float(d.sum()) * r >= _EXACT_LIMIT:
        raise ValueError(f"allocation too large to solve exactly: r={r}, budget {budget} bits")
    model = _model()
    up = d.copy()
    x = model.solve(e, lo, up, w, float(budget))
    b = np.round(x)
    best = float(e @ b)
    floor = best - 1e-9 * max(1.0, best)
    x = model.solve(np.ones(r), lo, up, w, float(budget), e, floor)
    b = np.round(x)
    total = float(b.sum())
    # lexicographically largest b among those: fix b_0, b_1, ... one at a time at their largest
    fixed_lo, fixed_up = lo.copy(), up.copy()
    for i in range(r - 1):
        if fixed_lo[i] == fixed_up[i]:
            continue
        cost = np.zeros(r)
        cost[i] = 1.0
        x = model.solve(cost, fixed_lo, fixed_up, w, float(budget), e, floor, total)
        bi = round(float(x[i]))
        fixed_lo[i] = fixed_up[i] = bi
    x = model.solve(np.ones(r), fixed_lo, fixed_up, w, float(budget), e, floor, total)
    b = np.round(x)
    if not (np.all(np.abs(x - b) <= 1e-6) and np.all(b >= lo) and np.all(b <= d) and float(w @ b) <= budget
            and float(e @ b) >= best - 1e-6 * max(1.0, best) and b.sum() == total):
        raise RuntimeError(f"HiGHS returned an inconsistent bit allocation {x.tolist()}")
    return [int(v) for v in b]


def _check_canonical(b, x, cost, lo, d, cap) -> None:
    """Exact optimality certificate for the composite objective (step 1 above)."""
    ok = (
        np.all(np.abs(x - b) <= 1e-6)
        and np.all(b >= lo)
        and np.all(b <= d)
        and b.sum() == cap
    )
    if ok:  # no improving exchange: grow i, shrink j != i, with c_i > c_j
        better = (cost[:, None] > cost[None, :]) & (b < d)[:, None] & (b > lo)[None, :]
        ok = not better.any()
    if not ok:
        raise RuntimeError(f"HiGHS returned a non-optimal allocation {x.tolist()}")
