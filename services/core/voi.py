"""What to send: the supporter's per-seeker information map (Section III-D).

Pure numpy. Grids are indexed ``[y, x]`` with shape ``(H, W)`` and row 0 the
bottom row; cells are 0-indexed ``(x, y)`` tuples. ``known`` is the supporter's
explored set M^h_e, ``occ`` its observed occupancy (valid where known), and
``sent`` a seeker's data-transfer set X^s_T (the cells transmitted so far).
"""
from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

Cell = tuple[int, int]

WEIGHT_ORDERS = ("increasing", "decreasing")

__all__ = [
    "WEIGHT_ORDERS",
    "explored_waypoints",
    "informative_mask",
    "region_of_interest",
    "select_cells",
    "transfer_map",
    "value_of_information",
]


def transfer_map(sent: np.ndarray, occ: np.ndarray, phi_u: float) -> np.ndarray:
    """Data-transfer map T^s of eq. (12): ``o_p`` on sent cells, ``phi_u`` elsewhere."""
    sent = np.asarray(sent, dtype=bool)
    occ = np.asarray(occ)
    if sent.shape != occ.shape:
        raise ValueError(f"sent has shape {sent.shape} but occ has {occ.shape}")
    out = np.full(occ.shape, float(phi_u))
    np.copyto(out, occ, casting="unsafe", where=sent)  # = np.where(sent, occ, phi_u), one pass
    return out


def explored_waypoints(waypoints: Iterable[Cell], known: np.ndarray) -> list[Cell]:
    """Upsilon^s = rho(pi_hat^s, m) ∩ M^h_e (Section III-D), in the seeker's order.

    Way-points outside the grid are dropped with the unexplored ones.
    """
    known = np.asarray(known, dtype=bool)
    h, w = known.shape
    return [
        (int(x), int(y))
        for x, y in waypoints
        if 0 <= x < w and 0 <= y < h and known[y, x]
    ]


def region_of_interest(
    shape: tuple[int, int],
    waypoints: Sequence[Cell] | np.ndarray,
    alpha: float,
    beta: float,
    sigma: float,
    weight_order: str = "increasing",
) -> np.ndarray:
    """RoI map iota^s of eq. (13), shape ``(H, W)``.

    iota_p = beta + sum_k alpha_k exp(-||p - q_k||^2 / (2 sigma^2)) over the
    way-points q_1..q_K (seeker first). ``weight_order="increasing"`` gives
    alpha_k = alpha k, as eq. (13)'s text defines it; ``"decreasing"`` gives
    alpha_k = alpha (K - k + 1), the paper's stated intent ("more weight to the
    first way-point"). The paper is inconsistent, so both are offered.

    The Gaussian factorises over the axes, so the sum is the exact product
    ``Gy^T diag(alpha) Gx`` of an (H x K) and a (K x W) matrix.
    """
    h, w = (int(v) for v in shape)
    if weight_order not in WEIGHT_ORDERS:
        raise ValueError(f"weight_order must be one of {WEIGHT_ORDERS}, got {weight_order!r}")
    if not sigma > 0:
        raise ValueError(f"sigma must be > 0, got {sigma!r}")
    q = np.asarray(waypoints, dtype=float).reshape(-1, 2)
    k = q.shape[0]
    roi = np.full((h, w), float(beta))
    if k == 0:
        return roi
    order = np.arange(1, k + 1, dtype=float)
    weights = float(alpha) * (order if weight_order == "increasing" else order[::-1])
    inv = -1.0 / (2.0 * float(sigma) ** 2)
    gx = np.exp(inv * (np.arange(w, dtype=float)[None, :] - q[:, 0:1]) ** 2)  # (K, W)
    gy = np.exp(inv * (np.arange(h, dtype=float)[None, :] - q[:, 1:2]) ** 2)  # (K, H)
    roi += (gy.T * weights) @ gx
    return roi


def value_of_information(
    roi: np.ndarray, transfer_prev: np.ndarray, occ: np.ndarray, known: np.ndarray
) -> np.ndarray:
    """Information map VoI^s of eq. (14): ``iota_p (T^s_p(t-1) - o_p)``.

    Only on the supporter's explored cells; elsewhere it has no ``o_p`` and the
    value is 0.
    """
    known = np.asarray(known, dtype=bool)
    occ = np.asarray(occ)
    if not (np.shape(roi) == np.shape(transfer_prev) == occ.shape == known.shape):
        raise ValueError(
            f"shapes differ: roi {np.shape(roi)}, transfer_prev {np.shape(transfer_prev)}, "
            f"occ {occ.shape}, known {known.shape}"
        )
    # Two in-place passes, no full-size temporaries: the same float64 products as
    # np.where(known, roi * (transfer_prev - occ), 0.0).
    out = np.zeros(known.shape)
    np.subtract(np.asarray(transfer_prev, dtype=float), occ, out=out, where=known, casting="unsafe")
    np.multiply(out, np.asarray(roi, dtype=float), out=out, where=known)
    return out


def informative_mask(voi: np.ndarray) -> np.ndarray:
    """D^s = {p : |VoI^s_p| > 0} (Section III-E) as a boolean grid."""
    return np.abs(voi) > 0


def select_cells(voi: np.ndarray, count: int) -> list[Cell]:
    """The ``count`` cells of D^s with the largest |VoI|, as ``(x, y)``, best first.

    This is X^s(t) of Section III-E. Equal |VoI| go in row-major order
    (smaller ``y * W + x`` first); fewer cells are returned if |D^s| < count.
    """
    voi = np.asarray(voi)
    if voi.ndim != 2:
        raise ValueError(f"voi must be a 2-D grid, got shape {voi.shape}")
    count = int(count)
    if count < 0:
        raise ValueError(f"count must be >= 0, got {count}")
    mag = np.abs(voi).ravel()
    idx = np.flatnonzero(mag > 0)  # ascending row-major index
    if count == 0 or idx.size == 0:
        return []
    vals = mag[idx]
    if count < idx.size:
        # argpartition ignores the index tie-break, so resolve the boundary value
        # separately: everything above it, then its lowest-index holders.
        kth = vals[np.argpartition(-vals, count - 1)[count - 1]]
        above = vals > kth
        at = np.flatnonzero(vals == kth)[: count - int(above.sum())]
        keep = np.concatenate([np.flatnonzero(above), at])
        idx, vals = idx[keep], vals[keep]
    order = np.lexsort((idx, -vals))
    ys, xs = np.divmod(idx[order], voi.shape[1])
    return list(zip(xs.tolist(), ys.tolist()))
