"""A fork server for ``flysend launch``: import the shared modules once, fork every process of the run.

Every process of a run (the clock, the services, the vehicles) imports the same ~300 modules:
numpy, Zenoh, pymavlink, the 1.8 MB generated dialect, the algorithms. On a 2-core machine
nine interpreters importing them at once were most of a launch's start-up. Here one fresh
interpreter (the *zygote*, ``python -m services.processes.zygote FD``) imports them (the
modules its launcher names), then waits on a socket; for each process the launcher asks for, it
forks a copy of itself that runs ``python -m MODULE ARGS`` as a new interpreter would (the
module run as ``__main__`` by :mod:`runpy`), in its own
process group, with its own environment, stdin on /dev/null and stdout/stderr on the pipes the
launcher passed along (``SCM_RIGHTS``), every other descriptor closed. The processes stay
separate processes with their own Zenoh sessions and MAVLink endpoints; only the imports are
shared (copy-on-write).

Why a separate process rather than forking the launcher: the zygote never starts a thread
and never opens a Zenoh session, so nothing is forked mid-way (a lock held by another
thread, Zenoh's runtime: eclipse-zenoh/zenoh-python forks are not supported once a session
exists). :func:`check_fork_safe` asserts it before every fork. The launcher may have any
threads (the supervisor's readers, pytest's).

Protocol (one ``SOCK_SEQPACKET`` socketpair, a JSON document per packet):

* launcher -> zygote: ``{"module": M, "argv": [...], "env": {...}, "name": N}`` with two
  descriptors (stdout, stderr write ends); the zygote answers ``{"pid": N}`` (or ``{"error": ...}``).
* zygote -> launcher, whenever a child ends: ``{"exit": pid, "status": waitstatus, "cpu_s": x}``.
* The launcher closing its end: the zygote SIGKILLs the process group of every child still
  running, reaps them and exits. A killed launcher takes the zygote along (PR_SET_PDEATHSIG)
  and the zygote its children (the same), so nothing outlives the run.
"""
from __future__ import annotations

import ctypes
import functools
import io
import json
import os
import select
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Mapping, Sequence

CLI = ("-m",)
"""What a command line the zygote can run starts with after the interpreter: ``python -m MODULE ...``."""

_MAX_PACKET = 1 << 20
_PR_SET_PDEATHSIG = 1
try:  # resolved before any fork: the child only calls it
    _prctl = ctypes.CDLL(None, use_errno=True).prctl if sys.platform.startswith("linux") else None
except (OSError, AttributeError):  # pragma: no cover - non-glibc platforms
    _prctl = None


TITLE_ROOM = 4096
"""Bytes of the zygote's command line (padded) that a child overwrites with its own argv, so that
``ps`` and ``/proc/PID/cmdline`` show e.g. ``python -m services.commands.cli service seeker ...``."""
_PR_SET_NAME = 15


def _set_title(argv: Sequence[str], name: str | None) -> None:
    """Best effort: show ``argv`` as this process's command line (the memory /proc/PID/cmdline
    reads, which the zygote padded) and ``name`` as its thread name (``top``, ``ps -o comm``)."""
    if _prctl is not None and name:
        _prctl(_PR_SET_NAME, ctypes.c_char_p(name.encode()[:15]), 0, 0, 0)
    try:
        with open("/proc/self/stat", "rb") as f:
            fields = f.read().rsplit(b")", 1)[1].split()
        # fields[0] is field 3 of proc(5): arg_start and arg_end are fields 48 and 49.
        start, end = int(fields[45]), int(fields[46])
        text = b"\0".join(a.encode() for a in argv)[: end - start - 1]
        with open("/proc/self/mem", "r+b", buffering=0) as mem:
            mem.seek(start)
            mem.write(text + b"\0" * (end - start - len(text)))
    except (OSError, ValueError, IndexError):
        pass


class ForkServerError(OSError):
    """The zygote could not start a process (or is gone)."""


def die_with_parent(parent_pid: int) -> None:
    """In a new child (after fork, before anything else): SIGKILL when ``parent_pid`` dies
    (PR_SET_PDEATHSIG), or exit now if it already has. Used by the zygote's children and, in its
    ``preexec_fn``, by every process the supervisor execs."""
    if _prctl is not None:
        _prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    if os.getppid() != parent_pid:  # the parent died before prctl: nothing would kill us
        os._exit(1)


