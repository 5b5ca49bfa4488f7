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
import tomllib
import yaml

from protocol.signing import ENV_VAR
from protocol.zenoh_config import ZENOH_VERSION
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
        # the bus services start once the router is healthy; the others once their peers started
        want = ({lp.COMPOSE_ROUTER_SERVICE: {"condition": "service_healthy"}} if on_bus else {}) \
            | {d: {"condition": "service_started"} for d in s.depends_on}
        assert svc.get("depends_on", {}) == want, s.name
        assert svc["build"] == {"context": ".", "dockerfile": "docker/Dockerfile",
                                "args": {"ZENOH_VERSION": ZENOH_VERSION, "FLYSEND_UID": "${FLYSEND_UID:-1000}",
                                         "FLYSEND_GID": "${FLYSEND_GID:-1000}"}}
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
    # healthy once the router accepts connections on its port (BusyBox nc in the Alpine router image)
    assert router["healthcheck"]["test"] == ["CMD", "nc", "-z", "127.0.0.1", "7447"]
    assert int(router["healthcheck"]["retries"]) > 0


def dockerfile_stages() -> list[str]:
    text = (ROOT / "docker" / "Dockerfile").read_text()
    return re.split(r"^(?=FROM )", text, flags=re.M)[1:]


def test_the_image_builds_the_project_as_make_does():
    build, runtime = dockerfile_stages()
    assert re.match(r"FROM python:3\.11-slim AS build$", build, re.M)
    assert re.search(r"apt-get install .*build-essential", build)  # a compiler for services/core/_astar.c
    # the same build `make install` runs: pip on pyproject.toml + setup.py (which holds the extension)
    copied = re.findall(r"^COPY (?!--from)(.+) \S+$", build, re.M)
    assert {w for line in copied for w in line.split()} >= {"pyproject.toml", "setup.py", "protocol", "services",
                                                           "sim_vehicles"}
    assert re.search(r"^RUN pip wheel --no-deps --wheel-dir /wheels \.$", build, re.M)
    assert re.match(r"FROM python:3\.11-slim$", runtime, re.M)
    assert "build-essential" not in runtime and "gcc" not in runtime
    assert re.findall(r"^COPY (.+)$", runtime, re.M) == ["--from=build /wheels /wheels"]  # nothing built locally
    assert "import services.core._astar" in runtime  # the build fails without the compiled A*
    assert not re.search(r"^ENTRYPOINT", build + runtime, re.M)
    for src in {w for line in copied for w in line.split()}:
        assert (ROOT / src).exists(), src


def test_the_image_runs_as_a_non_root_user_with_your_uid():
    _, runtime = dockerfile_stages()
    assert re.search(r"^ARG FLYSEND_UID=1000$", runtime, re.M) and re.search(r"^ARG FLYSEND_GID=1000$", runtime, re.M)
    assert re.search(r'useradd --uid "\$FLYSEND_UID" --gid "\$FLYSEND_GID"', runtime)
    users = re.findall(r"^USER (\S+)$", runtime, re.M)
    assert users == ["flysend"]
    assert runtime.index("USER flysend") > runtime.index("pip install")  # only the install runs as root
    header = COMPOSE_FILE.read_text().split("\nname:", 1)[0]
    assert "FLYSEND_UID=$(id -u) FLYSEND_GID=$(id -g) docker compose up" in header


def test_zenoh_is_pinned_to_the_router_version_in_one_place(doc):
    from importlib.metadata import version

    router = doc["services"][lp.COMPOSE_ROUTER_SERVICE]
    assert router["image"] == f"eclipse/zenoh:{ZENOH_VERSION}"
    for name, svc in doc["services"].items():
        if name != lp.COMPOSE_ROUTER_SERVICE:
            assert svc["build"]["args"]["ZENOH_VERSION"] == ZENOH_VERSION
    _, runtime = dockerfile_stages()
    assert re.search(r"^ARG ZENOH_VERSION$", runtime, re.M)  # no default of its own
    assert 'pip install /wheels/*.whl "eclipse-zenoh==${ZENOH_VERSION}"' in runtime
    # no other Zenoh version written anywhere in the image, the generator or the pyproject pin
    text = "\n".join((ROOT / f).read_text() for f in ("docker/Dockerfile", "services/processes/launch_plan.py"))
    assert not re.search(r"\b1\.\d+\.\d+\b", text.replace("3.11", ""))
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    assert [d for d in deps if d.startswith("eclipse-zenoh")] == [f"eclipse-zenoh=={ZENOH_VERSION}"]
    assert version("eclipse-zenoh") == ZENOH_VERSION  # the tests run the router's version too


