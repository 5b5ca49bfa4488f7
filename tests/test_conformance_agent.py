"""`flysend conformance agent` against the minimal seeker written from docs/protocol.md, flysend's own
services, and a supporter that overspends the budget.

Every run is the real command line: a Zenoh router on 127.0.0.1, the played agents and vehicles in the
checker's process, the agent under test as its own process.
"""
from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parents[1]
MINIMAL = ROOT / "tests" / "minimal_seeker" / "seeker.py"
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
SERVICE = ("{python} -m services.commands.cli service %s --config {config} --framework {framework} "
           "--budget-cells %s --run-id {run} --zenoh-mode client --zenoh-connect {connect} --vehicle {vehicle}")


def conformance(tmp_path: Path, *args: str) -> tuple[int, dict, ET.Element, str]:
    j, x = tmp_path / "a.json", tmp_path / "a.xml"
    res = subprocess.run([sys.executable, "-m", "services.commands.cli", "conformance", "agent", *args,
                          "--json", str(j), "--junit", str(x), "--log", str(tmp_path / "agent.log")],
                         capture_output=True, text=True, cwd=ROOT, env=ENV, timeout=110)
    assert res.stderr == "", res.stderr
    report = json.loads(j.read_text())
    junit = ET.parse(x).getroot()
    assert [c.get("name") for c in junit.findall("./testsuite/testcase")] == [c["name"] for c in report["checks"]]
    assert res.returncode == (0 if report["passed"] else 1)
    return res.returncode, report, junit, res.stdout


def failed(report: dict) -> set[str]:
    return {c["name"] for c in report["checks"] if not c["passed"]}


def test_the_minimal_seeker_imports_nothing_of_flysend():
    tree = ast.parse(MINIMAL.read_text())
    mods = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    mods |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert mods - set(sys.stdlib_module_names) == {"zenoh", "pymavlink"}, mods
    assert "__import__" not in MINIMAL.read_text() and "import_module" not in MINIMAL.read_text()


def test_the_minimal_seeker_passes_with_signing(tmp_path):
    key = tmp_path / "key.hex"
    key.write_text(os.urandom(32).hex())
    rc, report, _, table = conformance(tmp_path, "--role", "seeker", "--signing-key-file", str(key),
                                       "--cmd", f"{{python}} {MINIMAL} {{run_file}}")
    assert rc == 0 and not failed(report), table
    names = {c["name"] for c in report["checks"]}
    assert {"agent.message_format", "agent.step_protocol", "agent.acks", "agent.duplicate_and_late_messages",
            "agent.silent_peer", "agent.forgeries_ignored", "agent.final_report", "agent.exit"} <= names
    for c in report["checks"]:
        assert c["spec"].startswith("docs/protocol.md §"), c


@pytest.mark.timeout(240)  # two runs
def test_flysend_supporter_passes_and_an_overspending_one_fails(tmp_path):
    key = tmp_path / "key.hex"
    key.write_text(os.urandom(32).hex())
    rc, report, _, table = conformance(tmp_path, "--role", "supporter", "--budget-cells", "3",
                                       "--signing-key-file", str(key), "--cmd",
                                       SERVICE % ("supporter", "{budget_cells}") + " --signing-key-file {key_file}")
    assert rc == 0 and not failed(report), table
    assert "agent.forgeries_ignored" in {c["name"] for c in report["checks"]}
    # The same supporter told B = 20 cells while the run's B is 3: it overspends, and is caught.
    rc, report, junit, table = conformance(tmp_path, "--role", "supporter", "--budget-cells", "3",
                                           "--cmd", SERVICE % ("supporter", "20"))
    assert rc == 1 and failed(report) == {"agent.budget"}, table
    assert "over budget" in next(c for c in report["checks"] if c["name"] == "agent.budget")["detail"]
    assert [c.get("name") for c in junit.iter("testcase") if c.find("failure") is not None] == ["agent.budget"]


def test_a_seeker_that_never_acknowledges_fails_the_ack_check(tmp_path):
    broken = tmp_path / "no_acks.py"
    broken.write_text(f"import runpy, sys\nsys.argv = [{str(MINIMAL)!r}] + sys.argv[1:]\n"
                      f"ns = runpy.run_path({str(MINIMAL)!r}, run_name='seeker')\n"
                      "ns['Seeker'].send_ack = lambda self: None\nsys.exit(ns['main'](sys.argv[1:]))\n")
    rc, report, _, table = conformance(tmp_path, "--role", "seeker", "--cmd", f"{{python}} {broken} {{run_file}}")
    assert rc == 1 and failed(report) == {"agent.acks"}, table


def test_an_agent_that_never_joins_fails_fast(tmp_path):
    rc, report, _, table = conformance(tmp_path, "--role", "seeker", "--timeout", "3",
                                       "--cmd", "{python} -c \"import sys; sys.exit(3)\"")
    assert rc == 1 and "agent.subscribes" in failed(report), table


@pytest.mark.parametrize("args,needle", [
    (["--role", "seeker", "--cmd", "run {nope}"], "--cmd: 'nope'"),
    (["--role", "seeker", "--cmd", "x", "--seeker", "9"], "--seeker: 9 is not a seeker"),
    (["--role", "seeker", "--cmd", "x", "--steps", "1"], "--steps: 1 must be in"),
])
def test_bad_input_is_one_line_and_exit_2(args, needle, capsys):
    from services.commands.cli import main

    assert main(["conformance", "agent", *args]) == 2
    err = capsys.readouterr().err
    assert needle in err and len(err.strip().splitlines()) == 1, err


def test_a_seeker_whose_replay_state_takes_forged_timestamps_fails_the_forgery_check(tmp_path):
    """pymavlink 2.4's order (the stream's timestamp recorded before the signature is compared): the
    forged MAP_CELLS, stamped ahead, makes the supporter's honest cells after it look like replays."""
    key = tmp_path / "key.hex"
    key.write_text(os.urandom(32).hex())
    broken = tmp_path / "timestamp_first.py"
    broken.write_text(f"import hashlib, runpy, sys\nsys.argv = [{str(MINIMAL)!r}] + sys.argv[1:]\n"
                      f"ns = runpy.run_path({str(MINIMAL)!r}, run_name='seeker')\n"
                      "def signed_ok(self, f):\n"
                      "    ts, stream = int.from_bytes(f[-12:-6], 'little'), (f[-13], f[5], f[6])\n"
                      "    if not f[2] & 1 or ts <= self.last.get(stream, -1):\n"
                      "        return False\n"
                      "    self.last[stream] = ts\n"
                      "    return hashlib.sha256(self.key + f[:-6]).digest()[:6] == f[-6:]\n"
                      "ns['Receiver'].signed_ok = signed_ok\nsys.exit(ns['main'](sys.argv[1:]))\n")
    rc, report, _, table = conformance(tmp_path, "--role", "seeker", "--signing-key-file", str(key),
                                       "--cmd", f"{{python}} {broken} {{run_file}}")
    assert rc == 1 and "agent.forgeries_ignored" in failed(report), table
    assert failed(report) <= {"agent.forgeries_ignored", "agent.acks"}, table
    detail = next(c for c in report["checks"] if c["name"] == "agent.forgeries_ignored")["detail"]
    assert "went unacknowledged" in detail, detail