def os_threads() -> int:
    """Threads of this process, as the kernel counts them (Python's and native ones)."""
    try:
        return len(os.listdir("/proc/self/task"))
    except OSError:  # pragma: no cover - no procfs
        return threading.active_count()


def check_fork_safe(baseline: int) -> None:
    """Refuse to fork when this process has more threads than right after its imports, or has
    opened a Zenoh session (zenoh's runtime cannot be forked)."""
    zb = sys.modules.get("protocol.zenoh_bus")
    if zb is not None and getattr(zb, "_OPEN", None):
        raise RuntimeError("zygote: a Zenoh session is open; refusing to fork")
    if threading.active_count() != 1 or os_threads() > baseline:
        raise RuntimeError(f"zygote: {threading.active_count()} Python / {os_threads()} OS threads "
                           f"(after the imports: {baseline}); refusing to fork")


# ------------------------------------------------------------------ the zygote process

def _exit_code(exc: SystemExit) -> int:
    code = exc.code
    if code is None:
        return 0
    if isinstance(code, int):
        return code & 0xFF
    print(code, file=sys.stderr)
    return 1


def _run_child(module: str, argv: list[str], env: Mapping[str, str], out_fd: int, err_fd: int,
               zygote_pid: int, name: str | None = None) -> None:
    """In the forked child: become ``python -m MODULE ARGV``; never returns."""
    rc = 1
    try:
        _set_title([sys.executable, "-m", module, *argv], name)
        try:
            os.setpgid(0, 0)
        except OSError:
            pass
        die_with_parent(zygote_pid)
        signal.set_wakeup_fd(-1)
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.default_int_handler)  # as any Python process starts
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        os.dup2(out_fd, 1)
        os.dup2(err_fd, 2)
        os.closerange(3, os.sysconf("SC_OPEN_MAX") if hasattr(os, "sysconf") else 65536)
        os.environ.clear()
        os.environ.update(env)
        enc = getattr(sys.stdout, "encoding", None) or "utf-8"
        errs = getattr(sys.stdout, "errors", None) or "strict"
        sys.stdin = sys.__stdin__ = io.TextIOWrapper(io.FileIO(0, "r", closefd=False), encoding=enc)
        # As PYTHONUNBUFFERED=1 (the launch plan's): every line reaches the pipe as it is written.
        sys.stdout = sys.__stdout__ = io.TextIOWrapper(io.FileIO(1, "w", closefd=False), encoding=enc,
                                                       errors=errs, line_buffering=True, write_through=True)
        sys.stderr = sys.__stderr__ = io.TextIOWrapper(io.FileIO(2, "w", closefd=False), encoding=enc,
                                                       errors="backslashreplace", line_buffering=True,
                                                       write_through=True)
        import runpy
        import warnings

        sys.argv = [module, *argv]  # runpy puts the module's path in argv[0], as `python -m` does
        try:
            with warnings.catch_warnings():
                # The module is preloaded (that is the point); `python -m` would import it afresh as
                # __main__ beside the copy its siblings import, and so does runpy.
                warnings.filterwarnings("ignore", message=".*found in sys.modules", category=RuntimeWarning)
                runpy.run_module(module, run_name="__main__", alter_sys=True)
            rc = 0
        except SystemExit as exc:
            rc = _exit_code(exc)
        except BaseException:  # noqa: BLE001 - as the interpreter would: a traceback, exit 1
            import traceback

            traceback.print_exc()
            rc = 1
        # The end of an interpreter: threading's exit hooks (open Zenoh sessions are closed
        # there), non-daemon threads joined, then atexit.
        try:
            threading._shutdown()  # type: ignore[attr-defined]
        except BaseException:  # noqa: BLE001
            pass
        import atexit

        atexit._run_exitfuncs()
    except BaseException:  # noqa: BLE001 - never return into the zygote's loop
        try:
            import traceback

            traceback.print_exc()
        except BaseException:  # noqa: BLE001
            pass
    finally:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except BaseException:  # noqa: BLE001
                pass
        os._exit(rc)


