"""Parameter and scenario-config validation: every bad field is a ConfigError naming it."""
from __future__ import annotations

import numpy as np
import pytest
import yaml

from protocol.errors import ConfigError, UserError
from services.core.scenario import Scenario, SimSettings, Team, scenario_b0
from services.runtime.config import load_config, trial_team
from services.core.params import Params
from sim_vehicles.mapio import GridMap, save_map


def test_defaults_are_the_papers_box():
    p = Params().validate()
    assert (p.phi_min, p.phi_max, p.phi_obs, p.phi_u) == (0, 100, 50, 50)
    assert (p.m, p.n_s, p.n_h, p.w1, p.w2, p.beta, p.T, p.alpha) == (3, 3, 7, 0.4, 0.6, 1.0, 1, 1000.0)
    assert p.b_min_scale == 1.0
    assert Params.from_mapping(None) == p and Params.from_mapping({}) == p
    assert Params.from_mapping(p.to_dict()) == p


def test_yaml_floats_for_int_fields():
    p = Params.from_mapping({"m": 2.0, "n_h": 15.0, "b0_bits": 20.0})
    assert (p.m, p.n_h, p.b0_bits) == (2, 15, 20) and isinstance(p.m, int)


BAD_PARAMS = [
    ({"phi_max": 300}, "phi_max"),
    ({"phi_max": 0}, "phi_max"),
    ({"phi_obs": 101}, "phi_obs"),
    ({"phi_obs": 30.5}, "phi_obs"),
    ({"phi_u": 60}, "phi_u"),  # above phi_obs: unknown cells must be optimistic
    ({"phi_u": -1}, "phi_u"),
    ({"m": 0}, "m"),
    ({"m": 2.5}, "m"),
    ({"m": "3"}, "m"),
    ({"m": True}, "m"),
    ({"n_s": 2}, "n_s"),
    ({"n_s": 0}, "n_s"),
    ({"n_h": 8}, "n_h"),
    ({"T": 0}, "T"),
    ({"w1": -0.1}, "w1"),
    ({"w2": "x"}, "w2"),
    ({"w2": float("nan")}, "w2"),
    ({"alpha": -1}, "alpha"),
    ({"alpha": float("inf")}, "alpha"),
    ({"beta": 0}, "beta"),
    ({"lambda1": 0}, "lambda1"),
    ({"lambda1": None}, "lambda1"),
    ({"sigma": -3}, "sigma"),
    ({"b_min_scale": -1}, "b_min_scale"),
    ({"roi_weight_order": "sideways"}, "roi_weight_order"),
    ({"b0_bits": 0}, "b0_bits"),
    ({"b0_bits": 3.5}, "b0_bits"),
    ({"lamda1": 1.0}, "lamda1"),  # unknown key, named
]


@pytest.mark.parametrize("data,field", BAD_PARAMS)
def test_bad_params_raise_config_error_naming_the_field(data, field):
    with pytest.raises(ConfigError) as exc:
        Params.from_mapping(data)
    msg = str(exc.value)
    assert field in msg and "\n" not in msg


def test_bad_phi_min_names_phi_min():
    with pytest.raises(ConfigError, match="phi_min"):
        Params.from_mapping({"phi_min": -1})


def test_bad_phi_min_message_leads_with_phi_min():
    with pytest.raises(ConfigError) as exc:
        Params.from_mapping({"phi_min": -1})
    assert str(exc.value).startswith("params.phi_min")


# --- scenario configs -----------------------------------------------------


def write_map(tmp_path, occ=None, name="m.yaml"):
    if occ is None:
        occ = np.zeros((6, 6), dtype=np.int16)
        occ[2, 3] = 100
    save_map(GridMap(np.asarray(occ, dtype=np.int16)), tmp_path / name)
    return name


def base_config(map_name="m.yaml"):
    return {
        "map": map_name,
        "params": {"n_h": 5},
        "team": {"supporter": [1, 1], "seekers": [{"start": [1, 6], "goal": [6, 1]}]},
        "sim": {"max_steps": 100, "budget_cells": 4, "seed": 3},
    }


