"""The launch plan: every process of docs/hil.md, parsed back with the command lines' own
argument definitions (add_scenario_args, add_zenoh_args) as the oracle; local and compose
plans equal up to endpoints; vehicle links paired; the signing key never in a spec."""
from __future__ import annotations

import argparse
import json
import sys
import textwrap
from pathlib import Path

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.errors import UserError
from protocol.signing import ENV_VAR
from protocol.zenoh_config import add_zenoh_args, endpoint_from_args
from services.commands import cmd_launch
from services.processes import launch_plan as lp
from services.commands.scenario_args import add_scenario_args
from services.core.scenario import FRAMEWORKS
from services.processes.launch_plan import ProcessSpec, child_env, local_endpoints, plan

ROOT = Path(__file__).resolve().parents[1]
CONFIG = str(ROOT / "configs" / "terrain32.yaml")


def ns(**kw) -> argparse.Namespace:
    base = dict(config=CONFIG, framework="milp1", budget_cells=None, budget_bits=None, trial=None,
                seed=None, map=None, out="out/x", run_id=None)
    base.update(kw)
    return argparse.Namespace(**base)


def oracle(words: tuple[str, str]) -> argparse.ArgumentParser:
    """The arguments each command is expected to take (docs/hil.md and the SITL's interface)."""
    p = argparse.ArgumentParser(prog=" ".join(words), exit_on_error=False)
    add_scenario_args(p, framework=words[0] == "service")
    if words[0] == "service":
        add_zenoh_args(p)
        p.add_argument("--run-id", required=True)
    if words == ("service", "clock"):
        p.add_argument("--out", required=True)
    if words in (("service", "supporter"), ("service", "seeker")):
        p.add_argument("--vehicle", required=True)
    if words[1] in ("seeker", "ugv"):
        p.add_argument("--seeker", type=int, required=True)
    if words[0] == "sitl":
        p.add_argument("--link", action="append", required=True)
        p.add_argument("--lockstep", action="store_true")
    return p


def parse(spec: ProcessSpec) -> tuple[tuple[str, str], argparse.Namespace]:
    assert spec.argv[0] == "flysend"
    words = (spec.argv[1], spec.argv[2])
    return words, oracle(words).parse_args(spec.argv[3:])


def expected_names(r: int, framework: str) -> list[str]:
    vehicles = (["uav"] if framework != "ui" else []) + [f"ugv{k}" for k in range(1, r + 1)]
    services = (["supporter"] if framework != "ui" else []) + [f"seeker{k}" for k in range(1, r + 1)]
    return ["clock", *vehicles, *services]


ENDPOINT_FLAGS = {"--vehicle", "--link"}


def strip_endpoints(argv: list[str]) -> list[str]:
    """argv without the Zenoh flags and with the vehicle-link URLs blanked."""
    out, skip = [], False
    for i, a in enumerate(argv):
        if skip:
            skip = False
            continue
        if a.startswith("--zenoh-"):
            skip = a in ("--zenoh-mode", "--zenoh-listen", "--zenoh-connect", "--zenoh-config")
            continue
        out.append("<url>" if i and argv[i - 1] in ENDPOINT_FLAGS else a)
    return out


scenarios = st.fixed_dictionaries({
    "framework": st.sampled_from(sorted(FRAMEWORKS)),
    "budget": st.one_of(st.none(), st.tuples(st.sampled_from(["budget_cells", "budget_bits"]),
                                             st.integers(0, 10_000))),
    "trial": st.one_of(st.none(), st.integers(0, 500)),
    "seed": st.one_of(st.none(), st.integers(0, 2**31)),
    "map": st.one_of(st.none(), st.sampled_from(["configs/maps/maze30.yaml", "/abs/dir with space/m.yaml"])),
    "run_id": st.one_of(st.none(), st.from_regex(r"[A-Za-z0-9][A-Za-z0-9_-]{0,11}", fullmatch=True)),
    "out": st.sampled_from(["out/a", "/tmp/run dir/x"]),
    "r": st.integers(1, 6),
})


def make_args(s: dict) -> argparse.Namespace:
    kw = {"framework": s["framework"], "trial": s["trial"], "seed": s["seed"], "map": s["map"],
          "run_id": s["run_id"], "out": s["out"]}
    if s["budget"] is not None:
        kw[s["budget"][0]] = s["budget"][1]
    return ns(**kw)


