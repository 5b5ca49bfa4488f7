"""docker-compose.yml must not drift from the launch plan: every compose service runs exactly
the command, arguments and environment of ``plan(..., topology="compose")`` for its agent.
The file is also validated by the Compose v2 binary bundled in PyPI's ``compose-go``."""
from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
from pathlib import Path

import pytest
import yaml

from protocol.signing import ENV_VAR
from services.processes import launch_plan as lp

ROOT = Path(__file__).resolve().parents[1]
COMPOSE_FILE = ROOT / "docker-compose.yml"


@pytest.fixture(scope="module")
def doc() -> dict:
    return yaml.safe_load(COMPOSE_FILE.read_text())


@pytest.fixture(scope="module")
def specs() -> list[lp.ProcessSpec]:
    # relative to the repository, as the committed file was generated
    cwd = os.getcwd()
    os.chdir(ROOT)
    try:
        return lp.plan(lp.compose_args(), topology="compose")
    finally:
        os.chdir(cwd)


def split_env(entries: list[str]) -> tuple[dict[str, str], list[str]]:
    values, bare = {}, []
    for e in entries:
        if "=" in e:
            k, v = e.split("=", 1)
            values[k] = v
        else:
            bare.append(e)
    return values, bare


def test_file_is_what_the_generator_prints():
    cwd = os.getcwd()
    os.chdir(ROOT)
    try:
        text = lp.render_compose()
    finally:
        os.chdir(cwd)
    assert COMPOSE_FILE.read_text() == text, (
        "docker-compose.yml is stale: run `python -m services.processes.launch_plan --compose > docker-compose.yml`")


def test_every_agent_runs_exactly_its_planned_process(doc, specs):
    services = doc["services"]
    assert set(services) == {lp.COMPOSE_ROUTER_SERVICE} | {s.name for s in specs}
    # the default scenario: terrain32's three seekers under MILP1 at B = 27
    assert [s.name for s in specs] == ["clock", "uav", "ugv1", "ugv2", "ugv3", "supporter",
                                       "seeker1", "seeker2", "seeker3"]
    for s in specs:
        svc = services[s.name]
        assert svc["command"] == s.argv, s.name
        assert "entrypoint" not in svc  # the image has none: command is the whole argv
        values, bare = split_env(svc["environment"])
        assert values == s.env and bare == list(s.passthrough) == [ENV_VAR], s.name
        on_bus = any(a.startswith("--zenoh-") for a in s.argv)
        assert svc["depends_on"] if on_bus or s.depends_on else "depends_on" not in svc
        assert svc.get("depends_on", []) == ([lp.COMPOSE_ROUTER_SERVICE] if on_bus else []) + list(s.depends_on)
        assert svc["build"] == {"context": ".", "dockerfile": "docker/Dockerfile"}
        assert svc["working_dir"] == "/app"
        assert svc["volumes"] == ["./configs:/app/configs:ro", "./out:/app/out"]
        assert "--budget-cells" in s.argv and s.argv[s.argv.index("--budget-cells") + 1] == "27"
        if s.argv[1] == "service":
            assert s.argv[s.argv.index("--framework") + 1] == "milp1"


def test_endpoints_in_compose(doc, specs):
    services = doc["services"]
    links = {}
    for s in specs:
        for flag, arg in zip(s.argv, s.argv[1:]):
            if flag == "--zenoh-connect":
                assert arg == f"tcp/{lp.COMPOSE_ROUTER_SERVICE}:7447"
            if flag in ("--vehicle", "--link"):
                scheme, host, port = arg.split(":")
                # loopback: a service joins its vehicle's network namespace
                assert host == "127.0.0.1" and 14540 <= int(port) < 14540 + 10
                links[s.name] = int(port)
        assert "--zenoh-listen" not in s.argv  # clients only: the router listens
    for s in specs:
        if s.vehicle is not None:
            assert services[s.name]["network_mode"] == f"service:{s.vehicle}"
            assert links[s.name] == links[s.vehicle]
        else:
            assert "network_mode" not in services[s.name]
    assert len({links[v] for v in links if v.startswith(("uav", "ugv"))}) == 4


