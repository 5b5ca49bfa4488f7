"""The README's conformance commands (and docs/protocol.md's), run verbatim by bash.

They run in a fresh folder holding the checkout's ``configs`` and ``tests`` (so ``out/`` is the
test's own), with the installed ``flysend`` on PATH and ``GCS_PORT`` set to a free port (the
README's ``${GCS_PORT:-14550}``). A line ending in `` &`` runs in the background (and is stopped
at the end).
"""
from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.timeout(180)

ROOT = Path(__file__).resolve().parents[1]


def block(doc: Path, heading: str) -> list[str]:
    text = doc.read_text()
    section = text[text.index(heading):]
    code = re.search(r"```sh\n(.*?)```", section, re.S).group(1)
    return [line for line in code.splitlines() if line.startswith("flysend ")]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_readme_conformance_commands_run_as_shown(tmp_path):
    readme = block(ROOT / "README.md", "## Conformance")
    protocol = block(ROOT / "docs" / "protocol.md", "## 11.")
    assert len(readme) == 3 and set(protocol) <= set(readme), (readme, protocol)
    for name in ("configs", "tests"):
        (tmp_path / name).symlink_to(ROOT / name)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "GCS_PORT": str(free_udp_port()),
           "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    background = []
    try:
        for line in readme:
            bg = line.endswith(" &")
            # bash runs a lone command in place (exec), so the background one is the SITL itself
            argv = ["bash", "-c", line.removesuffix(" &")]
            if bg:
                p = subprocess.Popen(argv, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True)
                assert "ready on" in p.stdout.readline()
                background.append(p)
                continue
            res = subprocess.run(argv, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=150)
            assert res.stderr == "", res.stderr
            assert "PASSED" in res.stdout.splitlines()[-1] or "FAILED" in res.stdout.splitlines()[-1]
            if "conformance agent" in line:
                assert res.returncode == 0, res.stdout
                assert json.loads((tmp_path / "out" / "conformance" / "agent.json").read_text())["passed"]
            else:
                report = json.loads((tmp_path / "out" / "conformance" / "vehicle.json").read_text())
                failed = {c["name"] for c in report["checks"] if not c["passed"] and c["required"]}
                from test_conformance_vehicle import KNOWN_SITL_GAPS

                assert failed <= KNOWN_SITL_GAPS, res.stdout
                assert res.returncode == (1 if failed else 0)
                assert (tmp_path / "out" / "conformance" / "vehicle.xml").read_bytes().startswith(b"<?xml")
    finally:
        for p in background:
            p.terminate()
            p.communicate(timeout=10)