@settings(max_examples=60, deadline=None)
@given(scenarios)
def test_plan_properties(s):
    args = make_args(s)
    r = s["r"]
    local = plan(args, topology="local", n_seekers=r)
    compose = plan(args, topology="compose", n_seekers=r)
    for specs, topology in ((local, "local"), (compose, "compose")):
        names = [x.name for x in specs]
        assert names == expected_names(r, args.framework)
        by_name = {x.name: x for x in specs}
        bus_ep = None
        links: dict[str, str] = {}
        for x in specs:
            assert x.env == {"PYTHONUNBUFFERED": "1"}
            assert x.passthrough == (ENV_VAR,)
            for dep in x.depends_on:  # start order honours the dependencies
                assert names.index(dep) < names.index(x.name)
            words, a = parse(x)
            # the scenario arguments arrive exactly as given
            for attr in ("config", "budget_cells", "budget_bits", "trial", "seed", "map"):
                assert getattr(a, attr) == getattr(args, attr), (x.name, attr)
            if words[0] == "service":
                assert a.framework == args.framework
                assert a.run_id == (args.run_id or "run")
                ep = endpoint_from_args(a)  # validates every endpoint
                if topology == "local":
                    assert ep.mode == "peer" and ep.gossip
                    if x.name == "clock":
                        assert ep.connect == () and len(ep.listen) == 1
                        assert ep.listen[0].startswith("tcp/127.0.0.1:")
                        bus_ep = ep.listen[0]
                    else:
                        assert ep.listen == ("tcp/127.0.0.1:0",) and ep.connect == (bus_ep,)
                else:
                    assert ep.mode == "client" and ep.listen == () and ep.connect == ("tcp/zenoh:7447",)
            if words == ("service", "clock"):
                assert a.out == args.out and x.ready is not None
            if words[0] == "sitl":
                assert x.ready is not None and a.lockstep and len(a.link) == 1
                assert words[1] == ("uav" if x.name == "uav" else "ugv")
                assert "--framework" not in x.argv
                links[x.name] = a.link[0]
            if words[1] in ("seeker", "ugv"):
                assert a.seeker == int(x.name.lstrip("seekrugv"))
        # each service's vehicle URL is the other end of exactly its vehicle's link
        pairs = {"supporter": "uav", **{f"seeker{k}": f"ugv{k}" for k in range(1, r + 1)}}
        for svc, veh in pairs.items():
            if svc not in by_name:
                continue
            _, a = parse(by_name[svc])
            assert a.vehicle.startswith("udpout:") and links[veh].startswith("udpin:")
            assert a.vehicle.split(":", 1)[1] == links[veh].split(":", 1)[1]
            host = links[veh].split(":")[1]
            assert host == "127.0.0.1"  # compose: the service lives in its vehicle's network namespace
            assert by_name[svc].depends_on == ("clock", veh) and by_name[svc].vehicle == veh
        ports = [int(u.rsplit(":", 1)[1]) for u in links.values()]
        assert len(set(ports)) == len(ports)
    # the two topologies differ only in their endpoint arguments
    for a_spec, b_spec in zip(local, compose, strict=True):
        assert a_spec.name == b_spec.name and a_spec.env == b_spec.env and a_spec.ready == b_spec.ready
        assert a_spec.depends_on == b_spec.depends_on and a_spec.passthrough == b_spec.passthrough
        assert a_spec.vehicle == b_spec.vehicle
        assert strip_endpoints(a_spec.argv) == strip_endpoints(b_spec.argv)


def test_default_scenario_by_hand():
    specs = plan(ns(config="configs/terrain32.yaml", budget_cells=27, out="out/compose"), topology="compose")
    assert [s.name for s in specs] == ["clock", "uav", "ugv1", "ugv2", "ugv3",
                                       "supporter", "seeker1", "seeker2", "seeker3"]
    by = {s.name: s.argv for s in specs}
    scen = ["--config", "configs/terrain32.yaml", "--framework", "milp1", "--budget-cells", "27"]
    zc = ["--zenoh-mode", "client", "--zenoh-connect", "tcp/zenoh:7447"]
    assert by["clock"] == ["flysend", "service", "clock", *scen, "--run-id", "run", "--out", "out/compose", *zc]
    assert by["seeker2"] == ["flysend", "service", "seeker", "--seeker", "2", *scen, "--run-id", "run",
                             "--vehicle", "udpout:127.0.0.1:14542", *zc]
    assert by["ugv2"] == ["flysend", "sitl", "ugv", "--seeker", "2", "--config", "configs/terrain32.yaml",
                          "--budget-cells", "27", "--link", "udpin:127.0.0.1:14542", "--lockstep"]
    assert by["supporter"][-6:] == ["--vehicle", "udpout:127.0.0.1:14540", *zc]
    assert by["uav"][-3:] == ["--link", "udpin:127.0.0.1:14540", "--lockstep"]


