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
