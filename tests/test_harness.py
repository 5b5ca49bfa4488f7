"""The suite's own rules: a skip is a failure unless FLYSEND_ALLOW_SKIPS=1 (tests/conftest.py)."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _pytest(tmp_path: Path, **env) -> subprocess.CompletedProcess:
    shutil.copy(ROOT / "tests" / "conftest.py", tmp_path / "conftest.py")
    (tmp_path / "test_it.py").write_text("import pytest\n\ndef test_s():\n    pytest.skip('no tool here')\n")
    e = {**os.environ, "PYTHONPATH": str(ROOT), **env}
    e.pop("FLYSEND_ALLOW_SKIPS", None) if "FLYSEND_ALLOW_SKIPS" not in env else None
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "no:xdist",
                           str(tmp_path / "test_it.py")], cwd=tmp_path, env=e, capture_output=True, text=True,
                          timeout=120)


def test_a_skip_fails_the_run(tmp_path):
    p = _pytest(tmp_path)
    assert p.returncode == 1 and "1 failed" in p.stdout and "no tool here" in p.stdout, p.stdout


def test_skips_stand_when_allowed(tmp_path):
    p = _pytest(tmp_path, FLYSEND_ALLOW_SKIPS="1")
    assert p.returncode == 0 and "1 skipped" in p.stdout, p.stdout
