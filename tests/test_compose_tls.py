"""docker-compose.tls.yml: the TLS + access-control overlay, generated from the launch plan."""
from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from services.processes import launch_plan as lp

sys.path.insert(0, str(Path(__file__).parent))
from test_compose import compose_binary  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def test_committed_overlay_is_generated():
    assert (ROOT / "docker-compose.tls.yml").read_text() == lp.render_compose_tls()


def test_tls_plan_differs_from_compose_only_in_the_bus_endpoints():
    args = lp.compose_args()
    plain = {s.name: s for s in lp.plan(args, topology="compose")}
    tls = {s.name: s for s in lp.plan(args, topology="compose-tls")}
    assert plain.keys() == tls.keys()

    def strip(argv):
        out, skip = [], 0
        for a in argv:
            if skip:
                skip -= 1
                continue
            if a.startswith("--zenoh-"):
                skip = 1
                continue
            out.append(a)
        return out

    for name in plain:
        assert strip(plain[name].argv) == strip(tls[name].argv), name
        assert plain[name].env == tls[name].env
        if any(a.startswith("--zenoh-") for a in plain[name].argv):
            argv = tls[name].argv
            assert argv[argv.index("--zenoh-tls-name") + 1] == name  # its certificate's common name
            assert "tls/zenoh:7447" in argv


def test_each_container_mounts_only_its_own_key():
    doc = yaml.safe_load((ROOT / "docker-compose.tls.yml").read_text())
    for name, svc in doc["services"].items():
        keys = [v for v in svc.get("volumes", []) if v.split(":")[0].endswith(".key")]
        own = "router" if name == lp.COMPOSE_ROUTER_SERVICE else name
        assert len(keys) == 1 and keys[0].startswith(f"./out/certs/{own}.key:"), (name, keys)


def test_compose_validates_the_merged_files(tmp_path):
    binary = compose_binary()
    if binary is None:
        pytest.skip("compose-go (the Compose v2 binary) is not installed")
    for name in ("docker-compose.yml", "docker-compose.tls.yml"):
        shutil.copy(ROOT / name, tmp_path / name)
    shutil.copytree(ROOT / "docker", tmp_path / "docker")
    shutil.copytree(ROOT / "configs", tmp_path / "configs")
    r = subprocess.run([str(binary), "-f", "docker-compose.yml", "-f", "docker-compose.tls.yml", "config", "-q"],
                       cwd=tmp_path, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
