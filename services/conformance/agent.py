"""``flysend conformance agent`` (placeholder until written)."""
from __future__ import annotations


def add_agent_args(p) -> None:
    p.add_argument("--role", choices=("seeker", "supporter"), required=True)


def check_agent_from_args(args):
    raise NotImplementedError
