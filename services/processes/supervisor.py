"""The process supervisor behind ``flysend launch``: one object whose life is the run.

::

    with Supervisor(specs, out_dir, main="clock") as sup:   # starts every process
        rc = sup.wait()                                    # main exits -> stop the rest

Start: the specs in order, each in its own process group; a spec with a
``ready`` regex must print a matching stdout line before the next one starts.
With ``parallel=True`` (``flysend launch``) every process is started at once and
the supervisor then waits until each one with a ``ready`` regex has printed it
(``ready_timeout_s`` from the start, for each): the processes find each other
themselves (Zenoh connections retry, a service re-sends its hello to its vehicle,
the clock ticks once every agent said READY on the bus).
With a ``fork_server`` (``flysend launch``: services/processes/zygote.py) every
``python -m MODULE`` command line is forked from it, imports already done, instead
of exec'd: the same process group, environment, pipes and death signal; its CPU
time comes back in :attr:`Supervisor.cpu_s`.
Output: every stdout/stderr line of a child goes to our stdout as
``[name] line`` and, unchanged, to ``out_dir/logs/<name>.log``.
End: when the main process exits, the others get SIGTERM to their process
group, then SIGKILL after ``grace_s``. A child that exits non-zero on its own
(before we stop it) fails the run at once — unless it is not the main process
and has restarts left (``max_restarts`` per process): then it is started again
with the same argv plus ``restart_env`` (``flysend launch``: "resume from your
checkpoint"), its output appended to the same log, one line on stderr saying
so, and an entry in :attr:`Supervisor.restarts`. Each failure is one line on stderr.
SIGINT/SIGTERM of the launcher stops every child and gives 130/143; the
wall-clock watchdog gives 124.

No orphans: children get ``PR_SET_PDEATHSIG(SIGKILL)``, so even a SIGKILLed
launcher takes them along (the kernel ties this to the *thread* that forked
them: create and wait on a Supervisor from one thread that outlives the run,
normally the main thread). Grandchildren are reached through the process
group when we stop a child; a SIGKILLed launcher cannot reach them, so a
child that forks must set its own death signal.
"""
from __future__ import annotations

import functools
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO

from services.processes.launch_plan import ProcessSpec, child_env
from services.processes.zygote import ForkServerError, die_with_parent

EXIT_WATCHDOG = 124
EXIT_SIGNAL = {signal.SIGINT: 130, signal.SIGTERM: 143}
DEFAULT_READY_TIMEOUT_S = 60.0



def describe_status(rc: int) -> str:
    """``exited with status 3`` / ``killed by SIGSEGV``."""
    if rc < 0:
        try:
            return f"killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"killed by signal {-rc}"
    return f"exited with status {rc}"


class _Child:
    def __init__(self, spec: ProcessSpec, proc: subprocess.Popen, log: IO[bytes]) -> None:
        self.spec = spec
        self.proc = proc
        self.log = log
        self.ready = threading.Event()
        self.readers: list[threading.Thread] = []
        self.stopping = False  # we sent it a signal: its exit status is ours, not its failure
        self.killed = False  # it needed SIGKILL
        self.reported = False  # its failure is already in Supervisor.failures

    @property
    def name(self) -> str:
        return self.spec.name


