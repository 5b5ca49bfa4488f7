"""ROS map_server I/O: nav2 loadMapFromFile semantics, round trips, error messages."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from PIL import Image

from protocol.errors import MapFileError, UserError
from sim_vehicles.mapio import GridMap, load_map, save_map

HEADER = "resolution: 0.5\norigin: [1.5, -2.0, 0.25]\noccupied_thresh: 0.65\nfree_thresh: 0.196\n"


def pgm(path, rows, maxval=255, plain=False):
    """Write a PGM whose first row is the image's TOP row."""
    rows = np.asarray(rows)
    h, w = rows.shape
    if plain:
        body = "\n".join(" ".join(str(int(v)) for v in r) for r in rows)
        path.write_text(f"P2\n# plain\n{w} {h}\n{maxval}\n{body}\n")
    else:
        dtype = ">u2" if maxval > 255 else "u1"
        path.write_bytes(b"P5\n%d %d\n%d\n" % (w, h, maxval) + rows.astype(dtype).tobytes())
    return path


def map_yaml(tmp_path, image="m.pgm", mode=None, negate=0, extra=HEADER, name="m.yaml"):
    text = f"image: {image}\nnegate: {negate}\n" + extra
    if mode is not None:
        text += f"mode: {mode}\n"
    p = tmp_path / name
    p.write_text(text)
    return p


def load_row(tmp_path, pixels, mode=None, negate=0):
    pgm(tmp_path / "m.pgm", [pixels])
    return load_map(map_yaml(tmp_path, mode=mode, negate=negate)).occ[0].tolist()


# --- hand-checked pixel -> occupancy ------------------------------------------


def test_trinary_hand_checked(tmp_path):
    # occ = 1 - v/255: 0 -> 1.0, 254 -> 0.004, 205 -> 0.19608 (just above 0.196),
    # 100 -> 0.608, 89 -> 0.651 (> 0.65), 90 -> 0.647.
    assert load_row(tmp_path, [0, 254, 205, 100, 89, 90]) == [100, 0, -1, -1, 100, -1]


def test_trinary_negate_hand_checked(tmp_path):
    # occ = v/255: 0 -> 0, 254 -> 0.996, 205 -> 0.804, 100 -> 0.392, 30 -> 0.118.
    assert load_row(tmp_path, [0, 254, 205, 100, 30], negate=1) == [0, 100, 100, -1, 0]


def test_scale_hand_checked(tmp_path):
    # 100 * (occ - 0.196) / 0.454 with occ = 1 - v/255:
    # 128 -> 66.53 -> 67, 150 -> 47.53 -> 48, 200 -> 4.34 -> 4; 60 -> occ 0.765 > 0.65 -> 100.
    assert load_row(tmp_path, [128, 150, 200, 60, 255, 0], mode="scale") == [67, 48, 4, 100, 0, 100]


def test_scale_negate_hand_checked(tmp_path):
    # occ = v/255: 127 -> 0.498 -> 66.5 -> 67 (rint), 255 -> 1 -> 100, 0 -> 0.
    assert load_row(tmp_path, [127, 255, 0], mode="scale", negate=1) == [67, 100, 0]


def test_raw_hand_checked_and_negate_ignored(tmp_path):
    assert load_row(tmp_path, [0, 37, 100, 255], mode="raw") == [0, 37, 100, -1]
    assert load_row(tmp_path, [0, 37, 100, 255], mode="raw", negate=1) == [0, 37, 100, -1]


def test_plain_pgm_and_16_bit(tmp_path):
    pgm(tmp_path / "m.pgm", [[0, 254, 205]], plain=True)
    assert load_map(map_yaml(tmp_path)).occ.tolist() == [[100, 0, -1]]
    # maxval 1000: shade = v / 1000.
    pgm(tmp_path / "m.pgm", [[1000, 0, 500]], maxval=1000)
    assert load_map(map_yaml(tmp_path)).occ.tolist() == [[0, 100, -1]]


def test_row_flip_and_metadata(tmp_path):
    # Top image row occupied, bottom row free: array row 0 is the bottom.
    pgm(tmp_path / "m.pgm", [[0, 0, 0], [254, 254, 0]])
    grid = load_map(map_yaml(tmp_path))
    assert grid.occ.dtype == np.int16 and grid.occ.shape == (2, 3)
    assert grid.occ.tolist() == [[0, 0, 100], [100, 100, 100]]
    assert grid.occ[0, 2] == 100  # cell (x=2, y=0): lower-right pixel
    assert grid.resolution == 0.5 and grid.origin == (1.5, -2.0, 0.25) and grid.name == "m"


