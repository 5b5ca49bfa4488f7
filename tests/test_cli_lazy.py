"""``flysend`` starts lazily: ``--help`` lists every command from a static table, a command
imports only its own module, and the table says what the modules' register() say."""
from __future__ import annotations

import argparse
import json
import subprocess
import sys

from services.commands import cli


def _subparsers(parser: argparse.ArgumentParser) -> argparse._SubParsersAction:
    return next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))


def test_table_matches_the_modules():
    sub = _subparsers(cli.build_parser())  # eager: every module's register()
    helps = {a.dest: a.help for a in sub._choices_actions}
    assert list(helps) == list(cli.COMMANDS)
    for command, (module, help_text) in cli.COMMANDS.items():
        assert helps[command] == help_text, command
        assert module in cli.COMMAND_MODULES
        one = argparse.ArgumentParser()
        import importlib

        s = one.add_subparsers()
        importlib.import_module(module).register(s)
        assert command in s.choices, (command, module)


def test_help_is_the_same_lazy_or_eager():
    assert cli.build_parser(["--help"]).format_help() == cli.build_parser().format_help()
    assert cli.build_parser(["run"]).format_help() == cli.build_parser().format_help()


PROBE = """
import json, sys
from services.commands import cli
try:
    cli.main(sys.argv[1:])
except SystemExit:
    pass
heavy = ("matplotlib", "scipy", "zenoh", "services.commands.cmd_sweep", "services.experiments.report",
         "services.commands.cmd_launch", "services.commands.cmd_bench")
print(json.dumps(sorted(m for m in heavy if m in sys.modules)))
"""


def _loaded(*argv: str) -> tuple[list[str], str]:
    out = subprocess.run([sys.executable, "-c", PROBE, *argv], capture_output=True, text=True, timeout=120)
    return json.loads(out.stdout.strip().splitlines()[-1]), out.stdout + out.stderr


def test_help_imports_no_command_module():
    loaded, out = _loaded("--help")
    assert loaded == [], loaded
    for command in cli.COMMANDS:
        assert command in out


def test_a_command_imports_only_its_module():
    loaded, out = _loaded("run", "--help")
    assert loaded == [], loaded
    assert "--framework" in out
    loaded, _ = _loaded("sweep", "--help")
    assert "services.commands.cmd_sweep" in loaded and "services.commands.cmd_launch" not in loaded


def test_unknown_command_is_one_line():
    out = subprocess.run([sys.executable, "-m", "services.commands.cli", "bogus"], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 2
    assert out.stderr.count("\n") == 1 and "invalid choice: 'bogus'" in out.stderr