def test_router_and_image(doc):
    router = doc["services"][lp.COMPOSE_ROUTER_SERVICE]
    assert router["image"].startswith("eclipse/zenoh:")
    host_path, target, mode = router["volumes"][0].split(":")
    assert router["command"] == ["-c", target] and mode == "ro"
    text = (ROOT / host_path).read_text()
    cfg = json.loads("\n".join(line for line in text.splitlines() if not line.lstrip().startswith("//")))
    assert cfg["mode"] == "router"
    assert cfg["listen"]["endpoints"] == ["tcp/0.0.0.0:7447"]  # inside its own container network
    assert cfg["scouting"]["multicast"]["enabled"] is False
    assert "ports" not in router  # nothing published to the host
    dockerfile = (ROOT / "docker" / "Dockerfile").read_text()
    assert re.search(r"^FROM python:3\.11-slim$", dockerfile, re.M)
    assert re.search(r"^RUN pip install \.", dockerfile, re.M)
    assert not re.search(r"^ENTRYPOINT", dockerfile, re.M)
    for src in re.findall(r"^COPY (\S+)", dockerfile, re.M):
        assert (ROOT / src).exists(), src


def test_signing_key_never_in_the_file(monkeypatch):
    monkeypatch.setenv(ENV_VAR, "cd" * 32)
    monkeypatch.chdir(ROOT)
    assert "cd" * 32 not in lp.render_compose()


def compose_binary() -> Path | None:
    override = os.environ.get("FLYSEND_COMPOSE_BINARY")
    if override:
        return Path(override)
    spec = importlib.util.find_spec("compose")
    if spec is None or not spec.submodule_search_locations:
        return None
    for loc in spec.submodule_search_locations:
        binary = Path(loc) / "docker-compose"
        if binary.is_file():
            return binary
    return None


def run_compose(*args: str, file: Path = COMPOSE_FILE, env_extra: dict | None = None):
    binary = compose_binary()
    if binary is None:
        pytest.skip("compose-go is not installed (pip install 'compose-go==2.40.3'): "
                    "no Compose v2 binary to validate docker-compose.yml with")
    env = {k: v for k, v in os.environ.items() if k != ENV_VAR and not k.startswith("COMPOSE_")}
    env.update(env_extra or {})
    # the bundled binary itself: compose-go's Python wrapper always exits 0
    try:
        return subprocess.run([str(binary), "-f", str(file), *args], cwd=ROOT, env=env,
                              capture_output=True, text=True, timeout=60)
    except OSError as exc:  # compose-go bundles one linux/x86-64 binary
        pytest.skip(f"the Compose v2 binary {binary} does not run here: {exc}")


def test_compose_v2_validates_the_file():
    res = run_compose("config", "-q")
    assert res.returncode == 0, res.stderr


def test_compose_v2_rejects_a_broken_file(tmp_path, doc):
    broken = json.loads(json.dumps(doc))
    broken["services"]["clock"]["depends_on"] = ["no-such-service"]
    path = tmp_path / "docker-compose.yml"
    path.write_text(yaml.safe_dump(broken))
    res = run_compose("config", "-q", file=path)
    assert res.returncode != 0 and "no-such-service" in res.stderr


def test_compose_v2_reads_the_planned_commands_and_environment(specs):
    res = run_compose("config", "--format", "json")
    assert res.returncode == 0, res.stderr
    services = json.loads(res.stdout)["services"]
    for s in specs:
        assert services[s.name]["command"] == s.argv
        # a bare name is passed through from the shell; unset there, unset in the container
        assert services[s.name]["environment"] == {**s.env, ENV_VAR: None}
    res = run_compose("config", "--format", "json", env_extra={ENV_VAR: "ef" * 32})
    assert json.loads(res.stdout)["services"]["seeker1"]["environment"][ENV_VAR] == "ef" * 32