def test_png_rgb_channels_are_averaged(tmp_path):
    # (255, 0, 0) -> mean 85 -> occ 0.667 -> occupied; (255, 255, 250) -> occ 0.007 -> free.
    Image.fromarray(np.array([[[255, 0, 0], [255, 255, 250]]], dtype=np.uint8), "RGB").save(tmp_path / "m.png")
    assert load_map(map_yaml(tmp_path, image="m.png")).occ.tolist() == [[100, 0]]


def test_png_alpha_trinary_averages_alpha(tmp_path):
    # Transparent white: (255 * 3 + 0) / 4 = 191.25 -> occ 0.25 -> unknown; opaque white -> free.
    rgba = np.array([[[255, 255, 255, 0], [255, 255, 255, 255]]], dtype=np.uint8)
    Image.fromarray(rgba, "RGBA").save(tmp_path / "m.png")
    assert load_map(map_yaml(tmp_path, image="m.png")).occ.tolist() == [[-1, 0]]


def test_png_alpha_scale_non_opaque_is_unknown(tmp_path):
    la = np.array([[[128, 255], [128, 254], [0, 0]]], dtype=np.uint8)
    Image.fromarray(la, "LA").save(tmp_path / "m.png")
    assert load_map(map_yaml(tmp_path, image="m.png", mode="scale")).occ.tolist() == [[67, -1, -1]]


def test_bool_negate_and_absolute_image_path(tmp_path):
    img = pgm(tmp_path / "abs.pgm", [[0, 254]])
    assert load_map(map_yaml(tmp_path, image=str(img), negate="true")).occ.tolist() == [[0, 100]]


# --- save -------------------------------------------------------------------


def test_save_writes_p5_and_map_saver_trinary_colours(tmp_path):
    occ = np.array([[0, 20, 21, 64, 65, 100, -1]], dtype=np.int16)
    img = save_map(GridMap(occ), tmp_path / "t.yaml", mode="trinary")
    assert img.name == "t.pgm"
    data = img.read_bytes()
    assert data[:11] == b"P5\n7 1\n255\n"
    assert list(data[11:]) == [254, 254, 205, 205, 0, 0, 205]


def test_save_raw_pixels_are_the_occupancy(tmp_path):
    occ = np.array([[0, 1], [-1, 100]], dtype=np.int16)  # row 0 = bottom
    img = save_map(GridMap(occ), tmp_path / "r.yaml", mode="raw")
    assert img.read_bytes() == b"P5\n2 2\n255\n" + bytes([255, 100, 0, 1])


occupancy = arrays(
    np.int16,
    st.tuples(st.integers(1, 12), st.integers(1, 12)),
    elements=st.one_of(st.just(-1), st.integers(0, 100)),
)
FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@FAST
@given(occ=occupancy, res=st.floats(0.01, 10.0), ox=st.floats(-1e3, 1e3), yaw=st.floats(-3.2, 3.2))
def test_raw_round_trip_is_exact(tmp_path, occ, res, ox, yaw):
    save_map(GridMap(occ, res, (ox, -ox, yaw), "r"), tmp_path / "r.yaml", mode="raw")
    back = load_map(tmp_path / "r.yaml")
    assert back.occ.dtype == np.int16
    np.testing.assert_array_equal(back.occ, occ)
    assert back.resolution == res and back.origin == (ox, -ox, yaw)


@FAST
@given(occ=occupancy)
def test_trinary_round_trip_matches_documented_conversion(tmp_path, occ):
    # Written: <= rint(0.196*100)=20 -> 254, >= 65 -> 0, else 205; read back: 0, 100, -1.
    save_map(GridMap(occ), tmp_path / "t.yaml", mode="trinary")
    expected = np.where(occ < 0, -1, np.where(occ <= 20, 0, np.where(occ >= 65, 100, -1)))
    np.testing.assert_array_equal(load_map(tmp_path / "t.yaml").occ, expected)


@FAST
@given(occ=occupancy)
def test_scale_round_trip_matches_documented_conversion(tmp_path, occ):
    save_map(GridMap(occ), tmp_path / "s.yaml", mode="scale")
    back = load_map(tmp_path / "s.yaml").occ
    for c, b in zip(occ.ravel().tolist(), back.ravel().tolist()):
        if c < 0:
            assert b == -1
            continue
        pixel = round((100 - c) / 100 * 255)  # map_saver's grey, half to even like rint
        o = 1 - pixel / 255
        want = 100 if o > 0.65 else 0 if o < 0.196 else round(100 * (o - 0.196) / (0.65 - 0.196))
        assert b == want, (c, pixel)


