"""The ``flysend`` command line.

Each sub-command lives in the module that owns it and registers itself through
a ``register(subparsers)`` function; this module only wires them together and
turns :class:`protocol.errors.UserError` into a one-line error and exit 2.

Start-up is lazy: :data:`COMMANDS` names every sub-command with its module and
its one-line help, so ``flysend --help`` lists them all without importing any,
and ``flysend X ...`` imports only X's module (and what it needs: matplotlib,
scipy, Zenoh, ... load only for the commands that use them).
tests/test_cli_lazy.py checks the table against the modules' register().
"""
from __future__ import annotations

import argparse
import importlib
import sys

# module path -> its register() adds one or more sub-commands.
COMMAND_MODULES = [
    "services.commands.cmd_run",
    "services.commands.cmd_launch",
    "services.commands.cmd_service",
    "services.commands.cmd_sweep",
    "services.commands.cmd_loss",
    "services.commands.cmd_bench",
    "services.commands.cmd_bench_load",
    "services.commands.cmd_sitl",
    "services.commands.cmd_dialect",
    "services.commands.cmd_conformance",
    "protocol.logcli",
]

# sub-command -> (its module, its help as the module's register() gives it), in COMMAND_MODULES order.
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("services.commands.cmd_run", "run one scenario in-process and write result.json"),
    "demo": ("services.commands.cmd_run", "the default scenario under UI, FI1 and MILP1, as the paper's Table 1"),
    "launch": ("services.commands.cmd_launch",
               "run one scenario as separate processes over Zenoh and MAVLink (docs/hil.md)"),
    "service": ("services.commands.cmd_service",
                "run one agent service (used by `flysend launch` and docker-compose)"),
    "sweep": ("services.commands.cmd_sweep",
              "run a scenario over trials, frameworks and budgets (Figures 6-7, Tables 1-2)"),
    "reproduce": ("services.commands.cmd_sweep",
                  "sweep terrain32, terrain64 and maze30 and write report.md against the paper"),
    "loss-sweep": ("services.commands.cmd_loss", "total cost and data against the radio's frame-loss rate"),
    "bench": ("services.commands.cmd_bench",
              "measure run, step and sweep speed on this machine; write bench.json/bench.md"),
    "bench-load": ("services.commands.cmd_bench_load",
                   "load/soak benchmark: a big map, many seekers, over Zenoh (not CI)"),
    "sitl": ("services.commands.cmd_sitl", "a simulated UAV or UGV speaking MAVLink 2 over UDP"),
    "dialect": ("services.commands.cmd_dialect",
                "the flysend MAVLink dialect for pymavlink, mavlogdump, MAVProxy, MAVExplorer"),
    "conformance": ("services.commands.cmd_conformance",
                    "check a MAVLink vehicle or a third-party agent against the protocols"),
    "log": ("protocol.logcli", "inspect, recover and export wire logs (MCAP)"),
}
HIDDEN_COMMANDS = {"plan": "services.commands.cmd_launch"}
"""Sub-commands that --help does not list (debugging), by module."""
EARLY_FORK_SERVER = {"launch", "demo"}
"""Commands that fork their processes from a fork server (services/processes/zygote.py), started first."""
FORK_SERVER_PRELOAD = (
    "services.commands.cli",
    "services.commands.cmd_service",
    "services.commands.cmd_sitl",
    "services.processes.agents",
    "services.runtime.recording",
    "services.runtime.runs",
    "protocol.zenoh_bus",
    "protocol.mavlink_link",
    "protocol.wirelog",
    "protocol.mavlink_json",
    "sim_vehicles.sitl",
)
"""What the fork server of a launch imports before forking: everything the clock, a service or a
vehicle imports at its start (none of it starts a thread or opens a session on import)."""


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (and exit 2), like every user error."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _command_word(argv: list[str]) -> str | None:
    """The sub-command ``argv`` names (its first word not an option), or None."""
    for word in argv:
        if not word.startswith("-"):
            return word
    return None


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The ``flysend`` parser. Without ``argv`` every command module is loaded (tests,
    docs); with it only the module of the command ``argv`` names, the others being
    listed from :data:`COMMANDS` (enough for ``--help`` and for a usage error)."""
    parser = OneLineParser(
        prog="flysend",
        description="Communication-aware aerial support for ground robots "
        "(reference implementation of 'Where to Fly, What to Send').",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    sub.required = True
    if argv is None:
        modules = COMMAND_MODULES
    else:
        word = _command_word(argv)
        modules = ([COMMANDS[word][0]] if word in COMMANDS else
                   [HIDDEN_COMMANDS[word]] if word in HIDDEN_COMMANDS else [])
    loaded: set[str] = set()
    for name in modules:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:  # not written yet
                continue
            raise
        module.register(sub)
        loaded.add(name)
    if argv is not None:
        # The rest by name and help only, in the table's order (argparse lists in insertion order).
        for command, (name, help_text) in COMMANDS.items():
            if name not in loaded and command not in sub.choices:
                sub.add_parser(command, help=help_text, add_help=False)
        order = list(COMMANDS)
        sub._choices_actions.sort(key=lambda a: order.index(a.dest) if a.dest in order else len(order))
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if _command_word(argv) in EARLY_FORK_SERVER and not {"-h", "--help"} & set(argv):
        from services.processes import zygote

        zygote.prestart(FORK_SERVER_PRELOAD)  # it imports the run's modules while we import ours (README, Performance)
        try:
            return _main(argv)
        finally:
            zygote.discard()
    return _main(argv)


def _main(argv: list[str]) -> int:
    from protocol.errors import UserError

    parser = build_parser(argv)
    args = parser.parse_args(argv)
    try:
        rc = args.func(args)
    except UserError as exc:
        print(f"flysend: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        # The reader went away (``flysend log inspect ... | head``): not an error.
        import os

        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    except KeyboardInterrupt:
        print("flysend: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
