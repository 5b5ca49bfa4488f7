"""Information map (eqs. 12-14) and cell selection: hand-checked grids and oracles."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from services.core.voi import (
    explored_waypoints,
    informative_mask,
    region_of_interest,
    select_cells,
    transfer_map,
    value_of_information,
)

PHI_U = 50


def test_transfer_map_hand_checked():
    occ = np.array([[0, 100], [100, 0]])
    sent = np.array([[True, False], [False, True]])
    t = transfer_map(sent, occ, PHI_U)
    assert t.dtype == float
    np.testing.assert_array_equal(t, [[0.0, 50.0], [50.0, 0.0]])


def test_roi_one_waypoint_3x3_by_hand():
    # q = (1, 1), alpha = 2, beta = 0.5, sigma = 1:
    # centre 0.5 + 2, edge neighbours 0.5 + 2 e^{-1/2}, corners 0.5 + 2 e^{-1}.
    roi = region_of_interest((3, 3), [(1, 1)], alpha=2.0, beta=0.5, sigma=1.0)
    c, e, k = 2.5, 0.5 + 2 * math.exp(-0.5), 0.5 + 2 * math.exp(-1.0)
    np.testing.assert_allclose(roi, [[k, e, k], [e, c, e], [k, e, k]], rtol=1e-15)


def test_roi_axes_and_weight_orders():
    # Shape (H=2, W=3): way-point (x=2, y=0) must peak at roi[0, 2] (bottom row).
    roi = region_of_interest((2, 3), [(2, 0)], alpha=1.0, beta=0.0, sigma=0.5)
    assert np.unravel_index(np.argmax(roi), roi.shape) == (0, 2)
    # Two way-points on a 1 x 3 strip, sigma = 1, alpha = 1, beta = 0.
    wps = [(0, 0), (2, 0)]
    inc = region_of_interest((1, 3), wps, 1.0, 0.0, 1.0, weight_order="increasing")
    dec = region_of_interest((1, 3), wps, 1.0, 0.0, 1.0, weight_order="decreasing")
    g1, g2 = math.exp(-0.5), math.exp(-2.0)
    np.testing.assert_allclose(inc, [[1 + 2 * g2, 3 * g1, g2 + 2]], rtol=1e-15)
    np.testing.assert_allclose(dec, [[2 + g2, 3 * g1, 2 * g2 + 1]], rtol=1e-15)
    assert region_of_interest((1, 3), wps, 1.0, 0.0, 1.0).tolist() == inc.tolist()


def test_roi_without_waypoints_is_baseline():
    np.testing.assert_array_equal(region_of_interest((4, 5), [], 3.0, 0.25, 2.0), np.full((4, 5), 0.25))


def direct_roi(shape, wps, alpha, beta, sigma, order):
    h, w = shape
    k_count = len(wps)
    out = np.empty(shape)
    for y in range(h):
        for x in range(w):
            s = beta
            for k, (qx, qy) in enumerate(wps, start=1):
                a = alpha * (k if order == "increasing" else k_count - k + 1)
                s += a * math.exp(-((x - qx) ** 2 + (y - qy) ** 2) / (2 * sigma**2))
            out[y, x] = s
    return out


@settings(max_examples=150, deadline=None)
@given(
    st.integers(1, 12),
    st.integers(1, 12),
    st.lists(st.tuples(st.integers(-3, 14), st.integers(-3, 14)), max_size=6),
    st.floats(0.0, 10.0),
    st.floats(0.01, 10.0),
    st.floats(0.3, 10.0),
    st.sampled_from(["increasing", "decreasing"]),
)
def test_separable_roi_equals_direct_sum(h, w, wps, alpha, beta, sigma, order):
    got = region_of_interest((h, w), wps, alpha, beta, sigma, weight_order=order)
    assert got.shape == (h, w)
    np.testing.assert_allclose(got, direct_roi((h, w), wps, alpha, beta, sigma, order), rtol=1e-12, atol=0)


def test_voi_hand_checked():
    occ = np.array([[0, 100, 50], [0, 100, 7]])
    known = np.array([[True, True, True], [True, True, False]])
    sent = np.array([[False, False, False], [True, False, False]])
    roi = np.array([[1.0, 2.0, 3.0], [4.0, 0.5, 6.0]])
    voi = value_of_information(roi, transfer_map(sent, occ, PHI_U), occ, known)
    # (0,0): 1*(50-0); (1,0): 2*(50-100); (2,0): o = phi_u; (0,1): sent; (1,1): 0.5*(50-100); (2,1): unknown.
    np.testing.assert_array_equal(voi, [[50.0, -100.0, 0.0], [0.0, -25.0, 0.0]])
    np.testing.assert_array_equal(informative_mask(voi), [[True, True, False], [False, True, False]])
    assert select_cells(voi, 2) == [(1, 0), (0, 0)]


@st.composite
def supporter_maps(draw):
    h, w = draw(st.integers(1, 10)), draw(st.integers(1, 10))
    occ = draw(hnp.arrays(np.int16, (h, w), elements=st.sampled_from([0, 25, PHI_U, 75, 100])))
    known = draw(hnp.arrays(bool, (h, w)))
    sent = draw(hnp.arrays(bool, (h, w))) & known
    wps = draw(st.lists(st.tuples(st.integers(0, w - 1), st.integers(0, h - 1)), max_size=5))
    return occ, known, sent, wps


@settings(max_examples=150, deadline=None)
@given(supporter_maps())
def test_voi_zero_where_nothing_to_tell(maps):
    occ, known, sent, wps = maps
    roi = region_of_interest(occ.shape, explored_waypoints(wps, known), 1.5, 0.2, 2.0)
    voi = value_of_information(roi, transfer_map(sent, occ, PHI_U), occ, known)
    assert np.all(voi[sent] == 0)
    assert np.all(voi[~known] == 0)
    assert np.all(voi[occ == PHI_U] == 0)
    rest = known & ~sent & (occ != PHI_U)
    np.testing.assert_allclose(voi[rest], roi[rest] * (PHI_U - occ[rest]), rtol=1e-15)
    np.testing.assert_array_equal(informative_mask(voi), rest)  # roi >= beta > 0


def test_explored_waypoints_keeps_order_drops_unknown_and_outside():
    known = np.zeros((3, 4), bool)
    known[0, 3] = known[2, 1] = known[1, 1] = True
    wps = [(1, 2), (0, 0), (3, 0), (9, 9), (-1, 0), (1, 1)]
    assert explored_waypoints(wps, known) == [(1, 2), (3, 0), (1, 1)]


def sorted_oracle(voi, count):
    h, w = voi.shape
    cells = [(-abs(voi[y, x]), y * w + x, (x, y)) for y in range(h) for x in range(w) if abs(voi[y, x]) > 0]
    return [c for _, _, c in sorted(cells)[:count]]


@settings(max_examples=300, deadline=None)
@given(
    hnp.arrays(
        float,
        st.tuples(st.integers(1, 9), st.integers(1, 9)),
        elements=st.one_of(st.sampled_from([0.0, 1.0, -1.0, 2.5, -2.5, 7.0]), st.floats(-1e3, 1e3)),
    ),
    st.integers(0, 100),
)
def test_select_cells_matches_sorted_oracle(voi, count):
    assert select_cells(voi, count) == sorted_oracle(voi, count)


def test_select_cells_ties_and_orientation():
    voi = np.array([[0.0, 3.0, -3.0, 1.0], [3.0, 0.0, -1.0, 0.0]])  # H = 2, W = 4
    assert select_cells(voi, 0) == []
    assert select_cells(voi, 2) == [(1, 0), (2, 0)]
    assert select_cells(voi, 3) == [(1, 0), (2, 0), (0, 1)]
    assert select_cells(voi, 4) == [(1, 0), (2, 0), (0, 1), (3, 0)]
    assert select_cells(voi, 50) == [(1, 0), (2, 0), (0, 1), (3, 0), (2, 1)]
    assert all(type(v) is int for c in select_cells(voi, 50) for v in c)
    assert select_cells(np.zeros((3, 3)), 5) == []


def test_select_cells_large_grid_matches_oracle():
    rng = np.random.default_rng(3)
    voi = rng.integers(-4, 5, (256, 256)).astype(float) * (rng.random((256, 256)) < 0.3)
    assert select_cells(voi, 500) == sorted_oracle(voi, 500)


def test_errors():
    with pytest.raises(ValueError, match="weight_order"):
        region_of_interest((2, 2), [(0, 0)], 1.0, 0.1, 1.0, weight_order="first")
    with pytest.raises(ValueError, match="sigma"):
        region_of_interest((2, 2), [(0, 0)], 1.0, 0.1, 0.0)
    with pytest.raises(ValueError, match="count"):
        select_cells(np.ones((2, 2)), -1)
    with pytest.raises(ValueError, match="2-D"):
        select_cells(np.ones(4), 1)
    with pytest.raises(ValueError, match="shape"):
        transfer_map(np.zeros((2, 2), bool), np.zeros((2, 3)), PHI_U)
    with pytest.raises(ValueError, match="shapes differ"):
        value_of_information(np.ones((2, 2)), np.ones((2, 2)), np.ones((2, 2)), np.ones((3, 2), bool))