def serve(sock: socket.socket, preload: Sequence[str] = ()) -> int:
    """The zygote's loop: fork a child per request, report every exit, until the launcher hangs up."""
    import importlib

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the launcher handles Ctrl-C and stops everyone
    for name in preload:
        importlib.import_module(name)
    baseline = os_threads()
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_r, False)
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)
    signal.signal(signal.SIGCHLD, lambda *_: None)
    children: set[int] = set()
    me = os.getpid()

    def send(doc: dict) -> None:
        try:
            sock.send(json.dumps(doc).encode())
        except OSError:
            pass  # the launcher is gone: its EOF ends the loop

    def reap() -> None:
        while children:
            try:
                pid, status, usage = os.wait4(-1, os.WNOHANG)
            except ChildProcessError:
                children.clear()
                return
            if pid == 0:
                return
            children.discard(pid)
            send({"exit": pid, "status": status, "cpu_s": round(usage.ru_utime + usage.ru_stime, 4)})

    while True:
        ready, _, _ = select.select([sock, wake_r], [], [])
        if wake_r in ready:
            try:
                while os.read(wake_r, 512):
                    pass
            except BlockingIOError:
                pass
            reap()
        if sock not in ready:
            continue
        try:
            data, fds, _, _ = socket.recv_fds(sock, _MAX_PACKET, 2)
        except OSError:
            data, fds = b"", []
        if not data:
            break
        try:
            req = json.loads(data)
            if len(fds) != 2:
                raise ValueError(f"expected 2 descriptors, got {len(fds)}")
            check_fork_safe(baseline)
            pid = os.fork()
        except Exception as exc:  # noqa: BLE001 - one failed request, not the zygote
            for fd in fds:
                os.close(fd)
            send({"error": f"{type(exc).__name__}: {exc}"})
            continue
        if pid == 0:
            _run_child(req["module"], req["argv"], req["env"], fds[0], fds[1], me, req.get("name"))
        try:
            os.setpgid(pid, pid)  # (the child does it too: whoever is first)
        except OSError:
            pass
        children.add(pid)
        for fd in fds:
            os.close(fd)
        send({"pid": pid})
    # The launcher hung up: nothing of the run may outlive it.
    for pid in list(children):
        try:
            os.killpg(pid, signal.SIGKILL)
        except OSError:
            pass
    signal.set_wakeup_fd(-1)
    signal.signal(signal.SIGCHLD, signal.SIG_DFL)
    for pid in list(children):
        try:
            os.waitpid(pid, 0)
        except ChildProcessError:
            pass
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = [a for a in (sys.argv[1:] if argv is None else argv) if not a.startswith("--title-room")]
    sock = socket.socket(fileno=int(args[0]))
    try:
        rc = serve(sock, args[1:])
    finally:
        sock.close()
    # Nothing to tear down: skip the interpreter's (numpy's, Zenoh's) finalisation, the launcher waits for it.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


_early: ForkServer | None = None


def prestart(preload: Sequence[str] = ()) -> None:
    """Start the fork server now, for :func:`take` to hand over later (``flysend launch`` calls this
    before it even builds its argument parser, so that the zygote imports while the launcher does).
    It dies with this process if nobody takes it."""
    global _early
    if _early is None:
        _early = ForkServer(preload)


def discard() -> None:
    """Close a :func:`prestart` server nobody took (the command failed before it needed one)."""
    global _early
    fs, _early = _early, None
    if fs is not None:
        fs.close()


def take(preload: Sequence[str] = ()) -> ForkServer:
    """The server :func:`prestart` started (it is then the caller's to close), else a new one."""
    global _early
    fs, _early = _early, None
    return fs if fs is not None else ForkServer(preload)


# ------------------------------------------------------------------ the launcher's side

class ForkedProcess:
    """A process the zygote forked, as the supervisor sees it (the part of ``subprocess.Popen`` it uses)."""

    def __init__(self, pid: int, args: list[str], stdout: io.BufferedReader, stderr: io.BufferedReader) -> None:
        self.pid = pid
        self.args = args
        self.stdout = stdout
        self.stderr = stderr
        self.returncode: int | None = None
        self.cpu_s: float | None = None
        """User + system CPU seconds of the process, once it has ended."""
        self._ended = threading.Event()

    def _ended_with(self, status: int, cpu_s: float | None) -> None:
        try:
            self.returncode = os.waitstatus_to_exitcode(status)
        except ValueError:  # pragma: no cover
            self.returncode = 1
        self.cpu_s = cpu_s
        self._ended.set()

    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        if not self._ended.wait(timeout):
            raise subprocess.TimeoutExpired(self.args, timeout)
        return self.returncode  # type: ignore[return-value]


