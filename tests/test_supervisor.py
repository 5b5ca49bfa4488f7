"""The supervisor with small fake children (python -c scripts): output, exit codes, readiness,
watchdog, and no orphans after SIGINT, SIGTERM or SIGKILL of the launcher.

Orphan oracle: every fake child (and grandchild) carries a per-test token in its
environment; after the launcher is gone we scan /proc for any live process with
that token. Synchronisation is on printed lines and on pidfds, never on sleeps.
"""
from __future__ import annotations

import io
import os
import queue
import select
import signal
import subprocess
import sys
import textwrap
import threading
import time
import uuid
from pathlib import Path

import pytest

from services.processes.launch_plan import ProcessSpec
from services.processes.supervisor import EXIT_WATCHDOG, Supervisor, describe_status

ROOT = Path(__file__).resolve().parents[1]

CHILD = textwrap.dedent("""\
    import os, signal, subprocess, sys
    name, *opts = sys.argv[1:]
    def opt(flag, default=None):
        return opts[opts.index(flag) + 1] if flag in opts else default
    if "--ignore-term" in opts:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
    if opt("--need-file") and not os.path.exists(opt("--need-file")):
        print(f"{name}: {opt('--need-file')} missing", file=sys.stderr)
        sys.exit(5)
    print(f"hello from {name}")
    print(f"complaint from {name}", file=sys.stderr)
    extra = ""
    if "--grandchild" in opts:
        g = subprocess.Popen([sys.executable, "-c", "import signal\\nwhile True: signal.pause()"])
        extra = f" gpid={g.pid}"
    if opt("--make-file"):
        open(opt("--make-file"), "w").close()
    if opt("--read-fifo"):  # blocks until a writer has opened and closed it
        open(opt("--read-fifo")).read()
    if opt("--write-fifo"):  # blocks until a reader has opened it
        open(opt("--write-fifo"), "w").close()
    if "--no-ready" not in opts:
        print(f"ready {name} pid={os.getpid()}{extra}", flush=True)
    if opt("--exit") is not None:
        sys.exit(int(opt("--exit")))
    while True:
        signal.pause()
    """)


@pytest.fixture
def child(tmp_path):
    path = tmp_path / "child.py"
    path.write_text(CHILD)
    token = uuid.uuid4().hex

    def make(name: str, *opts: str, ready: str | None = r"\bready\b") -> ProcessSpec:
        return ProcessSpec(name, [sys.executable, str(path), name, *opts],
                           {"PYTHONUNBUFFERED": "1", "FLYSEND_TEST_TOKEN": token}, ready)

    make.token = token
    return make


def supervise(specs, out, **kw):
    stdout, stderr = io.StringIO(), io.StringIO()
    with Supervisor(specs, out, stdout=stdout, stderr=stderr, handle_signals=False, **kw) as sup:
        rc = sup.wait()
    return rc, stdout.getvalue(), stderr.getvalue(), sup


def live_with_token(token: str) -> list[int]:
    """Pids of live (not zombie) processes whose environment holds ``token``."""
    needle = f"FLYSEND_TEST_TOKEN={token}".encode()
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            env = Path(f"/proc/{entry}/environ").read_bytes()
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        if needle in env.split(b"\0") and stat.rsplit(")", 1)[1].split()[0] != "Z":
            found.append(int(entry))
    return found


def wait_gone(pids, timeout: float = 15.0) -> None:
    """Block until every pid has terminated (pidfd readable), or fail."""
    deadline = time.monotonic() + timeout
    for pid in pids:
        try:
            fd = os.pidfd_open(pid)
        except ProcessLookupError:
            continue
        try:
            ready, _, _ = select.select([fd], [], [], max(0.0, deadline - time.monotonic()))
            assert ready, f"process {pid} still alive after {timeout} s"
        finally:
            os.close(fd)


# ---------------------------------------------------------------- in-process supervisor


def test_output_prefixed_and_logged(child, tmp_path):
    # seeker1 is ready (has printed) before the main starts and exits
    specs = [child("seeker1"), child("clock", "--exit", "0")]
    rc, out, err, sup = supervise(specs, tmp_path / "run")
    assert rc == 0, err
    lines = out.splitlines()
    for name in ("clock", "seeker1"):
        assert f"[{name}] hello from {name}" in lines
        assert f"[{name}] complaint from {name}" in lines
        log = (tmp_path / "run" / "logs" / f"{name}.log").read_text().splitlines()
        assert f"hello from {name}" in log and f"complaint from {name}" in log
        # the log holds the child's lines unchanged; stdout holds every one of them prefixed
        assert sorted(f"[{name}] {x}" for x in log) == sorted(x for x in lines if x.startswith(f"[{name}] "))
    assert err == ""
    assert sup.exit_codes["clock"] == 0
    assert sup.exit_codes["seeker1"] == -signal.SIGTERM  # stopped by us after the main exited: no failure