def test_local_endpoints_by_hand():
    ep = local_endpoints(["uav", "ugv1"], bus_port=7000, udp_ports=[15000, 15001])
    specs = plan(ns(), n_seekers=1, endpoints=ep)
    by = {s.name: s.argv for s in specs}
    assert by["clock"][-5:] == ["--zenoh-mode", "peer", "--zenoh-listen", "tcp/127.0.0.1:7000", "--zenoh-gossip"]
    assert by["seeker1"][-9:] == ["--vehicle", "udpout:127.0.0.1:15001", "--zenoh-mode", "peer",
                                  "--zenoh-listen", "tcp/127.0.0.1:0", "--zenoh-connect", "tcp/127.0.0.1:7000",
                                  "--zenoh-gossip"]
    assert by["uav"][-3:] == ["--link", "udpin:127.0.0.1:15000", "--lockstep"]
    with pytest.raises(ValueError, match="2 vehicles need 2 UDP ports"):
        local_endpoints(["uav", "ugv1"], udp_ports=[1])
    with pytest.raises(ValueError, match="topology"):
        plan(ns(), topology="k8s", n_seekers=1)


def test_ui_has_no_supporter_and_team_size_from_config(tmp_path):
    cfg = yaml.safe_load(Path(CONFIG).read_text())
    cfg["map"] = str(ROOT / "configs" / "maps" / "terrain32.yaml")
    cfg["team"]["seekers"] = cfg["team"]["seekers"][:2]
    path = tmp_path / "two.yaml"
    path.write_text(yaml.safe_dump(cfg))
    assert [s.name for s in plan(ns(config=str(path), framework="ui"))] == ["clock", "ugv1", "ugv2",
                                                                           "seeker1", "seeker2"]
    assert len(plan(ns(config=str(path), trial=4))) == 3 + 2 * 2
    assert len(plan(ns())) == 3 + 2 * 3


def test_signing_key_passed_through_never_written(monkeypatch):
    key = "ab" * 32
    monkeypatch.setenv(ENV_VAR, key)
    specs = plan(ns(), n_seekers=2)
    assert key not in repr(specs) and key not in lp.format_plan(specs)
    for s in specs:
        assert child_env(s)[ENV_VAR] == key
        assert ENV_VAR not in child_env(s, {"PATH": "/bin"})
        assert child_env(s, {"PYTHONUNBUFFERED": "0"})["PYTHONUNBUFFERED"] == "1"


def parser():
    from services.commands.cli import OneLineParser

    p = OneLineParser(prog="flysend")
    sub = p.add_subparsers(dest="command", parser_class=OneLineParser)
    cmd_launch.register(sub)
    return p


def test_cli_plan_command(capsys):
    p = parser()
    helps = [line.split()[0] for line in p.format_help().splitlines() if line.startswith("    ")]
    assert "launch" in helps and "plan" not in helps
    a = p.parse_args(["plan", "--config", CONFIG, "--framework", "fi1", "--out", "o", "--topology", "compose"])
    assert a.func(a) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [x.split(":", 1)[0] for x in lines] == expected_names(3, "fi1")
    assert lines[0] == (f"clock: PYTHONUNBUFFERED=1 flysend service clock --config {CONFIG} --framework fi1 "
                        "--run-id run --out o --zenoh-mode client --zenoh-connect tcp/zenoh:7447")
    a = p.parse_args(["launch", "--framework", "milp1", "--out", "o"])
    assert (a.watchdog_s, a.grace_s, a.run_id, a.config) == (None, 5.0, "run", "configs/terrain32.yaml")


