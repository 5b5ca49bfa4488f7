"""Shared fixtures: free loopback ports and unique run ids."""
from __future__ import annotations

import uuid

import pytest

from protocol.zenoh_config import free_tcp_port


@pytest.fixture
def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    return free_tcp_port()


@pytest.fixture
def run_id(request) -> str:
    """A run id unique to this test (valid for :mod:`protocol.keys`)."""
    return "t" + uuid.uuid4().hex[:12]


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """A skip is a failure (CI runs everything; a test that cannot run proves nothing). Set
    FLYSEND_ALLOW_SKIPS=1 to let skips stand, e.g. on a machine without openssl or compose-go."""
    outcome = yield
    rep = outcome.get_result()
    import os

    if rep.skipped and not hasattr(rep, "wasxfail") and os.environ.get("FLYSEND_ALLOW_SKIPS") != "1":
        rep.outcome = "failed"
        reason = rep.longrepr[2] if isinstance(rep.longrepr, tuple) else str(rep.longrepr)
        rep.longrepr = f"skipped, and a skip is a failure here (FLYSEND_ALLOW_SKIPS=1 allows it): {reason}"