class ForkServer:
    """The launcher's handle on a zygote: :meth:`spawn` a process, :meth:`close` at the end."""

    def __init__(self, preload: Sequence[str] = (), *, environ: Mapping[str, str] | None = None) -> None:
        """``preload``: the modules the zygote imports before it forks (what its children import)."""
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "services.processes.zygote", str(theirs.fileno()),
                 *preload, "--title-room=" + " " * TITLE_ROOM],
                pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL, process_group=0,
                env=dict(os.environ if environ is None else environ),
                preexec_fn=functools.partial(die_with_parent, os.getpid()))
        except BaseException:
            ours.close()
            raise
        finally:
            theirs.close()
        self._sock = ours
        self._lock = threading.Lock()  # one request at a time; its answer is the next non-exit packet
        self._answers: list[dict] = []
        self._answered = threading.Condition()
        self._procs: dict[int, ForkedProcess] = {}
        self._exits: dict[int, tuple[int, float | None]] = {}  # exits reported before spawn() returned
        self._gone = False
        self._reader = threading.Thread(target=self._read, daemon=True, name="zygote-reader")
        self._reader.start()

    @staticmethod
    def accepts(argv: Sequence[str]) -> bool:
        """Whether the zygote can run ``argv``: ``python -m MODULE ...`` with this interpreter."""
        return len(argv) >= 3 and argv[0] == sys.executable and argv[1] == "-m" and not argv[2].startswith("-")

    def _read(self) -> None:
        while True:
            try:
                data = self._sock.recv(_MAX_PACKET)
            except OSError:
                data = b""
            if not data:
                break
            doc = json.loads(data)
            if "exit" in doc:
                with self._answered:
                    proc = self._procs.pop(doc["exit"], None)
                    if proc is None:
                        self._exits[doc["exit"]] = (doc["status"], doc.get("cpu_s"))
                if proc is not None:
                    proc._ended_with(doc["status"], doc.get("cpu_s"))
            else:
                with self._answered:
                    self._answers.append(doc)
                    self._answered.notify_all()
        # The zygote is gone: its children died with it (PR_SET_PDEATHSIG).
        with self._answered:
            self._gone = True
            procs, self._procs = list(self._procs.values()), {}
            self._answered.notify_all()
        for proc in procs:
            proc._ended_with(signal.SIGKILL, None)  # a wait status: killed by SIGKILL

    def spawn(self, argv: Sequence[str], env: Mapping[str, str], name: str | None = None) -> ForkedProcess:
        """Start ``argv`` (see :meth:`accepts`) with exactly ``env``; its stdout/stderr are pipes;
        ``name``: its thread name (``top``)."""
        if not self.accepts(argv):
            raise ValueError(f"the zygote runs `python -m MODULE` command lines only, not {list(argv)[:3]}")
        out_r, out_w = os.pipe()
        err_r, err_w = os.pipe()
        try:
            with self._lock:
                try:
                    socket.send_fds(self._sock, [json.dumps({"module": argv[2], "argv": list(argv[3:]), "env": dict(env), "name": name}).encode()],
                                    [out_w, err_w])
                except OSError as exc:
                    raise ForkServerError(exc.errno, f"the zygote is gone ({exc.strerror})") from None
                with self._answered:
                    while not self._answers and not self._gone:
                        self._answered.wait()
                    if not self._answers:
                        raise ForkServerError(f"the zygote is gone (exit status {self._proc.poll()})")
                    doc = self._answers.pop(0)
                    if "error" in doc:
                        raise ForkServerError(doc["error"])
                    proc = ForkedProcess(doc["pid"], list(argv), os.fdopen(out_r, "rb"), os.fdopen(err_r, "rb"))
                    out_r = err_r = -1
                    early = self._exits.pop(proc.pid, None)
                    if early is None:
                        self._procs[proc.pid] = proc
                if early is not None:
                    proc._ended_with(*early)
                return proc
        finally:
            for fd in (out_w, err_w, out_r, err_r):
                if fd >= 0:
                    os.close(fd)

    def close(self, timeout: float = 10.0) -> None:
        """Hang up: the zygote kills what is left of its children and exits."""
        try:
            self._sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self._sock.close()
        try:
            self._proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        self._reader.join(timeout)

    def __enter__(self) -> ForkServer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


if __name__ == "__main__":
    sys.exit(main())
