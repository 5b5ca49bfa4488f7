"""``flysend launch`` (and the debugging ``flysend plan``): one run as separate processes (docs/hil.md)."""
from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from services.processes.launch_plan import DEFAULT_RUN_ID, TOPOLOGIES, _local_argv, format_plan, plan, reconcile_restarts


def add_launch_args(p: argparse.ArgumentParser) -> None:
    from services.commands.scenario_args import add_scenario_args

    add_scenario_args(p)
    p.add_argument("--out", required=True, help="output directory (result.json, wire.mcap, logs/)")
    p.add_argument("--run-id", default=DEFAULT_RUN_ID,
                   help="bus key prefix flysend/<run-id>/ (default: %(default)s)")


def cmd_launch(args: argparse.Namespace) -> int:
    from protocol.keys import check_run_id
    from protocol.errors import UserError

    try:
        check_run_id(args.run_id)
    except ValueError as exc:
        raise UserError(f"--run-id: {exc}") from None
    clock_extra = ["--progress"]
    if getattr(args, "foxglove", None) is not None:
        from services.runtime.live import parse_address

        host, port = parse_address(args.foxglove)  # a bad address fails here, before anything starts
        clock_extra += ["--foxglove", f"{host}:{port}"]
    out = Path(args.out)
    from services.commands.cmd_run import check_out

    check_out(out, getattr(args, "force", False))  # never mix two runs in one folder
    from services.processes import zygote

    # The fork server imports what every process imports while we plan (README, Performance).
    from services.commands.cli import FORK_SERVER_PRELOAD

    with zygote.take(FORK_SERVER_PRELOAD) as fork_server:
        return _launch(args, out, clock_extra, fork_server)


def _launch(args: argparse.Namespace, out: Path, clock_extra: list[str], zygote) -> int:
    from dataclasses import replace
    from types import SimpleNamespace

    from protocol import checkpoint
    from services.core.scenario import FRAMEWORK_LABELS
    from services.processes.supervisor import Supervisor

    if out.exists() and getattr(args, "force", False):
        import shutil

        shutil.rmtree(out)
    state = out / "state"
    checkpoint.clear(state)  # a restart must never load another run's state
    # Every child checkpoints into OUT/state; a restarted one also gets RESUME_ENV (docs/hil.md, "Crashes").
    specs = [replace(s, argv=_local_argv(s.argv), env={**s.env, checkpoint.STATE_DIR_ENV: str(state.resolve())})
             for s in plan(args, topology="local")]
    specs = [replace(s, argv=[*s.argv, *clock_extra]) if s.name == "clock" else s for s in specs]
    progress = ProgressOut(sys.stdout)
    try:
        with Supervisor(specs, out, main="clock", grace_s=args.grace_s, watchdog_s=args.watchdog_s,
                        max_restarts=getattr(args, "max_restarts", 3), restart_env={checkpoint.RESUME_ENV: "1"},
                        parallel=True, environ=run_environ(args), stdout=progress, fork_server=zygote) as sup:
            rc = sup.wait()
    finally:
        progress.end()
    result = out / "result.json"
    if rc == 0 and result.exists():
        from services.experiments.tables import table1

        data = reconcile_restarts(result, sup.restarts, sup.cpu_s)
        seekers = [SimpleNamespace(cost=s["cost"], reached=s["reached"]) for s in data["seekers"]]
        row = SimpleNamespace(seekers=seekers, total_cost=data["total_cost"], cells_sent=data["cells_sent"])
        print(table1([(FRAMEWORK_LABELS.get(args.framework, args.framework), row)]))
        print(f"result: {result}  wire log: {out / 'wire.mcap'}  logs: {out / 'logs'}")
        if data.get("restarts"):
            print("restarts: " + ", ".join(f"{r['process']} (step {r['step']})" for r in data["restarts"]))
        return 0 if data.get("all_reached", False) else 1
    return rc


