"""Every command the README or a doc shows is run verbatim by a test.

``shown_commands()`` collects each command line of every fenced block of README.md and docs/*.md.
Each one must be either run here, verbatim through ``bash`` (RUN_HERE), or run verbatim by the
test file named in RUN_ELSEWHERE, which reads it from that very doc (so an edit to the doc is what
that test runs). A command added to a doc without either fails ``test_every_shown_command_is_run``.

The two exceptions say why, and what stands in for running them (NOT_RUN): ``make test`` is what CI
itself runs (``.ci/run``), and ``docker compose up`` needs a Docker engine, which these machines do
not have: tests/test_compose.py and tests/test_compose_tls.py validate the same files with the
Compose v2 binary and check them against the launcher instead.
"""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
# The first word of a line that is a command (the blocks also hold directory trees and diagrams).
PROGRAMS = ("flysend", "make", "python", "python3", "mavlogdump.py", "mavproxy.py", "docker", "export",
            "bash", "umask", "npm", ".venv/bin/python", ".venv/bin/flysend")

# command -> the test file that runs it verbatim, read from the doc it is shown in.
RUN_ELSEWHERE = {
    "make demo": "tests/test_doc_commands.py",
    "flysend sitl uav --config configs/terrain32.yaml --gcs udpout:127.0.0.1:14550": "tests/test_sitl_px4.py",
    "flysend sitl uav --config configs/terrain32.yaml --gcs udpout:127.0.0.1:14550 --speedup 5":
        "tests/test_sitl_px4.py",
    "flysend sitl uav --config configs/terrain32.yaml --gcs udpout:127.0.0.1:${GCS_PORT:-14550} --speedup 5 &":
        "tests/test_conformance_readme.py",
    "flysend conformance vehicle udpin:127.0.0.1:${GCS_PORT:-14550} --json out/conformance/vehicle.json "
    "--junit out/conformance/vehicle.xml": "tests/test_conformance_readme.py",
    'flysend conformance agent --role seeker --cmd "{python} tests/minimal_seeker/seeker.py {run_file}" '
    "--json out/conformance/agent.json": "tests/test_conformance_readme.py",
    "flysend run --config configs/turtlebot3_world.yaml --framework milp1 --out out/tb3": "tests/test_readme_ecosystem.py",
    "flysend run --config configs/turtlebot3_world.yaml --framework milp1 --unknown free --out out/tb3-free":
        "tests/test_readme_ecosystem.py",
    "flysend run --config configs/turtlebot3_world.yaml --framework milp1 --crop-known --out out/tb3-crop":
        "tests/test_readme_ecosystem.py",
    "flysend launch --config configs/terrain32.yaml --framework milp1 --foxglove 127.0.0.1:${FOXGLOVE_PORT:-8765} "
    "--out out/live": "tests/test_live_view.py",
    "flysend log export-tlog out/tb3/wire.mcap out/tb3/run.tlog": "tests/test_readme_ecosystem.py",
    "flysend dialect --install": "tests/test_readme_ecosystem.py",
    "mavlogdump.py --dialect flysend --types FLYSEND_MAP_CELLS,HEARTBEAT,GLOBAL_POSITION_INT out/tb3/run.tlog":
        "tests/test_readme_ecosystem.py",
    "python -c \"from pymavlink import mavutil; print(mavutil.mavlink_connection('out/tb3/run.tlog', "
    "dialect='flysend').recv_match(type='FLYSEND_MAP_CELLS'))\"": "tests/test_readme_ecosystem.py",
    "mavproxy.py --master=udpin:127.0.0.1:${GCS_PORT:-14550} --dialect=flysend": "tests/test_readme_ecosystem.py",
    ".venv/bin/python bench/bench_launch.py --repeat 3 --out out/bench/launch.json": "tests/test_bench_launch.py",
    # security.md's soak: flat after the warm-up, growing with the old token ids, and the cause in pure Zenoh
    "flysend bench-load --size 32 --seekers 20 --n-h 5 --budget-cells 9 --mode lockstep --runs 30 --max-steps 2 "
    "--out out/soak": "tests/test_load.py",
    "flysend bench-load --size 32 --seekers 20 --n-h 5 --budget-cells 9 --mode lockstep --runs 12 --max-steps 2 "
    "--fresh-token-ids --out out/soak-fresh": "tests/test_load.py",
    "python bench/bench_zenoh_keys.py --sessions 21 --cycles 25": "tests/test_load.py",
}