def write_config(tmp_path, data, name="c.yaml"):
    p = tmp_path / name
    p.write_text(data if isinstance(data, str) else yaml.safe_dump(data))
    return p


def test_valid_config_loads(tmp_path):
    write_map(tmp_path)
    sc = load_config(write_config(tmp_path, base_config()))
    assert sc.name == "c" and sc.occ.shape == (6, 6) and sc.occ[2, 3] == 100
    assert sc.team.supporter == (0, 0)  # 1-indexed in the file, 0-indexed inside
    assert sc.team.seekers == [((0, 5), (5, 0))]
    assert sc.params.n_h == 5 and sc.sim.budget_cells == 4 and sc.max_steps == 100
    data = base_config()
    del data["sim"]
    sc = load_config(write_config(tmp_path, data))
    assert sc.max_steps == 4 * 6 * 6 and sc.sim.budget_cells == 27


def mutate(path, value):
    def apply(d):
        keys = path.split(".")
        cur = d
        for k in keys[:-1]:
            cur = cur[int(k)] if isinstance(cur, list) else cur[k]
        last = keys[-1]
        if value is DELETE:
            del cur[last]
        elif isinstance(cur, list):
            cur[int(last)] = value
        else:
            cur[last] = value
        return d
    return apply


DELETE = object()

BAD_CONFIGS = [
    (mutate("extra", 1), "extra"),
    (mutate("map", DELETE), "map"),
    (mutate("map", 5), "map"),
    (mutate("params.n_h", 4), "params.n_h"),
    (mutate("params.n_h", 7), "params.n_h"),  # window larger than the 6x6 map
    (mutate("params.phi_max", 90), "params.phi_max"),  # map holds 100
    (mutate("params.bogus", 1), "bogus"),
    (mutate("sim", [1]), "sim"),
    (mutate("sim.bogus", 1), "bogus"),
    (mutate("sim.max_steps", 0), "sim.max_steps"),
    (mutate("sim.max_steps", "many"), "sim.max_steps"),
    (mutate("sim.max_steps", True), "sim.max_steps"),
    (mutate("sim.trial_min_distance", -2), "sim.trial_min_distance"),
    (mutate("sim.budget_cells", -1), "sim.budget_cells"),
    (mutate("sim.budget_cells", None), "sim.budget_cells"),
    (mutate("sim.budget_cells", 2.5), "sim.budget_cells"),
    (mutate("sim.seed", -1), "sim.seed"),
    (mutate("team", DELETE), "team"),
    (mutate("team", [1, 2]), "team"),
    (mutate("team.leader", [1, 1]), "leader"),
    (mutate("team.seekers", DELETE), "team"),
    (mutate("team.seekers", []), "team.seekers"),
    (mutate("team.seekers.0", {"start": [1, 6]}), "team.seekers[1]"),
    (mutate("team.seekers.0.start", [1, 2, 3]), "team.seekers[1].start"),
    (mutate("team.seekers.0.goal", "a"), "team.seekers[1].goal"),
    (mutate("team.supporter", [0.5, 1]), "team.supporter"),
    (mutate("team.supporter", [7, 1]), "supporter"),  # off the 6x6 map
    (mutate("team.seekers.0.start", [0, 1]), "seeker 1 start"),  # off the map (1-indexed)
    (mutate("team.seekers.0.goal", [4, 3]), "seeker 1 goal"),  # on the obstacle at (3, 2) 0-indexed
]


@pytest.mark.parametrize("change,field", BAD_CONFIGS)
def test_bad_configs_raise_config_error_naming_the_field(tmp_path, change, field):
    write_map(tmp_path)
    cfg = write_config(tmp_path, change(base_config()))
    with pytest.raises(ConfigError) as exc:
        load_config(cfg)
    msg = str(exc.value)
    assert field in msg and str(cfg) in msg and "\n" not in msg