def test_main_exit_code_propagates(child, tmp_path):
    rc, _, err, _ = supervise([child("clock", "--exit", "3"), child("ugv1")], tmp_path)
    assert rc == 3
    assert err == "flysend launch: clock: exited with status 3\n"


def test_crashing_child_fails_run_with_one_line(child, tmp_path):
    specs = [child("clock"), child("ugv1"), child("seeker1", "--exit", "2", ready=None)]
    rc, out, err, sup = supervise(specs, tmp_path)
    assert rc == 1
    assert err == "flysend launch: seeker1: exited with status 2\n"
    assert sup.exit_codes["clock"] == -signal.SIGTERM  # the main was stopped: the run did not hang


def test_readiness_orders_start(child, tmp_path):
    marker = tmp_path / "uav-is-up"
    # seeker1 (the main here) exits 5 unless uav created the marker before its readiness line
    specs = [child("uav", "--make-file", str(marker)),
             child("seeker1", "--need-file", str(marker), "--exit", "0", ready=None)]
    rc, out, err, sup = supervise(specs, tmp_path / "run", main="seeker1")
    assert (rc, err) == (0, "")
    assert out.index("[uav] ready uav") < out.index("[seeker1] hello from seeker1")
    assert sup.exit_codes == {"uav": -signal.SIGTERM, "seeker1": 0}


def test_parallel_start_starts_everyone_then_waits_for_each_readiness(child, tmp_path):
    # clock is ready only once uav (started after it) has opened the FIFO: ordered start cannot do it
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    specs = [child("clock", "--read-fifo", str(fifo), "--exit", "0"), child("uav", "--write-fifo", str(fifo))]
    rc, out, err, sup = supervise(specs, tmp_path / "parallel", parallel=True)
    assert (rc, err) == (0, ""), err
    assert "[clock] ready clock" in out and "[uav] ready uav" in out
    rc, _, err, sup = supervise(specs, tmp_path / "ordered", ready_timeout_s=0.5)
    assert rc == 1 and err.startswith("flysend launch: clock: not ready after 0.5 s"), err
    assert "uav" not in sup.exit_codes  # never started
    # in parallel too, each process must become ready within ready_timeout_s of its start
    rc, _, err, sup = supervise([child("clock"), child("uav", "--no-ready")], tmp_path / "late",
                                parallel=True, ready_timeout_s=0.3)
    assert rc == 1 and err.startswith("flysend launch: uav: not ready after 0.3 s") and err.count("\n") == 1, err


def test_exit_before_ready_and_ready_timeout(child, tmp_path):
    rc, _, err, _ = supervise([child("clock", "--no-ready", "--exit", "0"), child("uav")], tmp_path / "a")
    assert rc == 1
    assert err == "flysend launch: clock: exited with status 0 before it was ready\n"
    rc, _, err, sup = supervise([child("clock", "--no-ready"), child("uav")], tmp_path / "b",
                                ready_timeout_s=0.3)
    assert rc == 1
    assert err.startswith("flysend launch: clock: not ready after 0.3 s")
    assert err.count("\n") == 1
    assert "uav" not in sup.exit_codes  # never started


def test_watchdog_aborts_hung_run(child, tmp_path):
    rc, _, err, sup = supervise([child("clock"), child("uav")], tmp_path, watchdog_s=0.5)
    assert rc == EXIT_WATCHDOG
    assert err == "flysend launch: watchdog: the run took longer than 0.5 s; stopping\n"
    assert set(sup.exit_codes.values()) == {-signal.SIGTERM}


def test_sigterm_ignored_then_killed(child, tmp_path):
    rc, _, err, sup = supervise([child("uav", "--ignore-term"), child("clock", "--exit", "0")], tmp_path,
                                grace_s=0.3)
    assert rc == 1
    assert err == "flysend launch: uav: did not stop within 0.3 s of SIGTERM; killed\n"
    assert sup.exit_codes["uav"] == -signal.SIGKILL


def test_cannot_start(child, tmp_path):
    missing = ProcessSpec("uav", [str(tmp_path / "no-such-flysend")], {})
    rc, _, err, sup = supervise([child("clock"), missing], tmp_path)
    assert rc == 1
    assert err.startswith("flysend launch: uav: could not start ") and err.count("\n") == 1
    assert sup.exit_codes == {"clock": -signal.SIGTERM}


def test_spec_validation(child, tmp_path):
    with pytest.raises(ValueError, match="unique"):
        Supervisor([child("a"), child("a")], tmp_path, main="a")
    with pytest.raises(ValueError, match="main process 'clock'"):
        Supervisor([child("a")], tmp_path)


