"""Ctrl-C on a real `flysend launch` mid-run: exit 130 and no process of the run left behind."""
from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

from test_supervisor import live_with_token, wait_gone

ROOT = Path(__file__).resolve().parents[1]


def test_sigint_to_a_real_launch_leaves_no_process(tmp_path):
    token = uuid.uuid4().hex
    env = {**os.environ, "FLYSEND_TEST_TOKEN": token, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "services.commands.cli", "launch", "--config", "configs/terrain32.yaml",
                             "--framework", "milp1", "--budget-cells", "9", "--out", str(tmp_path / "run")],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        # Wait until the run is well under way (a line of the clock), never a fixed sleep.
        seen = b""
        deadline = time.monotonic() + 120
        while b"clock: step 10 recorded" not in seen:
            assert time.monotonic() < deadline, seen[-2000:]
            ready, _, _ = select.select([proc.stdout], [], [], 5)
            if ready:
                chunk = os.read(proc.stdout.fileno(), 65536)
                assert chunk, seen[-2000:]  # the launch ended before step 10
                seen += chunk
        pids = live_with_token(token)
        assert len(pids) >= 9  # the launcher, the clock, the services and the vehicles
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=60) == 130
        wait_gone(pids, timeout=30)
        assert live_with_token(token) == []
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
