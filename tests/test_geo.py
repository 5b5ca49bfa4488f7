"""Cell <-> position geometry (protocol.geo)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.errors import ConfigError
from protocol.geo import WGS84_RADIUS_M, CellFrame, deg_to_e7, e7_to_deg

METRES_PER_DEG = math.radians(1.0) * WGS84_RADIUS_M


@st.composite
def frames(draw, min_res=0.25):
    return CellFrame(
        draw(st.integers(1, 200)),
        draw(st.integers(1, 200)),
        draw(st.floats(min_res, 50.0)),
        (draw(st.floats(-1000, 1000)), draw(st.floats(-1000, 1000))),
        home_lat_deg=draw(st.floats(-85.0, 85.0)),
        home_lon_deg=draw(st.floats(-180.0, 180.0)),
        home_alt_m=draw(st.floats(-100, 5000)),
    )


@st.composite
def frame_and_cell(draw, min_res=0.25):
    f = draw(frames(min_res))
    return f, draw(st.integers(0, f.width - 1)), draw(st.integers(0, f.height - 1))


# -- hand-checked cases ------------------------------------------------------

def test_cell_centres_hand_checked():
    f = CellFrame(4, 3, 2.0, (10.0, -6.0), home_lat_deg=0.0, home_lon_deg=0.0)
    assert f.cell_to_local_ned(0, 0) == (-5.0, 11.0, 0.0)
    assert f.cell_to_local_ned(3, 2, down=-30.0) == (-1.0, 17.0, -30.0)
    # The south-west corner belongs to the cell; the north-east one to the next.
    assert f.local_ned_to_cell(-6.0, 10.0) == (0, 0)
    assert f.local_ned_to_cell(-4.0, 12.0) == (1, 1)
    assert f.local_ned_to_cell(-0.001, 17.999) == (3, 2)
    with pytest.raises(ValueError, match="off the 4x3 map"):
        f.local_ned_to_cell(0.0, 12.0)      # north edge of the top row
    with pytest.raises(ValueError, match="off the 4x3 map"):
        f.local_ned_to_cell(-5.0, 18.0)     # east edge of the right column
    with pytest.raises(ValueError, match="off the 4x3 map"):
        f.local_ned_to_cell(-6.001, 11.0)
    with pytest.raises(ValueError, match=r"cell \(4, 0\)"):
        f.cell_to_local_ned(4, 0)
    with pytest.raises(ValueError):
        f.cell_to_global(0, -1)


def test_global_hand_checked():
    # One cell = one degree of latitude at the equator: cell (0, 0)'s centre is
    # half a degree north and east of home.
    f = CellFrame(2, 2, METRES_PER_DEG, home_lat_deg=0.0, home_lon_deg=0.0, home_alt_m=50.0)
    lat, lon = f.cell_to_global(0, 0)
    assert lat == pytest.approx(0.5, abs=1e-12) and lon == pytest.approx(0.5, abs=1e-12)
    assert f.cell_to_global_int(1, 1) == (15_000_000, 15_000_000)
    assert f.global_int_to_cell(15_000_000, 5_000_000) == (0, 1)
    assert f.alt_amsl(down=-30.0) == 80.0
    # At 60 degrees north a degree of longitude is half as long.
    g = CellFrame(2, 2, 1000.0, home_lat_deg=60.0, home_lon_deg=10.0)
    lat, lon = g.cell_to_global(0, 0)
    assert (lat - 60.0) * METRES_PER_DEG == pytest.approx(500.0)
    assert (lon - 10.0) * METRES_PER_DEG * 0.5 == pytest.approx(500.0)


def test_antimeridian():
    f = CellFrame(10, 10, 100.0, (-500.0, -500.0), home_lat_deg=0.0, home_lon_deg=180.0)
    lats_lons = [f.cell_to_global(x, 5) for x in range(10)]
    assert all(-180.0 <= lon < 180.0 for _, lon in lats_lons)
    assert lats_lons[0][1] < 0 < lats_lons[9][1] or lats_lons[9][1] < 0 < lats_lons[0][1]
    for x, (lat, lon) in enumerate(lats_lons):
        assert f.global_to_cell(lat, lon) == (x, 5)


def test_e7_helpers():
    assert deg_to_e7(47.3977419) == 473977419
    assert deg_to_e7(-180.0) == -1_800_000_000
    assert e7_to_deg(85455940) == pytest.approx(8.545594)
    with pytest.raises(ValueError):
        deg_to_e7(float("nan"))
    with pytest.raises(ValueError):
        deg_to_e7(300.0)


@pytest.mark.parametrize("kwargs, field", [
    (dict(width=0), "width"),
    (dict(height=2.5), "height"),
    (dict(resolution_m=0.0), "resolution_m"),
    (dict(resolution_m=float("nan")), "resolution_m"),
    (dict(origin_xy=(0.0, float("inf"))), "origin_xy"),
    (dict(home_lat_deg=89.0), "home_lat_deg"),
    (dict(home_lon_deg=181.0), "home_lon_deg"),
])
def test_bad_frame_is_a_config_error(kwargs, field):
    args = dict(width=3, height=3, resolution_m=1.0, home_lat_deg=0.0, home_lon_deg=0.0) | kwargs
    with pytest.raises(ConfigError, match=field):
        CellFrame(**args)


# -- properties --------------------------------------------------------------

@settings(max_examples=300, deadline=None)
@given(frame_and_cell(), st.floats(-100, 100))
def test_cell_local_cell_round_trip(fc, down):
    f, x, y = fc
    n, e, d = f.cell_to_local_ned(x, y, down)
    assert d == down
    assert f.local_ned_to_cell(n, e) == (x, y)


@settings(max_examples=300, deadline=None)
@given(frame_and_cell(), st.floats(0.001, 0.999), st.floats(0.001, 0.999))
def test_points_inside_a_cell_map_to_it(fc, u, v):
    f, x, y = fc
    ox, oy = f.origin_xy
    east = ox + (x + u) * f.resolution_m
    north = oy + (y + v) * f.resolution_m
    assert f.local_ned_to_cell(north, east) == (x, y)
    lat, lon = f.local_ned_to_global(north, east)
    assert f.global_to_cell(lat, lon) == (x, y)


@settings(max_examples=300, deadline=None)
@given(frames(), st.floats(-3.0, 3.0), st.floats(-3.0, 3.0))
def test_off_map_raises(f, u, v):
    # (u, v) in map widths/heights; anything outside [0, 1) is off the map.
    ox, oy = f.origin_xy
    east = ox + u * f.width * f.resolution_m
    north = oy + v * f.height * f.resolution_m
    fx, fy = (east - ox) / f.resolution_m, (north - oy) / f.resolution_m
    if 0.0 <= fx < f.width and 0.0 <= fy < f.height:
        f.local_ned_to_cell(north, east)
        return
    with pytest.raises(ValueError, match="off the"):
        f.local_ned_to_cell(north, east)
    # Through degrees a point exactly on the map's edge may land on either side.
    eps = 1e-6
    if fx < -eps or fx > f.width + eps or fy < -eps or fy > f.height + eps:
        lat, lon = f.local_ned_to_global(north, east)
        with pytest.raises(ValueError, match="off the"):
            f.global_to_cell(lat, lon)


@settings(max_examples=300, deadline=None)
@given(frame_and_cell())
def test_cell_global_cell_round_trip(fc):
    f, x, y = fc
    lat, lon = f.cell_to_global(x, y)
    assert -90 < lat < 90 and -180 <= lon < 180
    assert f.global_to_cell(lat, lon) == (x, y)
    assert f.global_int_to_cell(*f.cell_to_global_int(x, y)) == (x, y)


@settings(max_examples=300, deadline=None)
@given(frame_and_cell(min_res=0.25))
def test_round_trip_survives_six_decimals(fc):
    # MAVProxy's `wp save` writes 6 decimals: <= 0.056 m of error, under half a 0.25 m cell.
    f, x, y = fc
    lat, lon = f.cell_to_global(x, y)
    assert f.global_to_cell(round(lat, 6), round(lon, 6)) == (x, y)


@settings(max_examples=300, deadline=None)
@given(frame_and_cell(min_res=2.0))
def test_round_trip_survives_float32(fc):
    # Legacy MISSION_ITEM carries lat/lon as float32: up to ~0.85 m of error at
    # |lon| near 180, under half a 2 m cell.
    f, x, y = fc
    lat, lon = f.cell_to_global(x, y)
    lat32, lon32 = (float(v) for v in np.array([lat, lon], dtype=np.float32))
    assert f.global_to_cell(lat32, lon32) == (x, y)
