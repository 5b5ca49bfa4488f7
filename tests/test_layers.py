"""The layout stays true: every import in the tree runs in the direction of docs/architecture.md.

Walks every ``import`` statement of every module (function-level, lazy imports
included: a lazy import is still a dependency) with :mod:`ast`, and fails on
an import against the layers:

    services.commands  ->  services.experiments / services.conformance  ->  services.processes
                       ->  services.runtime  ->  services.core

``protocol`` and ``sim_vehicles`` import nothing of ``services``; the core does
no I/O (no sockets, processes, clocks, files or buses).
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

# A layer may import its own layer and the layers of lower rank.
RANK = {"core": 0, "runtime": 1, "processes": 2, "conformance": 3, "experiments": 3, "commands": 4}
# Compatibility re-exports at services/<name>.py (public imports that predate the layers).
SHIMS = {"services.allocation": "core"}
# What the core may not import: it does no I/O and reads no clock.
CORE_FORBIDDEN = {"socket", "subprocess", "time", "datetime", "os", "shutil", "tempfile", "select", "selectors",
                  "signal", "asyncio", "urllib", "http", "zenoh", "pymavlink", "mcap", "yaml", "matplotlib",
                  "multiprocessing", "pickle", "json"}
# ... and of the packages beside it, only data types and the in-memory hand-off.
CORE_ALLOWED_OUTSIDE = {"protocol.messages", "protocol.errors", "protocol.transport", "sim_vehicles.world"}


def _modules(package: str) -> list[Path]:
    return sorted(p for p in (ROOT / package).rglob("*.py") if "dialect" not in p.parts)


def _name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in the file."""
    tree = ast.parse(path.read_text(), str(path))
    me = _name(path)
    package = me if path.name == "__init__.py" else me.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            # ``from services import core`` imports services.core
            out += [(node.lineno, f"{mod}.{a.name}" if mod in ("services", "protocol", "sim_vehicles") else mod)
                    for a in node.names]
    return out


def _layer(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] != "services" or len(parts) < 2:
        return None
    if module in SHIMS or ".".join(parts[:2]) in SHIMS:
        return SHIMS.get(module) or SHIMS[".".join(parts[:2])]
    return parts[1] if parts[1] in RANK else "?"


def violations() -> list[str]:
    bad = []
    for pkg in ("services", "protocol", "sim_vehicles"):
        for path in _modules(pkg):
            me = _name(path)
            mine = _layer(me) if pkg == "services" else None
            for line, mod in _imports(path):
                where = f"{path.relative_to(ROOT)}:{line} imports {mod}"
                top = mod.split(".")[0]
                if pkg != "services":
                    if top == "services":
                        bad.append(f"{where}: {pkg} never imports services")
                    continue
                if me == "services" or me in SHIMS:
                    if me in SHIMS and top == "services" and _layer(mod) != SHIMS[me]:
                        bad.append(f"{where}: a shim only re-exports its own layer")
                    continue
                if mine == "?":
                    bad.append(f"{path.relative_to(ROOT)}: module outside every layer ({sorted(RANK)})")
                    break
                if top == "services":
                    theirs = _layer(mod)
                    if theirs is None or theirs == "?":
                        bad.append(f"{where}: not a module of a layer")
                    elif RANK[theirs] > RANK[mine] or (theirs != mine and RANK[theirs] == RANK[mine]):
                        bad.append(f"{where}: {mine} may not import {theirs}")
                if mine == "core":
                    if top in CORE_FORBIDDEN:
                        bad.append(f"{where}: the core does no I/O and reads no clock")
                    if top in ("protocol", "sim_vehicles") and not any(
                            mod == a or mod.startswith(a + ".") for a in CORE_ALLOWED_OUTSIDE):
                        bad.append(f"{where}: the core uses only {sorted(CORE_ALLOWED_OUTSIDE)} outside it")
    return bad


def test_imports_run_one_way():
    assert violations() == []


@pytest.mark.parametrize("source, module, expected", [
    ("protocol/x.py", "services.core.planning", "protocol never imports services"),
    ("sim_vehicles/x.py", "services.commands.cmd_run", "sim_vehicles never imports services"),
    ("services/core/x.py", "services.runtime.config", "core may not import runtime"),
    ("services/core/x.py", "time", "the core does no I/O"),
    ("services/core/x.py", "protocol.zenoh_bus", "the core uses only"),
    ("services/runtime/x.py", "services.processes.agents", "runtime may not import processes"),
    ("services/experiments/x.py", "services.commands.cli", "experiments may not import commands"),
    ("services/experiments/x.py", "services.conformance.vehicle", "experiments may not import conformance"),
])
def test_a_wrong_direction_is_caught(tmp_path, monkeypatch, source, module, expected):
    """The walker itself: a planted import against the layers is reported (the test can fail)."""
    for pkg in ("services", "protocol", "sim_vehicles"):
        (tmp_path / pkg).mkdir()
    for sub in RANK:
        (tmp_path / "services" / sub).mkdir()
    f = tmp_path / source
    f.write_text(f"def lazy():\n    import {module}\n")
    monkeypatch.setattr(__import__(__name__), "ROOT", tmp_path)
    found = violations()
    assert len(found) == 1 and expected in found[0], found


def test_user_facing_imports_stay():
    """What users import or run stays where it was (issue 13): the entry point and eq. (15)'s function."""
    from services.allocation import allocate_bandwidth
    from services.core.allocation import allocate_bandwidth as core_alloc

    assert allocate_bandwidth is core_alloc
    text = (ROOT / "pyproject.toml").read_text()
    assert 'flysend = "services.commands.cli:main"' in text