# Run by this file: command -> what its output must show (run in a fresh directory, so nothing it
# writes lands in the checkout).
RUN_HERE = {
    'export FLYSEND_SIGNING_KEY=$(python -c "import secrets; print(secrets.token_hex(32))")':
        ("echo \"$FLYSEND_SIGNING_KEY\"", r"^[0-9a-f]{64}$"),
    "python -m protocol.certs certs/ --seekers 3 --router-host zenoh --router-host 192.0.2.10":
        ("ls certs", r"ca\.pem"),
    "python -m protocol.certs out/certs --seekers 3 --router-host zenoh": ("ls out/certs", r"router"),
    "python -m protocol.zenoh_security acl --run-id run --seekers 3 -o acl.json":
        ("python -c \"import json; print(sorted(json.load(open('acl.json'))))\"", r"\["),
}

NOT_RUN = {
    "make test": "CI's own command (.ci/run): running it from inside the suite would recurse",
    "docker compose up --build --abort-on-container-failure":
        "no Docker engine here: tests/test_compose.py validates docker-compose.yml with the Compose v2 binary",
    "docker compose -f docker-compose.yml -f docker-compose.tls.yml up --build --abort-on-container-failure":
        "no Docker engine here: tests/test_compose_tls.py validates both files with the Compose v2 binary",
}


def shown_commands() -> list[tuple[str, str]]:
    """(doc, command) for every command line of every fenced block, trailing comments cut."""
    out = []
    for doc in DOCS:
        for body in re.findall(r"^```[a-z]*\n(.*?)^```", doc.read_text(), re.S | re.M):
            for line in body.splitlines():
                cmd = re.sub(r"\s+#\s.*$", "", line).rstrip()
                if cmd and cmd.split()[0] in PROGRAMS:
                    out.append((str(doc.relative_to(ROOT)), cmd))
    return out


def env() -> dict:
    e = dict(os.environ)
    e["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{e.get('PATH', '')}"
    e["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), e.get("PYTHONPATH")]))
    return e


def test_the_docs_show_commands():
    cmds = {c for _, c in shown_commands()}
    assert {"make demo", "make test"} <= cmds and len(cmds) >= 20, cmds


def test_every_shown_command_is_run():
    unaccounted = [(d, c) for d, c in shown_commands() if c not in RUN_ELSEWHERE and c not in RUN_HERE
                   and c not in NOT_RUN]
    assert not unaccounted, ("commands shown in the docs that no test runs verbatim (add a test and register "
                             f"it here): {unaccounted}")


def test_each_registered_test_reads_the_doc_it_runs_from():
    for doc, cmd in shown_commands():
        test = RUN_ELSEWHERE.get(cmd)
        if test is None:
            continue
        text = (ROOT / test).read_text()
        for helper in re.findall(r"^\s*from (test_\w+) import", text, re.M):  # a shared reader of the doc
            text += (ROOT / "tests" / f"{helper}.py").read_text()
        assert Path(doc).name in text or doc in text, f"{test} runs `{cmd}` but never reads {doc}"


def test_nothing_registered_is_stale():
    shown = {c for _, c in shown_commands()}
    stale = (set(RUN_ELSEWHERE) | set(RUN_HERE) | set(NOT_RUN)) - shown
    assert not stale, f"registered but no longer shown in any doc: {stale}"


@pytest.mark.parametrize("cmd", sorted(RUN_HERE))
def test_shown_command_runs_verbatim(cmd, tmp_path):
    check, pattern = RUN_HERE[cmd]
    p = subprocess.run(["bash", "-ec", f"{cmd}\n{check}"], cwd=tmp_path, env=env(), capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert re.search(pattern, p.stdout, re.M), p.stdout


def test_make_demo_verbatim():
    """README's first command, as a new user types it in the checkout (the suite runs inside the
    environment `make` installed, so its stamp is current and the demo itself runs)."""
    line = next(c for d, c in shown_commands() if c == "make demo" and d == "README.md")
    p = subprocess.run(line.split(), cwd=ROOT, env=env(), capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "MILP" in p.stdout and "FI" in p.stdout and "UI" in p.stdout, p.stdout
    assert (ROOT / "out" / "demo" / "frames.png").stat().st_size > 10_000