def test_scale_round_trip_is_monotone(tmp_path):
    occ = np.arange(101, dtype=np.int16)[None, :]
    save_map(GridMap(occ), tmp_path / "s.yaml", mode="scale")
    back = load_map(tmp_path / "s.yaml").occ[0]
    assert (np.diff(back) >= 0).all() and back[0] == 0 and back[-1] == 100


# --- errors -----------------------------------------------------------------

GOOD = {
    "image": "m.pgm",
    "resolution": "1.0",
    "origin": "[0, 0, 0]",
    "negate": "0",
    "occupied_thresh": "0.65",
    "free_thresh": "0.196",
}


def write_fields(tmp_path, **changes):
    fields = dict(GOOD)
    for k, v in changes.items():
        if v is None:
            fields.pop(k)
        else:
            fields[k] = v
    p = tmp_path / "bad.yaml"
    p.write_text("".join(f"{k}: {v}\n" for k, v in fields.items()))
    return p


@pytest.mark.parametrize(
    "field, value",
    [
        ("image", None),
        ("image", "3"),
        ("image", "''"),
        ("resolution", None),
        ("resolution", "abc"),
        ("resolution", "0"),
        ("resolution", "-1"),
        ("resolution", ".nan"),
        ("origin", None),
        ("origin", "[0, 0]"),
        ("origin", "[a, 0, 0]"),
        ("origin", "7"),
        ("negate", None),
        ("negate", "2"),
        ("occupied_thresh", None),
        ("occupied_thresh", "1.5"),
        ("occupied_thresh", "high"),
        ("free_thresh", "-0.1"),
        ("free_thresh", "0.7"),
        ("mode", "binary"),
        ("image", "missing.pgm"),
    ],
)
def test_bad_field_names_file_and_field(tmp_path, field, value):
    pgm(tmp_path / "m.pgm", [[0]])
    p = write_fields(tmp_path, **{field: value})
    with pytest.raises(MapFileError) as exc:
        load_map(p)
    msg = str(exc.value)
    assert "\n" not in msg and str(p) in msg and f"'{field}'" in msg, msg


@pytest.mark.parametrize(
    "content, problem",
    [
        (b"P7\n1 1\n255\n\x00", "magic"),
        (b"P5\nabc\n255\n\x00", "header"),
        (b"P5\n2 2\n255\n\x00", "truncated"),
        (b"P5\n1 1\n0\n\x00", "maxval"),
        (b"P5\n1 1\n100\n\xc8", "above maxval"),
        (b"P2\n2 1\n255\n1 x\n", "non-integer"),
        (b"\x89PNG\r\n\x1a\nnot really a png", "corrupt"),
        (b"", "corrupt"),
    ],
)
def test_bad_image_names_yaml_field_and_image(tmp_path, content, problem):
    (tmp_path / "m.pgm").write_bytes(content)
    p = write_fields(tmp_path)
    with pytest.raises(MapFileError) as exc:
        load_map(p)
    msg = str(exc.value)
    assert "\n" not in msg and str(p) in msg and "'image'" in msg and "m.pgm" in msg, msg
    assert problem in msg, msg


def test_raw_pixel_above_100_is_an_error(tmp_path):
    pgm(tmp_path / "m.pgm", [[0, 150]])
    p = write_fields(tmp_path, mode="raw")
    with pytest.raises(MapFileError, match=r"'image'.*m\.pgm.*pixel \(col 1, row 0\) is 150"):
        load_map(p)


@pytest.mark.parametrize(
    "text, problem",
    [("- a\n- b\n", "mapping"), ("image: [unclosed\n", "invalid YAML"), ("", "mapping")],
)
def test_bad_yaml_document(tmp_path, text, problem):
    p = tmp_path / "doc.yaml"
    p.write_text(text)
    with pytest.raises(MapFileError) as exc:
        load_map(p)
    assert str(p) in str(exc.value) and problem in str(exc.value) and "\n" not in str(exc.value)


def test_missing_yaml_is_a_user_error(tmp_path):
    with pytest.raises(UserError, match="nope.yaml.*does not exist"):
        load_map(tmp_path / "nope.yaml")