class Supervisor:
    """Start, stream, watch and stop the processes of one run (see the module docstring)."""

    def __init__(self, specs: Sequence[ProcessSpec], out_dir: str | os.PathLike, *, main: str = "clock",
                 grace_s: float = 5, watchdog_s: float | None = None,
                 ready_timeout_s: float = DEFAULT_READY_TIMEOUT_S, stdout: IO[str] | None = None,
                 stderr: IO[str] | None = None, environ: Mapping[str, str] | None = None,
                 handle_signals: bool = True, max_restarts: int = 0,
                 restart_env: Mapping[str, str] | None = None, parallel: bool = False,
                 fork_server=None) -> None:
        names = [s.name for s in specs]
        if len(set(names)) != len(names):
            raise ValueError(f"process names must be unique: {names}")
        if main not in names:
            raise ValueError(f"main process {main!r} is not among {names}")
        self.specs = list(specs)
        self.out_dir = Path(out_dir)
        self.main = main
        self.grace_s = float(grace_s)
        self.watchdog_s = watchdog_s
        self.ready_timeout_s = ready_timeout_s
        self.parallel = bool(parallel)
        self.fork_server = fork_server
        """A :class:`services.processes.zygote.ForkServer`: the ``flysend`` processes it accepts are
        forked from it (imports shared) instead of exec'ing their argv; None: exec every one."""
        self._out = stdout if stdout is not None else sys.stdout
        self._err = stderr if stderr is not None else sys.stderr
        self._environ = os.environ if environ is None else environ
        self._handle_signals = handle_signals
        self._children: dict[str, _Child] = {}
        self._events: queue.Queue[str] = queue.Queue()  # names of children that exited
        self._lock = threading.Lock()
        self._signal: int | None = None
        self._old_handlers: dict[int, object] = {}
        self._deadline: float | None = None
        self._abort: tuple[int, str] | None = None  # (exit code, reason) ending the run early
        self.max_restarts = int(max_restarts)
        self.restart_env = dict(restart_env or {})
        self.restarts: list[dict] = []
        """One ``{"process", "status", "attempt"}`` per restart performed, in order."""
        self._retired: list[_Child] = []  # dead children that were restarted (their logs close at the end)
        self.failures: list[str] = []
        self.returncode: int | None = None
        self.exit_codes: dict[str, int] = {}
        self.cpu_s: dict[str, float] = {}
        """CPU seconds (user + system) per process that reported them (the forked ones), restarts summed."""

    # ------------------------------------------------------------ life cycle

    def __enter__(self) -> Supervisor:
        self._install_signals()
        if self.watchdog_s is not None:
            self._deadline = time.monotonic() + float(self.watchdog_s)
        (self.out_dir / "logs").mkdir(parents=True, exist_ok=True)
        try:
            self._start_all()
        except BaseException:
            self._stop_all()
            self._restore_signals()
            raise
        return self

    def __exit__(self, *exc) -> None:
        if self.returncode is None:
            self._stop_all()
            self._finish()
        self._restore_signals()

    def wait(self) -> int:
        """Wait until the main process exits (or the run aborts), stop the rest, return the exit code."""
        if self.returncode is not None:
            return self.returncode
        while self._abort is None:
            main = self._children[self.main]
            if main.proc.poll() is not None:
                break
            name = self._next_event(0.1)
            if name is not None and name != self.main:
                self._child_exited(self._children[name])
        self._stop_all()
        return self._finish()

    # ------------------------------------------------------------ starting

    def _start_all(self) -> None:
        started: list[tuple[_Child, float]] = []
        for spec in self.specs:
            if self._abort is not None:
                return
            try:
                child = self._spawn(spec)
            except OSError as exc:
                self._fail(f"{spec.name}: could not start {spec.argv[0]}: {exc.strerror or exc}", 1)
                return
            limit = time.monotonic() + self.ready_timeout_s
            if spec.ready is None:
                continue
            if self.parallel:
                started.append((child, limit))
            else:
                self._await_ready(child, limit)
        for child, limit in started:
            if self._abort is not None:
                return
            self._await_ready(child, limit)

    def _spawn(self, spec: ProcessSpec, *, restart: bool = False) -> _Child:
        path = self.out_dir / "logs" / f"{spec.name}.log"
        if not restart:
            path.write_bytes(b"")
        # Append mode: a restarted child's lines follow its predecessor's, never over them.
        log = open(path, "ab")
        env = child_env(spec, self._environ)
        if restart:
            env.update(self.restart_env)
        try:
            proc = self._fork(spec, env)
            if proc is None:
                proc = subprocess.Popen(
                    spec.argv, env=env, stdin=subprocess.DEVNULL,
                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, process_group=0,
                    preexec_fn=functools.partial(die_with_parent, os.getpid()),  # between fork and exec
                )
        except BaseException:
            log.close()
            raise
        child = _Child(spec, proc, log)
        self._children[spec.name] = child
        pattern = re.compile(spec.ready) if spec.ready else None
        for stream, pat in ((proc.stdout, pattern), (proc.stderr, None)):
            t = threading.Thread(target=self._pump, args=(child, stream, pat), daemon=True,
                                 name=f"pump-{spec.name}")
            t.start()
            child.readers.append(t)
        threading.Thread(target=self._reap, args=(child,), daemon=True, name=f"wait-{spec.name}").start()
        return child

    def _fork(self, spec: ProcessSpec, env: Mapping[str, str]):
        """``spec`` forked by the fork server, or None (no server, not a flysend command line, or the
        server failed: then it and every later process are exec'd, after one line on stderr)."""
        fs = self.fork_server
        if fs is None or not fs.accepts(spec.argv):
            return None
        try:
            return fs.spawn(spec.argv, env, spec.name)
        except ForkServerError as exc:
            self.fork_server = None
            self._note(f"the fork server failed ({exc}); starting the processes as new interpreters")
            return None

    def _note(self, text: str) -> None:
        """One ``flysend launch: ...`` line on our stderr, between the children's lines; a closed
        stderr loses the line, never the run."""
        with self._lock:
            try:
                self._err.write(f"flysend launch: {text}\n")
                self._err.flush()
            except (OSError, ValueError):
                pass

    def _await_ready(self, child: _Child, limit: float) -> None:
        while not child.ready.is_set():
            if self._check_abort():
                return
            if child.proc.poll() is not None:
                child.ready.wait(0.5)  # its last lines may still be in the pipe
                if not child.ready.is_set():
                    child.reported = True
                    self._fail(f"{child.name}: {describe_status(child.proc.returncode)} before it was ready", 1)
                    return
            if time.monotonic() > limit:
                self._fail(f"{child.name}: not ready after {self.ready_timeout_s:g} s "
                           f"(no stdout line matching {child.spec.ready!r})", 1)
                return
            child.ready.wait(0.05)

    # ------------------------------------------------------------ I/O threads

    def _pump(self, child: _Child, stream: IO[bytes], ready: re.Pattern | None) -> None:
        prefix = f"[{child.name}] "
        for raw in iter(stream.readline, b""):
            text = raw.decode("utf-8", "replace").rstrip("\r\n")
            with self._lock:
                try:
                    child.log.write(raw)
                    child.log.flush()
                except ValueError:  # closed after the run: keep draining the pipe
                    pass
                try:
                    self._out.write(prefix + text + "\n")
                    self._out.flush()
                except (OSError, ValueError):
                    pass
            if ready is not None and not child.ready.is_set() and ready.search(text):
                child.ready.set()
        stream.close()

    def _reap(self, child: _Child) -> None:
        child.proc.wait()
        self._events.put(child.name)

    # ------------------------------------------------------------ watching

    def _next_event(self, timeout: float) -> str | None:
        if self._check_abort():
            return None
        try:
            return self._events.get(timeout=timeout)
        except queue.Empty:
            return None

    def _check_abort(self) -> bool:
        while True:  # exits queued while we were busy elsewhere (starting, waiting for readiness)
            try:
                name = self._events.get_nowait()
            except queue.Empty:
                break
            if name != self.main:
                self._child_exited(self._children[name])
        if self._abort is None and self._signal is not None:
            name = signal.Signals(self._signal).name
            self._abort = (EXIT_SIGNAL.get(self._signal, 128 + self._signal), f"launcher got {name}: stopping")
        if self._abort is None and self._deadline is not None and time.monotonic() > self._deadline:
            self._abort = (EXIT_WATCHDOG, f"watchdog: the run took longer than {self.watchdog_s:g} s; stopping")
        return self._abort is not None

    def _child_exited(self, child: _Child) -> None:
        rc = child.proc.returncode
        if rc != 0 and not child.stopping and self._abort is None:
            if child.name != self.main and self._children.get(child.name) is child \
                    and self._restarts_of(child.name) < self.max_restarts:
                self._restart(child)
                return
            self._abort = (1, f"{child.name}: {describe_status(rc)}")

    def _restarts_of(self, name: str) -> int:
        return sum(1 for r in self.restarts if r["process"] == name)

    def _restart(self, child: _Child) -> None:
        """Start a dead child again with ``restart_env`` (the same argv, the same log file)."""
        status = describe_status(child.proc.returncode)
        attempt = self._restarts_of(child.name) + 1
        self._signal_group(child, signal.SIGKILL)  # whatever is left of its process group
        for t in child.readers:  # its last lines first
            t.join(timeout=2.0)
        with self._lock:
            child.log.close()
        self._note(f"{child.name} {status}; restarting it ({attempt} of {self.max_restarts})")
        self.restarts.append({"process": child.name, "status": status, "attempt": attempt})
        self._retired.append(child)
        try:
            self._spawn(child.spec, restart=True)
        except OSError as exc:
            self._fail(f"{child.name}: could not restart {child.spec.argv[0]}: {exc.strerror or exc}", 1)

    def _fail(self, reason: str, code: int) -> None:
        self.failures.append(reason)
        if self._abort is None:
            self._abort = (code, reason)

    # ------------------------------------------------------------ stopping

    def _signal_group(self, child: _Child, sig: int) -> None:
        try:
            os.killpg(child.proc.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    def _stop_all(self) -> None:
        # Ignore further signals while stopping: a second Ctrl-C must not leave children behind.
        children = list(self._children.values())
        for child in reversed(children):
            if child.proc.poll() is None:
                child.stopping = True
                self._signal_group(child, signal.SIGTERM)
        limit = time.monotonic() + self.grace_s
        for child in children:
            try:
                child.proc.wait(timeout=max(0.0, limit - time.monotonic()))
            except subprocess.TimeoutExpired:
                child.killed = True
                self._signal_group(child, signal.SIGKILL)
                child.proc.wait()
        for child in children:
            self._signal_group(child, signal.SIGKILL)  # sweep what is left of each group
        for child in children + self._retired:  # (a retired child's group was swept when it was restarted)
            for t in child.readers:
                t.join(timeout=2.0)
            with self._lock:
                child.log.close()

    def _finish(self) -> int:
        for child in self._retired + list(self._children.values()):
            cpu = getattr(child.proc, "cpu_s", None)
            if cpu is not None:
                self.cpu_s[child.name] = round(self.cpu_s.get(child.name, 0.0) + cpu, 3)
        for child in self._children.values():
            rc = child.proc.returncode
            self.exit_codes[child.name] = rc
            if child.killed:
                self.failures.append(f"{child.name}: did not stop within {self.grace_s:g} s of SIGTERM; killed")
            elif rc != 0 and not child.stopping and not child.reported:
                self.failures.append(f"{child.name}: {describe_status(rc)}")
        main = self._children.get(self.main)
        if self._abort is not None and self._abort[0] in (EXIT_WATCHDOG, *EXIT_SIGNAL.values()):
            code = self._abort[0]
            self.failures.insert(0, self._abort[1])
        elif self.failures:
            own = main is not None and not main.stopping and main.proc.returncode not in (None, 0)
            code = main.proc.returncode if own and main.proc.returncode > 0 else 1
        else:
            code = 0
        for line in dict.fromkeys(self.failures):  # each reason once, in order
            self._err.write(f"flysend launch: {line}\n")
        try:
            self._err.flush()
        except (OSError, ValueError):
            pass
        self.returncode = code
        return code

    # ------------------------------------------------------------ signals

    def _on_signal(self, signum, frame) -> None:
        if self._signal is None:
            self._signal = signum

    def _install_signals(self) -> None:
        if not self._handle_signals or threading.current_thread() is not threading.main_thread():
            return
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._old_handlers[sig] = signal.signal(sig, self._on_signal)

    def _restore_signals(self) -> None:
        for sig, old in self._old_handlers.items():
            signal.signal(sig, old)
        self._old_handlers.clear()


def run(specs: Sequence[ProcessSpec], out_dir: str | os.PathLike, **kw) -> int:
    """Supervise ``specs`` to the end; the exit code."""
    with Supervisor(specs, out_dir, **kw) as sup:
        return sup.wait()