def test_describe_status():
    assert describe_status(0) == "exited with status 0"
    assert describe_status(-signal.SIGSEGV) == "killed by SIGSEGV"
    assert describe_status(-200) == "killed by signal 200"


# ---------------------------------------------------------------- launcher subprocess

LAUNCHER = textwrap.dedent("""\
    import sys
    sys.path.insert(0, {root!r})
    from services.processes.launch_plan import ProcessSpec
    from services.processes.supervisor import Supervisor
    child, token = sys.argv[1], sys.argv[2]
    env = {{"PYTHONUNBUFFERED": "1", "FLYSEND_TEST_TOKEN": token}}
    def spec(name, *opts):
        return ProcessSpec(name, [sys.executable, child, name, *opts], env, r"\\bready\\b")
    specs = [spec("clock"), spec("uav", "--grandchild"), spec("ugv1", "--ignore-term"), spec("seeker1")]
    if sys.argv[5] == "stuck":  # uav never becomes ready: the launcher is still starting
        specs[1] = spec("uav", "--grandchild", "--no-ready")
    with Supervisor(specs, sys.argv[3], grace_s=float(sys.argv[4])) as sup:
        print("launcher: all started", flush=True)
        sys.exit(sup.wait())
    """)


class Launcher:
    def __init__(self, tmp_path: Path, child_path: Path, token: str, grace_s: float = 1.0,
                 mode: str = "normal") -> None:
        script = tmp_path / "launcher.py"
        script.write_text(LAUNCHER.format(root=str(ROOT)))
        self.proc = subprocess.Popen([sys.executable, str(script), str(child_path), token, str(tmp_path / "run"),
                                      str(grace_s), mode], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.lines: queue.Queue[str | None] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))
        self.lines.put(None)

    def wait_line(self, text: str, timeout: float = 20.0) -> list[str]:
        seen = []
        deadline = time.monotonic() + timeout
        while True:
            line = self.lines.get(timeout=max(0.01, deadline - time.monotonic()))
            assert line is not None, f"launcher ended before {text!r}: {seen} {self.proc.stderr.read()}"
            seen.append(line)
            if text in line:
                return seen

    def child_pids(self, lines: list[str]) -> list[int]:
        pids = []
        for line in lines:
            if "] ready " in line:
                for word in line.split():
                    if word.startswith(("pid=", "gpid=")):
                        pids.append(int(word.split("=", 1)[1]))
        return pids


@pytest.fixture
def launcher(child, tmp_path):
    started = []

    def start(**kw):
        lau = Launcher(tmp_path, tmp_path / "child.py", child.token, **kw)
        started.append(lau)
        return lau

    start.token = child.token
    yield start
    for lau in started:
        if lau.proc.poll() is None:
            lau.proc.kill()
            lau.proc.wait()


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_to_launcher_leaves_no_descendant(launcher, sig, code):
    lau = launcher(grace_s=1.0)
    lines = lau.wait_line("launcher: all started")
    pids = lau.child_pids(lines)
    assert len(pids) == 5  # four children and uav's grandchild
    assert sorted(live_with_token(launcher.token)) == sorted(pids)
    lau.proc.send_signal(sig)
    assert lau.proc.wait(timeout=20) == code
    err = lau.proc.stderr.read()
    assert f"launcher got {signal.Signals(sig).name}: stopping" in err
    # ugv1 ignores SIGTERM: it needs the SIGKILL after the grace period, and says so
    assert "ugv1: did not stop within 1 s of SIGTERM; killed" in err
    wait_gone(pids)
    assert live_with_token(launcher.token) == []


def test_sigkill_of_launcher_takes_children_along(launcher):
    lau = launcher()
    lines = lau.wait_line("launcher: all started")
    pids = lau.child_pids(lines)
    gpid = [int(w.split("=")[1]) for line in lines for w in line.split() if w.startswith("gpid=")]
    children = [p for p in pids if p not in gpid]
    assert len(children) == 4
    lau.proc.kill()
    lau.proc.wait(timeout=20)
    wait_gone(children)  # PR_SET_PDEATHSIG(SIGKILL): the kernel kills every direct child
    # A grandchild is out of reach of a SIGKILLed launcher (documented): clean it up ourselves.
    for p in gpid:
        os.kill(p, signal.SIGKILL)
    wait_gone(gpid)
    assert live_with_token(launcher.token) == []


def test_sigint_while_starting_leaves_no_descendant(launcher):
    lau = launcher(mode="stuck")
    lau.wait_line("[uav] hello from uav")  # clock is up; the launcher waits for uav's readiness
    lau.proc.send_signal(signal.SIGINT)
    assert lau.proc.wait(timeout=20) == 130
    assert "launcher got SIGINT: stopping" in lau.proc.stderr.read()
    wait_gone(live_with_token(launcher.token))
    assert live_with_token(launcher.token) == []