def test_file_level_errors(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.yaml")
    with pytest.raises(ConfigError, match="not valid YAML at line"):
        load_config(write_config(tmp_path, "map: m.yaml\nteam: [unclosed\n"))
    with pytest.raises(ConfigError, match="mapping"):
        load_config(write_config(tmp_path, "- 1\n- 2\n"))


@pytest.mark.parametrize("value", [[1, 2], 5, "abc"])
def test_params_not_a_mapping(tmp_path, value):
    write_map(tmp_path)
    cfg = write_config(tmp_path, mutate("params", value)(base_config()))
    with pytest.raises(ConfigError, match="params"):
        load_config(cfg)


def test_seeker_window_too_large_names_n_s(tmp_path):
    write_map(tmp_path)
    data = base_config()
    data["params"] = {"n_h": 3, "n_s": 9}
    with pytest.raises(ConfigError, match="params.n_s"):
        load_config(write_config(tmp_path, data))


def test_map_errors_are_user_errors_naming_the_file(tmp_path):
    cfg = write_config(tmp_path, base_config("nowhere.yaml"))
    with pytest.raises(UserError, match="nowhere"):
        load_config(cfg)
    occ = np.zeros((6, 6), dtype=np.int16)
    occ[0, 1] = -1
    write_map(tmp_path, occ, "u.yaml")
    with pytest.raises(UserError, match="u.yaml.*unknown"):  # an unknown cell with --unknown error
        load_config(write_config(tmp_path, base_config("u.yaml")), unknown="error")
    assert load_config(write_config(tmp_path, base_config("u.yaml"))).occ[0, 1] == 100  # the default: occupied


def test_map_override(tmp_path):
    write_map(tmp_path)
    other = np.zeros((8, 8), dtype=np.int16)
    write_map(tmp_path, other, "big.yaml")
    sc = load_config(write_config(tmp_path, base_config("nowhere.yaml")), map_override=tmp_path / "big.yaml")
    assert sc.occ.shape == (8, 8)


def test_b0_bits_below_the_minimum(tmp_path):
    occ = np.zeros((32, 32), dtype=np.int16)
    team = Team((0, 0), [((0, 0), (1, 1))])
    sc = Scenario("x", None, occ, Params(), team, SimSettings())
    assert scenario_b0(sc) == 7 + 2 * 5  # the paper's (o, x, y) tuple on 32x32: 17 bits
    sc = Scenario("x", None, occ, Params(b0_bits=40), team, SimSettings())
    assert scenario_b0(sc) == 40
    sc = Scenario("x", None, occ, Params(b0_bits=16), team, SimSettings())
    with pytest.raises(ConfigError, match="params.b0_bits"):
        scenario_b0(sc)


def test_negative_trial_is_a_user_error(tmp_path):
    write_map(tmp_path)
    sc = load_config(write_config(tmp_path, base_config()))
    with pytest.raises(UserError, match="trial"):
        trial_team(sc, -1)


@pytest.mark.parametrize("data,field", [({"seeker_knowledge": 1}, "seeker_knowledge"),
                                        ({"seeker_knowledge": "yes"}, "seeker_knowledge"),
                                        ({"plan_band": -1}, "plan_band"), ({"plan_band": 2.5}, "plan_band"),
                                        ({"plan_band": True}, "plan_band")])
def test_bad_extension_params_name_the_field(data, field):
    with pytest.raises(ConfigError, match=f"params.{field}"):
        Params.from_mapping(data)


def test_extensions_default_to_the_paper_and_profiles_switch_them():
    from services.core.params import PROFILES

    p = Params()
    assert p.seeker_knowledge is False and p.plan_band is None and p.roi_weight_order == "increasing"
    assert p.with_profile("paper") == p
    b = p.with_profile("beyond")
    assert {k: getattr(b, k) for k in PROFILES["beyond"]} == PROFILES["beyond"]
    assert Params.from_mapping({"plan_band": 4}).with_profile("beyond").plan_band == PROFILES["beyond"]["plan_band"]
    with pytest.raises(ConfigError, match="profile"):
        p.with_profile("fastest")
