"""SLAM maps as map_saver writes them (0 / 205 / 254, trinary, unknown space around the mapped area).

configs/maps/turtlebot3_world.* is such a map (tests/maps/make_slam_map.py writes it): a
TurtleBot3-world arena, unknown all around, inside the pillars and in specks by the walls.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.errors import ConfigError, MapFileError
from services.commands.cli import main
from services.runtime.config import load_config
from sim_vehicles.mapio import GridMap, crop_known, fill_unknown, known_bounds, load_map

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "turtlebot3_world.yaml"
MAP = ROOT / "configs" / "maps" / "turtlebot3_world.yaml"


def exit_code(argv) -> int:
    try:
        return main(argv)
    except SystemExit as exc:
        return int(exc.code)


def test_the_committed_map_is_a_map_saver_slam_map():
    doc = yaml.safe_load(MAP.read_text())
    assert doc == {"image": "turtlebot3_world.pgm", "mode": "trinary", "resolution": 0.05,
                   "origin": [-3.42, -3.0, 0], "negate": 0, "occupied_thresh": 0.65, "free_thresh": 0.196}
    data = (MAP.parent / doc["image"]).read_bytes()
    assert data.startswith(b"P5\n140 120\n255\n")
    pixels = np.frombuffer(data[len(b"P5\n140 120\n255\n"):], dtype=np.uint8)
    assert set(np.unique(pixels).tolist()) == {0, 205, 254}
    occ = load_map(MAP).occ
    # unknown space all around the mapped area, as after SLAM
    border = np.concatenate([occ[0], occ[-1], occ[:, 0], occ[:, -1]])
    assert (border == -1).all()
    assert (occ == -1).sum() > (occ >= 0).sum()
    # and the generator writes exactly these files
    import subprocess
    import sys
    before = {p: p.read_bytes() for p in (MAP, MAP.with_suffix(".pgm"))}
    subprocess.run([sys.executable, str(ROOT / "tests" / "maps" / "make_slam_map.py")], check=True)
    assert {p: p.read_bytes() for p in before} == before


def test_default_unknown_is_occupied_and_the_run_goes_end_to_end(tmp_path, capsys):
    raw = load_map(MAP).occ
    sc = load_config(CONFIG)
    assert sc.occ.shape == raw.shape and (sc.occ[raw == -1] == 100).all()
    assert (sc.occ[raw >= 0] == raw[raw >= 0]).all()
    assert exit_code(["run", "--config", str(CONFIG), "--framework", "milp1", "--out", str(tmp_path / "o")]) == 0
    res = json.loads((tmp_path / "o" / "result.json").read_text())
    assert res["all_reached"]
    from services.runtime.runs import run_one

    again = run_one(sc, "milp1", sc.sim.budget_cells, sc.team, None, None, fast=True)
    assert again.total_cost == res["total_cost"]
    for s in again.seekers:  # nobody drove through space the robot never saw
        assert all(raw[y, x] >= 0 for x, y in s.trajectory)


def test_unknown_free_makes_unknown_cells_free():
    raw = load_map(MAP).occ
    sc = load_config(CONFIG, unknown="free")
    assert (sc.occ[raw == -1] == 0).all() and (sc.occ[raw >= 0] == raw[raw >= 0]).all()


def test_unknown_error_names_the_fix(tmp_path, capsys):
    assert exit_code(["run", "--config", str(CONFIG), "--framework", "ui", "--unknown", "error",
                      "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    n = int((load_map(MAP).occ == -1).sum())
    assert f"{n} unknown cells" in err and "--unknown occupied|free" in err and "--crop-known" in err
    assert not (tmp_path / "o").exists()


def test_crop_known_cuts_to_the_arena_and_moves_the_team(tmp_path, capsys):
    full = load_map(MAP)
    x0, y0, x1, y1 = known_bounds(full)
    assert (x0, y0) > (0, 0) and (x1, y1) < (full.width, full.height)
    sc = load_config(CONFIG, crop_known=True)
    assert sc.occ.shape == (y1 - y0, x1 - x0) and sc.map_offset == (x0, y0)
    assert sc.map_origin[:2] == pytest.approx((-3.42 + 0.05 * x0, -3.0 + 0.05 * y0))
    base = load_config(CONFIG)
    assert sc.team.supporter == (base.team.supporter[0] - x0, base.team.supporter[1] - y0)
    # the config key does what the flag does; the flag beats the config
    cfg = tmp_path / "c.yaml"
    cfg.write_text(CONFIG.read_text().replace("crop_known: false", "crop_known: true")
                   .replace("unknown: occupied", "unknown: error")
                   .replace("maps/turtlebot3_world.yaml", str(MAP)))
    with pytest.raises(MapFileError, match="inside the known area's bounding box"):
        load_config(cfg)
    keyed = load_config(cfg, unknown="occupied")
    assert (keyed.occ == sc.occ).all() and keyed.team == sc.team
    assert exit_code(["run", "--config", str(CONFIG), "--framework", "milp1", "--crop-known",
                      "--out", str(tmp_path / "o")]) == 0
    res = json.loads((tmp_path / "o" / "result.json").read_text())
    assert res["all_reached"]


def test_a_team_outside_the_crop_is_named(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(CONFIG.read_text().replace("[69, 58]", "[2, 2]").replace("maps/turtlebot3_world.yaml", str(MAP)))
    with pytest.raises(ConfigError, match=r"supporter \(2, 2\) is outside the known area that crop_known keeps"):
        load_config(cfg, crop_known=True)


@pytest.mark.parametrize("old,new,needle", [
    ("unknown: occupied", "unknown: maybe", "unknown: must be one of occupied, free, error"),
    ("crop_known: false", "crop_known: 1", "crop_known: must be true or false")])
def test_bad_config_values(tmp_path, capsys, old, new, needle):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(CONFIG.read_text().replace(old, new).replace("maps/turtlebot3_world.yaml", str(MAP)))
    assert exit_code(["run", "--config", str(cfg), "--framework", "ui", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert needle in err and str(cfg) in err and err.count("\n") == 1


def test_bad_flag_value(capsys, tmp_path):
    assert exit_code(["run", "--config", str(CONFIG), "--framework", "ui", "--unknown", "maybe",
                      "--out", str(tmp_path / "o")]) == 2
    assert "--unknown" in capsys.readouterr().err


def test_launch_passes_the_choice_to_every_process(tmp_path, capsys):
    assert main(["plan", "--config", str(CONFIG), "--framework", "milp1", "--unknown", "free", "--crop-known",
                 "--out", str(tmp_path)]) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if "flysend" in ln]
    assert lines and all("--unknown free" in ln and "--crop-known" in ln for ln in lines)


@settings(max_examples=60, deadline=None)
@given(occ=st.lists(st.lists(st.sampled_from([-1, -1, 0, 100]), min_size=1, max_size=7), min_size=1, max_size=7)
       .filter(lambda rows: len({len(r) for r in rows}) == 1 and any(v >= 0 for r in rows for v in r)),
       res=st.floats(0.01, 2.0), yaw=st.floats(-math.pi, math.pi), ox=st.floats(-50, 50), oy=st.floats(-50, 50))
def test_crop_keeps_every_known_cell_where_it_was(occ, res, yaw, ox, oy):
    grid = GridMap(np.array(occ, dtype=np.int16), res, (ox, oy, yaw))
    cut, (dx, dy) = crop_known(grid)

    def world(g, x, y):
        cx, cy = (x + 0.5) * g.resolution, (y + 0.5) * g.resolution
        c, s = math.cos(g.origin[2]), math.sin(g.origin[2])
        return g.origin[0] + c * cx - s * cy, g.origin[1] + s * cx + c * cy

    full = np.array(occ)
    assert (full >= 0).sum() == (cut.occ >= 0).sum()
    for y, x in np.argwhere(full >= 0):
        assert cut.occ[y - dy, x - dx] == full[y, x]
        assert world(cut, x - dx, y - dy) == pytest.approx(world(grid, x, y), abs=1e-6)
    # every edge row and column of the cut holds a known cell
    known = cut.occ >= 0
    assert known[0].any() and known[-1].any() and known[:, 0].any() and known[:, -1].any()
    filled = fill_unknown(cut, "free")
    assert (filled.occ >= 0).all()


def test_another_configs_team_on_the_map_names_the_fix(tmp_path, capsys):
    assert exit_code(["run", "--map", str(MAP), "--framework", "ui", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "give --trial K for a random team on it" in err and err.count("\n") == 1
    assert exit_code(["run", "--map", str(MAP), "--trial", "0", "--framework", "ui", "--out", str(tmp_path / "o")]) == 0