def run_environ(args: argparse.Namespace, environ=None) -> dict[str, str]:
    """The launcher's environment for its children: with a signing key, always.

    ``$FLYSEND_SIGNING_KEY`` when set; else a fresh random 32-byte key for this run only
    (``secrets.token_bytes``), so a run admits only its own processes (docs/security.md). The
    key travels only in the children's environment: never on a command line, in a log or a
    file. ``--insecure-no-signing`` removes it (debugging: anyone on the machine can then
    inject frames into the run)."""
    import os
    import secrets
    import sys

    from protocol.signing import ENV_VAR, KEY_BYTES

    env = dict(os.environ if environ is None else environ)
    if getattr(args, "insecure_no_signing", False):
        env.pop(ENV_VAR, None)
        print("flysend launch: WARNING: --insecure-no-signing: frames are not signed; any process on this "
              "machine can join the run's bus and inject frames", file=sys.stderr, flush=True)
    elif ENV_VAR not in env:
        env[ENV_VAR] = secrets.token_bytes(KEY_BYTES).hex()
    return env


PROGRESS_RE = re.compile(r"^\[clock\] clock: progress step=(\d+) max=(\d+) done=(\d+)/(\d+) cells=(\d+) bits=(\d+)$")


def progress_text(line: str) -> str | None:
    """The progress line of a clock's ``clock: progress ...`` output line; None for any other line."""
    m = PROGRESS_RE.match(line)
    if m is None:
        return None
    k, n, done, r, cells, bits = m.groups()
    return f"step {k} of at most {n}: {done}/{r} seekers done, {cells} cells / {bits} bits sent"


class ProgressOut:
    """The launcher's output: children's lines as they come, the clock's progress lines as one
    line rewritten in place when ``stream`` is a terminal, and not at all when it is not (a log)."""

    def __init__(self, stream) -> None:
        self.stream = stream
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self._shown = 0

    def write(self, text: str) -> None:
        for line in text.splitlines():
            shown = progress_text(line)
            if shown is not None:
                if self.tty:
                    self.stream.write("\r" + shown.ljust(self._shown))
                    self._shown = len(shown)
                continue
            if self._shown:
                self.stream.write("\r" + " " * self._shown + "\r")
                self._shown = 0
            self.stream.write(line + "\n")

    def flush(self) -> None:
        self.stream.flush()

    def end(self) -> None:
        if self._shown:
            self.stream.write("\n")
            self._shown = 0
        self.stream.flush()


def _non_negative_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {v}")
    return v


def cmd_plan(args: argparse.Namespace) -> int:
    specs = plan(args, topology=args.topology)
    print(format_plan(specs))
    return 0


def register(sub) -> None:
    p = sub.add_parser("launch", help="run one scenario as separate processes over Zenoh and MAVLink (docs/hil.md)")
    add_launch_args(p)
    p.add_argument("--watchdog-s", type=float, default=None, metavar="S",
                   help="abort the run after S seconds of wall time (default: no limit)")
    p.add_argument("--grace-s", type=float, default=5.0, metavar="S",
                   help="seconds between SIGTERM and SIGKILL when stopping (default: %(default)s)")
    p.add_argument("--force", action="store_true", help="replace a non-empty --out (its old contents are removed first)")
    p.add_argument("--insecure-no-signing", action="store_true",
                   help="debugging only: do not sign (by default every frame is signed with $FLYSEND_SIGNING_KEY "
                        "or a fresh per-run key, and frames from outside the run are dropped)")
    from services.commands.scenario_args import add_foxglove_arg

    add_foxglove_arg(p)
    p.add_argument("--max-restarts", type=_non_negative_int, default=3, metavar="N",
                   help="restart a service or vehicle that dies up to N times, from its checkpoint "
                        "(default: %(default)s; the clock is never restarted)")
    p.set_defaults(func=cmd_launch)

    # No help=: Python 3.11 lists even a SUPPRESSed sub-command; without help it is not listed.
    d = sub.add_parser("plan",
                       description="debug: print the command lines `flysend launch` would start")
    add_launch_args(d)
    d.add_argument("--topology", choices=TOPOLOGIES, default="local")
    d.set_defaults(func=cmd_plan)