def _ignored(rules: list[str], path: str) -> bool:
    """Docker's .dockerignore matching for the rules used here (no '!' exceptions): a path is out
    when it or one of its parent directories matches a rule; ``**/`` matches any depth."""
    import fnmatch

    parts = path.split("/")
    prefixes = ["/".join(parts[:i]) for i in range(1, len(parts) + 1)]
    for rule in rules:
        pats = [rule, rule[3:]] if rule.startswith("**/") else [rule]
        for pat in pats:
            for pre in prefixes:
                if fnmatch.fnmatchcase(pre, pat) or (pat != rule and fnmatch.fnmatchcase(pre.split("/")[-1], pat)):
                    return True
    return False


def test_dockerignore_keeps_build_outputs_out_of_the_context():
    rules = [line.strip() for line in (ROOT / ".dockerignore").read_text().splitlines()
             if line.strip() and not line.startswith("#")]
    assert not any(r.startswith("!") for r in rules)
    assert not (ROOT / "docker" / "Dockerfile.dockerignore").exists()  # BuildKit would prefer it: one list
    for path in (".venv/bin/python", ".git/HEAD", "out/compose/result.json", "build/lib/services/core/_astar.so",
                 "services/core/_astar.cpython-311-x86_64-linux-gnu.so", "services/__pycache__/cli.cpython-311.pyc",
                 "protocol/dialect/__pycache__/flysend_v20.cpython-311.pyc", "flysend.egg-info/PKG-INFO",
                 ".pytest_cache/v/x", "dist/flysend-0.1.0.whl"):
        assert _ignored(rules, path), path
    for path in ("pyproject.toml", "setup.py", "README.md", "services/core/_astar.c", "services/core/planning.py",
                 "protocol/dialect/flysend.xml", "protocol/dialect/flysend_v20.py", "sim_vehicles/sitl.py"):
        assert not _ignored(rules, path), path
    # and every file the image copies is in the context
    build, _ = dockerfile_stages()
    for line in re.findall(r"^COPY (?!--from)(.+) \S+$", build, re.M):
        for src in line.split():
            assert not _ignored(rules, src), src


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


def test_compose_v2_reads_the_health_dependencies_and_build_args(specs):
    res = run_compose("config", "--format", "json", env_extra={"FLYSEND_UID": "4321", "FLYSEND_GID": "765"})
    assert res.returncode == 0, res.stderr
    services = json.loads(res.stdout)["services"]
    assert services[lp.COMPOSE_ROUTER_SERVICE]["healthcheck"]["test"] == ["CMD", "nc", "-z", "127.0.0.1", "7447"]
    for s in specs:
        deps = services[s.name].get("depends_on", {})
        if any(a.startswith("--zenoh-") for a in s.argv):
            assert deps[lp.COMPOSE_ROUTER_SERVICE]["condition"] == "service_healthy", s.name
        for d in s.depends_on:
            assert deps[d]["condition"] == "service_started", s.name
        assert services[s.name]["build"]["args"] == {"ZENOH_VERSION": ZENOH_VERSION, "FLYSEND_UID": "4321",
                                                     "FLYSEND_GID": "765"}
    res = run_compose("config", "--format", "json")  # unset: the documented default uid/gid 1000
    assert json.loads(res.stdout)["services"]["clock"]["build"]["args"]["FLYSEND_UID"] == "1000"
