"""The fork server behind `flysend launch` (services/processes/zygote.py): a forked process runs a
`flysend` command line as a fresh interpreter would, shows its own command line, and never outlives
the launcher; the zygote refuses to fork with threads or a Zenoh session; the launcher falls back to
exec'ing new interpreters when the zygote is gone. (The real runs through it: test_launch_equality,
test_restarts, test_launch_sigint.)

Synchronisation is on printed lines, exit reports and pidfds, never on sleeps.
"""
from __future__ import annotations

import io
import os
import select
import signal
import subprocess
import sys
import textwrap
import time
import uuid
from pathlib import Path

import pytest

from services.processes.launch_plan import ProcessSpec
from services.processes.supervisor import Supervisor
from services.commands.cli import FORK_SERVER_PRELOAD
from services.processes.zygote import ForkServer, ForkServerError, check_fork_safe, os_threads
from test_supervisor import live_with_token, wait_gone

ROOT = Path(__file__).resolve().parents[1]
FLYSEND = [sys.executable, "-m", "services.commands.cli"]
SITL = ["sitl", "ugv", "--seeker", "1", "--config", "configs/terrain32.yaml", "--gcs", "udpin:127.0.0.1:0"]


def _env(**extra: str) -> dict[str, str]:
    return {**os.environ, "PYTHONUNBUFFERED": "1", **extra}


def _line(stream, timeout: float = 60.0) -> bytes:
    ready, _, _ = select.select([stream], [], [], timeout)
    assert ready, "no line within the deadline"
    return stream.readline()


@pytest.fixture
def zygote():
    fs = ForkServer(FORK_SERVER_PRELOAD)
    yield fs
    fs.close()


def test_a_forked_command_behaves_as_a_new_interpreter(zygote, tmp_path):
    # A usage error: one line on stderr and exit 2, as `python -m services.commands.cli` gives.
    p = zygote.spawn([*FLYSEND, "sitl", "ugv", "--config", "configs/terrain32.yaml", "--gcs",
                      "udpin:127.0.0.1:0"], _env())
    assert p.wait(60) == 2
    assert p.stdout.read() == b""
    assert p.stderr.read().decode().splitlines() == ["flysend: error: --seeker: required for a ugv (1..3)"]
    assert p.cpu_s is not None and p.cpu_s >= 0
    # --help: stdout, exit 0 (argparse's SystemExit)
    p = zygote.spawn([*FLYSEND, "log", "--help"], _env())
    assert p.wait(60) == 0
    assert b"usage: flysend log" in p.stdout.read()


def test_a_forked_process_shows_its_command_line_and_dies_by_its_signals(zygote):
    argv = [*FLYSEND, *SITL]
    p = zygote.spawn(argv, _env(), "ugv1")
    assert b"ready on udpin:127.0.0.1:" in _line(p.stdout)
    cmdline = Path(f"/proc/{p.pid}/cmdline").read_bytes().rstrip(b"\0").split(b"\0")
    assert [a.decode() for a in cmdline] == argv
    assert Path(f"/proc/{p.pid}/comm").read_text().strip() == "ugv1"
    assert os.getpgid(p.pid) == p.pid  # its own process group, as the supervisor's exec'd children
    fds = sorted(int(fd) for fd in os.listdir(f"/proc/{p.pid}/fd"))
    assert fds[:3] == [0, 1, 2]
    assert os.readlink(f"/proc/{p.pid}/fd/0") == "/dev/null"
    # what else is open is its own (sockets, epoll), never the zygote's socket or another child's pipes
    assert all(os.readlink(f"/proc/{p.pid}/fd/{fd}").startswith(("socket:", "anon_inode:")) for fd in fds[3:])
    with pytest.raises(subprocess.TimeoutExpired):
        p.wait(0)
    os.killpg(p.pid, signal.SIGTERM)  # the SITL stops on SIGTERM and exits 0
    assert p.wait(60) == 0
    assert b"stopped" in p.stdout.read()
    q = zygote.spawn(argv, _env(), "ugv1")
    assert b"ready" in _line(q.stdout)
    os.kill(q.pid, signal.SIGKILL)
    assert q.wait(60) == -signal.SIGKILL


def test_the_zygote_runs_only_flysend_command_lines(zygote):
    assert zygote.accepts([*FLYSEND, "run"])
    assert not zygote.accepts(["/bin/true"])
    assert not zygote.accepts([sys.executable, "-c", "pass"])
    assert not zygote.accepts([sys.executable, "-m"])
    with pytest.raises(ValueError):
        zygote.spawn(["/bin/true"], _env())


FORK_SAFETY = textwrap.dedent("""\
    import sys, threading
    sys.path.insert(0, {root!r})
    import protocol.zenoh_bus as zb
    from services.processes.zygote import check_fork_safe, os_threads
    baseline = os_threads()
    check_fork_safe(baseline)  # a fresh interpreter: one thread, no session
    def refused():
        try:
            check_fork_safe(baseline)
        except RuntimeError as exc:
            return str(exc)
        return None
    stop = threading.Event()
    t = threading.Thread(target=stop.wait)
    t.start()
    print("thread:", refused())
    stop.set()
    t.join()
    zb._OPEN.add(object())
    print("session:", refused())
    """)


