"""Conformance results: one :class:`Check` per rule, printed as a table, written as JSON and JUnit XML.

JSON (``--json FILE``)::

    {"passed": bool, "target": str, "checks": [{"name", "passed", "detail", "required", "spec"}]}

``passed`` is false when any *required* check failed; an optional check that
failed is reported (verdict ``warn``) but does not fail the run.

JUnit XML (``--junit FILE``): one ``<testsuite>`` named after the command, one
``<testcase classname=GROUP name=CHECK>`` per check (GROUP is the part of the
name before the first dot), a ``<failure>`` for every failed required check,
``<skipped>`` never (a check that does not apply passes and says why), the
evidence in ``<system-out>``.
"""
from __future__ import annotations

import json
import os
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass, field
from pathlib import Path


@dataclass
class Check:
    """The verdict of one rule: ``name`` (``group.rule``), whether it passed, the evidence."""

    name: str
    passed: bool
    detail: str
    spec: str = ""
    required: bool = True
    seconds: float = 0.0

    @property
    def verdict(self) -> str:
        return "pass" if self.passed else ("FAIL" if self.required else "warn")


@dataclass
class Report:
    """Every check of one conformance run against ``target``."""

    command: str
    target: str
    checks: list[Check] = field(default_factory=list)

    def add(self, check: Check) -> Check:
        self.checks.append(check)
        return check

    @property
    def passed(self) -> bool:
        return all(c.passed or not c.required for c in self.checks)

    def failed(self) -> list[Check]:
        return [c for c in self.checks if not c.passed and c.required]

    def get(self, name: str) -> Check | None:
        for c in self.checks:
            if c.name == name:
                return c
        return None

    # -- outputs ------------------------------------------------------------

    def table(self, width: int = 100) -> str:
        """The human-readable table: check, verdict, evidence (wrapped), and a last summary line."""
        name_w = max([len("check")] + [len(c.name) for c in self.checks])
        ev_w = max(30, width - name_w - 10)
        lines = [f"{'check':<{name_w}}  verdict  evidence", f"{'-' * name_w}  -------  {'-' * ev_w}"]
        for c in self.checks:
            detail = " ".join(c.detail.split()) or "-"
            chunks = [detail[i:i + ev_w] for i in range(0, len(detail), ev_w)] or ["-"]
            lines.append(f"{c.name:<{name_w}}  {c.verdict:<7}  {chunks[0]}")
            lines += [f"{'':<{name_w}}  {'':<7}  {more}" for more in chunks[1:]]
        n_fail = len(self.failed())
        n_warn = sum(1 for c in self.checks if not c.passed and not c.required)
        verdict = "PASSED" if self.passed else "FAILED"
        lines.append(f"{self.command} {self.target}: {verdict} ({len(self.checks)} checks, "
                     f"{n_fail} failed, {n_warn} warnings)")
        return "\n".join(lines)

    def to_json(self) -> dict:
        return {"passed": self.passed, "command": self.command, "target": self.target,
                "checks": [{k: v for k, v in asdict(c).items()} for c in self.checks]}

    def to_junit(self) -> bytes:
        suite = ET.Element("testsuite", name=self.command, tests=str(len(self.checks)),
                           failures=str(len(self.failed())), errors="0", skipped="0",
                           time=f"{sum(c.seconds for c in self.checks):.3f}")
        ET.SubElement(ET.SubElement(suite, "properties"), "property", name="target", value=self.target)
        for c in self.checks:
            group = c.name.split(".", 1)[0]
            case = ET.SubElement(suite, "testcase", classname=f"{self.command.replace(' ', '.')}.{group}",
                                 name=c.name, time=f"{c.seconds:.3f}")
            if not c.passed and c.required:
                fail = ET.SubElement(case, "failure", message=c.detail[:200], type="conformance")
                fail.text = f"{c.detail}\nspec: {c.spec}"
            out = ET.SubElement(case, "system-out")
            out.text = f"{c.verdict}: {c.detail}\nspec: {c.spec}" + ("" if c.required else "\n(optional check)")
        suites = ET.Element("testsuites")
        suites.append(suite)
        return ET.tostring(suites, encoding="utf-8", xml_declaration=True)

    def write(self, json_path: str | os.PathLike | None, junit_path: str | os.PathLike | None) -> None:
        """Write the JSON and/or JUnit files (each through a temporary file renamed into place)."""
        if json_path:
            _atomic_write(Path(json_path), (json.dumps(self.to_json(), indent=2) + "\n").encode())
        if junit_path:
            _atomic_write(Path(junit_path), self.to_junit())


def check_output_paths(*paths: str | os.PathLike | None) -> None:
    """UserError before anything runs when an output path cannot be written (a folder, no parent)."""
    from protocol.errors import UserError

    for p in paths:
        if not p:
            continue
        path = Path(p)
        if path.is_dir():
            raise UserError(f"{path}: is a directory, not a file to write")
        parent = next((q for q in [path.parent, *path.parent.parents] if q.exists()), None)
        if parent is not None and not parent.is_dir():
            raise UserError(f"{path}: {parent} is a file, not a folder")


def _atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
