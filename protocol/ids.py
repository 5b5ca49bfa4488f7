"""MAVLink system and component ids of the agents.

One sysid per vehicle, as the MAVLink ecosystem expects: the UAV (supporter)
is system 1, the UGV of seeker k is system 1 + k. On each system the
autopilot (simulated or real) is component 1 and the agent service, which is
the vehicle's companion computer, is MAV_COMP_ID_ONBOARD_COMPUTER (191).
"""
from __future__ import annotations

SUPPORTER_AGENT = 0
"""Agent number of the supporter (seekers are 1..r as in the paper)."""
AUTOPILOT_COMPID = 1
COMPANION_COMPID = 191
MAX_SEEKERS = 200
"""Seekers one run can have: agent k has sysid 1 + k, below the clock's 250 (the dialect's limit)."""
MAX_MAP_SIDE = 65535
"""Cells per map side at most: the dialect carries cell coordinates as uint16."""
CLOCK_SYSID = 250
"""The lockstep clock / launcher (a ground-side system)."""


def agent_sysid(agent: int) -> int:
    """System id of agent ``agent`` (0 = supporter, k = seeker k)."""
    if not 0 <= agent <= MAX_SEEKERS:
        raise ValueError(f"agent {agent} outside 0..{MAX_SEEKERS}")
    return 1 + agent


def sysid_agent(sysid: int) -> int:
    return sysid - 1