def test_fork_safety_check_refuses_threads_and_zenoh_sessions(tmp_path):
    # In a fresh interpreter, as the zygote is (this test process has threads of its own).
    script = tmp_path / "check.py"
    script.write_text(FORK_SAFETY.format(root=str(ROOT)))
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120, check=True).stdout
    lines = out.splitlines()
    assert lines[0].startswith("thread: zygote: 2 Python") and "refusing to fork" in lines[0], out
    assert lines[1] == "session: zygote: a Zenoh session is open; refusing to fork", out


def test_closing_the_fork_server_kills_what_is_left(tmp_path):
    token = uuid.uuid4().hex
    fs = ForkServer(FORK_SERVER_PRELOAD, environ=_env(FLYSEND_TEST_TOKEN=token))
    p = fs.spawn([*FLYSEND, *SITL], _env(FLYSEND_TEST_TOKEN=token))
    assert b"ready" in _line(p.stdout)
    pids = live_with_token(token)
    assert p.pid in pids and len(pids) == 2  # the zygote and its child
    fs.close()
    wait_gone(pids, timeout=30)
    assert live_with_token(token) == []
    with pytest.raises(ForkServerError):
        fs.spawn([*FLYSEND, *SITL], _env())


KILLED_LAUNCHER = textwrap.dedent("""\
    import os, sys
    sys.path.insert(0, {root!r})
    from services.processes.zygote import ForkServer
    fs = ForkServer()
    p = fs.spawn([sys.executable, "-m", "services.commands.cli", *sys.argv[1:]], dict(os.environ))
    print(p.stdout.readline().decode().strip(), "pid=%d" % p.pid, flush=True)
    import signal
    signal.pause()
    """)


def test_a_sigkilled_launcher_takes_the_zygote_and_its_children_along(tmp_path):
    token = uuid.uuid4().hex
    script = tmp_path / "launcher.py"
    script.write_text(KILLED_LAUNCHER.format(root=str(ROOT)))
    lau = subprocess.Popen([sys.executable, str(script), *SITL], cwd=ROOT, stdout=subprocess.PIPE,
                           env=_env(FLYSEND_TEST_TOKEN=token))
    try:
        line = _line(lau.stdout).decode()
        assert "ready" in line, line
        pids = live_with_token(token)
        assert len(pids) == 3  # launcher, zygote, SITL
        lau.kill()
        lau.wait()
        wait_gone(pids, timeout=30)
        assert live_with_token(token) == []
    finally:
        if lau.poll() is None:
            lau.kill()
            lau.wait()


def test_the_supervisor_execs_when_the_zygote_is_gone(tmp_path):
    fs = ForkServer()
    fs.close()  # gone before the run starts
    spec = ProcessSpec("ugv1", [*FLYSEND, *SITL], {"PYTHONUNBUFFERED": "1"}, r"\bready\b")
    main = ProcessSpec("clock", [sys.executable, "-c", "print('clock ready', flush=True)"], {})
    out, err = io.StringIO(), io.StringIO()
    with Supervisor([spec, main], tmp_path, main="clock", parallel=True, stdout=out, stderr=err,
                    handle_signals=False, fork_server=fs) as sup:
        rc = sup.wait()
    assert rc == 0, err.getvalue()
    assert "the fork server failed" in err.getvalue() and len(err.getvalue().splitlines()) == 1
    assert "[ugv1] ugv sysid 2 ready" in out.getvalue()
    assert sup.cpu_s == {}  # exec'd processes report no CPU


def test_a_launch_reports_each_process_cpu(tmp_path, capsys):
    """`flysend launch` through the zygote: result.json's process_cpu_s names every process."""
    from services.commands.cli import build_parser
    from services.commands.cmd_launch import cmd_launch
    import json

    import yaml

    cfg = yaml.safe_load((ROOT / "configs" / "terrain32.yaml").read_text())
    cfg["map"] = str(ROOT / "configs" / "maps" / "terrain32.yaml")
    cfg["team"]["seekers"] = cfg["team"]["seekers"][:1]
    path = tmp_path / "one.yaml"
    path.write_text(yaml.safe_dump(cfg))
    out = tmp_path / "launch"
    t0 = time.monotonic()
    args = build_parser().parse_args(["launch", "--config", str(path), "--framework", "milp1", "--budget-cells",
                                      "9", "--out", str(out), "--watchdog-s", "120"])
    assert cmd_launch(args) == 0, capsys.readouterr().out[-3000:]
    data = json.loads((out / "result.json").read_text())
    assert set(data["process_cpu_s"]) == {"clock", "uav", "ugv1", "supporter", "seeker1"}
    assert all(0 < v < 2 * (time.monotonic() - t0) + 1 for v in data["process_cpu_s"].values())
    assert isinstance(data["wall_s"], float) and data["wall_s"] > 0


def test_a_launch_that_fails_early_leaves_no_fork_server(tmp_path, monkeypatch, capsys):
    """`flysend launch` starts its fork server before parsing its arguments; a usage error or a user
    error closes it again."""
    from services.commands import cli
    from services.processes import zygote

    token = uuid.uuid4().hex
    monkeypatch.setenv("FLYSEND_TEST_TOKEN", token)
    with pytest.raises(SystemExit) as exc:
        cli.main(["launch", "--no-such-flag", "--out", str(tmp_path / "a")])
    assert exc.value.code == 2
    assert cli.main(["launch", "--framework", "milp1", "--run-id", "a/b", "--out", str(tmp_path / "b")]) == 2
    assert "--run-id" in capsys.readouterr().err
    assert zygote._early is None
    wait_gone(live_with_token(token), timeout=30)
    assert live_with_token(token) == []