FAKE_CLOCK = textwrap.dedent("""\
    import json, sys
    print("clock ready", flush=True)
    out = sys.argv[1]
    res = {"seekers": [{"cost": 12.5, "reached": True}, {"cost": 3.0, "reached": %s}],
           "total_cost": 15.5, "cells_sent": 7, "all_reached": %s}
    open(out + "/result.json", "w").write(json.dumps(res))
    """)


@pytest.mark.parametrize("reached, rc", [(True, 0), (False, 1)])
def test_cmd_launch_runs_the_plan_and_prints_the_table(monkeypatch, tmp_path, capsys, reached, rc):
    out = tmp_path / "run"
    script = FAKE_CLOCK % (reached, reached)

    def fake_plan(args, *, topology):
        assert topology == "local" and args.out == str(out)
        return [ProcessSpec("uav", [sys.executable, "-c", "print('uav ready', flush=True)\nimport signal\n"
                                    "signal.pause()"], {}, lp.READY),
                ProcessSpec("clock", [sys.executable, "-c", script, str(out)], {})]

    monkeypatch.setattr(cmd_launch, "plan", fake_plan)
    a = parser().parse_args(["launch", "--framework", "milp1", "--out", str(out)])
    assert cmd_launch.cmd_launch(a) == rc
    text = capsys.readouterr().out
    assert "[uav] uav ready" in text and "[clock] clock ready" in text
    assert "| MILP₁" in text and "15.5" in text and f"result: {out / 'result.json'}" in text
    assert json.loads((out / "result.json").read_text())["cells_sent"] == 7
    assert (out / "logs" / "uav.log").read_text() == "uav ready\n"


def test_cmd_launch_rejects_bad_run_id(tmp_path):
    a = parser().parse_args(["launch", "--framework", "ui", "--out", str(tmp_path), "--run-id", "a/b"])
    with pytest.raises(UserError, match="--run-id"):
        cmd_launch.cmd_launch(a)


def test_local_argv_uses_this_interpreter():
    assert lp._local_argv(["flysend", "service", "clock"]) == [sys.executable, "-m", "services.commands.cli",
                                                                "service", "clock"]
    assert lp._local_argv(["/bin/true", "x"]) == ["/bin/true", "x"]


def test_real_launch_equals_in_process_run(tmp_path, capsys):
    """Every real process (clock, uav, ugv1, supporter, seeker1) on loopback: same result as `flysend run`."""
    from services.commands.scenario_args import resolve_scenario
    from services.runtime.runs import run_one

    cfg = yaml.safe_load(Path(CONFIG).read_text())
    cfg["map"] = str(ROOT / "configs" / "maps" / "terrain32.yaml")
    cfg["team"]["seekers"] = cfg["team"]["seekers"][:1]
    path = tmp_path / "one.yaml"
    path.write_text(yaml.safe_dump(cfg))
    out = tmp_path / "launch"
    a = parser().parse_args(["launch", "--config", str(path), "--framework", "milp1", "--budget-cells", "9",
                             "--out", str(out), "--watchdog-s", "120"])
    rc = cmd_launch.cmd_launch(a)
    text = capsys.readouterr().out
    assert rc == 0, text
    assert {p.stem for p in (out / "logs").iterdir()} == {"clock", "uav", "ugv1", "supporter", "seeker1"}
    assert "[seeker1] " in text and "[uav] " in text and "| MILP₁" in text
    sc, team, budget = resolve_scenario(a)
    ref = run_one(sc, "milp1", budget, team, None, None).to_json()
    got = json.loads((out / "result.json").read_text())
    for key in ("seekers", "total_cost", "cells_sent", "bits_sent", "steps", "all_reached", "budget_cells"):
        assert got[key] == ref[key], key
    assert (out / "wire.mcap").stat().st_size > 0


@pytest.mark.parametrize("topology", ["local", "compose"])
@pytest.mark.parametrize("framework", ["ui", "milp1"])
def test_real_commands_accept_the_plan(topology, framework):
    """The plan parses with the real `flysend service` / `flysend sitl` definitions too."""
    from services.commands.cli import build_parser

    p = build_parser()
    for spec in plan(ns(framework=framework, trial=2, budget_bits=170), topology=topology):
        a = p.parse_args(spec.argv[1:])
        assert a.config == CONFIG and a.trial == 2 and a.budget_bits == 170
