"""How much to send: the supporter's bandwidth allocation MILP (Section III-E).

Pure code: no sockets, clocks or files. The solver is HiGHS (``highspy``); one
silent ``Highs`` instance is kept per thread and reused across calls.
"""
from __future__ import annotations

import math
import threading
from collections.abc import Sequence

import highspy
import numpy as np

__all__ = ["allocate_bandwidth"]

_TOL = 1e-9
_EXACT_LIMIT = 2.0**53  # every integer below this is a float64 exactly

_local = threading.local()


def _solver() -> highspy._Highs:
    # The core class, not ``highspy.Highs``: the wrapper's constructor prints the
    # HiGHS banner before output_flag can be switched off.
    h = getattr(_local, "highs", None)
    if h is None:
        h = highspy._Highs()
        h.setOptionValue("output_flag", False)
        h.setOptionValue("mip_rel_gap", 0.0)
        h.setOptionValue("mip_abs_gap", 0.0)
        h.setOptionValue("threads", 1)
        _local.highs = h
    return h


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
    """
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
    b_real = float(budget_cells)
    if not math.isfinite(b_real):
        raise ValueError(f"budget_cells must be finite, got {budget_cells!r}")
    if b_real < 0:
        raise ValueError(f"budget_cells must be >= 0, got {budget_cells!r}")
    if r == 0:
        return []
    budget = math.floor(b_real + _TOL)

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

    h = _solver()
    h.clearModel()
    status = h.passModel(
        r, 1, r, int(highspy.MatrixFormat.kRowwise), int(highspy.ObjSense.kMaximize), 0.0,
        cost, lo, d,
        np.array([-highspy.kHighsInf]), np.array([float(cap)]),
        np.zeros(1, dtype=np.int32), np.arange(r, dtype=np.int32), np.ones(r),
        np.full(r, int(highspy.HighsVarType.kInteger), dtype=np.int32),
    )
    if status != highspy.HighsStatus.kOk:
        raise RuntimeError(f"HiGHS rejected the allocation model: {status}")
    h.run()
    model_status = h.getModelStatus()
    if model_status != highspy.HighsModelStatus.kOptimal:
        raise RuntimeError(f"HiGHS did not solve the allocation: {h.modelStatusToString(model_status)}")
    x = np.asarray(h.getSolution().col_value, dtype=float)
    b = np.round(x)
    _check_canonical(b, x, cost, lo, d, cap)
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
