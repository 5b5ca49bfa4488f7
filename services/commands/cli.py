"""The ``flysend`` command line.

Each sub-command lives in the module that owns it and registers itself through
a ``register(subparsers)`` function; this module only wires them together and
turns :class:`protocol.errors.UserError` into a one-line error and exit 2.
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
    "services.commands.cmd_conformance",
    "protocol.logcli",
]


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (and exit 2), like every user error."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="flysend",
        description="Communication-aware aerial support for ground robots "
        "(reference implementation of 'Where to Fly, What to Send').",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    sub.required = True
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:  # not written yet
                continue
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from protocol.errors import UserError

    parser = build_parser()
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
