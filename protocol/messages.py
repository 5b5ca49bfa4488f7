"""Agent-to-agent messages as plain, immutable Python values.

These are what the algorithms in ``services`` produce and consume. ``protocol``
turns them into MAVLink 2 frames (``protocol.codec``) and back; nothing here
knows about bytes, sockets or clocks.

Coordinates are 0-indexed grid cells ``(x, y)`` with ``(0, 0)`` the lower-left
cell (ROS map_server convention). User-facing text (configs, result.json, CLI)
uses the paper's 1-indexed cells; the conversion happens only at those edges.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum


class RunState(IntEnum):
    """State of the run carried by a :class:`StepTick` (MAVLink FLYSEND_RUN_STATE)."""

    RUNNING = 0
    FINISHED = 1
    ABORTED = 2


class StepStatus(IntEnum):
    """An agent's state after a step, carried by :class:`StepDone` (FLYSEND_STEP_STATUS)."""

    OK = 0
    ARRIVED = 1
    FAILED = 2
    REQUESTED = 3
    """Mid-step: a seeker sent its path request (the radio may have lost it)."""
    RESUMED = 4
    """Not a step's end: the agent was restarted from its checkpoint of the end of step ``step``."""
    VEHICLE_RESUMED = 5
    """Not a step's end: the agent's vehicle was restarted from its checkpoint (noticed in step ``step``)."""
    READY = 6
    """Not a step: the agent is subscribed and its consumers hear it; the clock starts on every agent's READY."""
    SENT = 7
    """Not a step's end: the supporter sent every map-cells message of step ``step`` (the seekers' barrier)."""


Cell = tuple[int, int]
"""A grid cell ``(x, y)``, 0-indexed."""

CellValue = tuple[int, int, int]
"""A transmitted cell ``(o, x, y)``: occupancy then coordinates, as in the paper."""


@dataclass(frozen=True, slots=True)
class PathRequest:
    """A seeker's request to the supporter (Section III-B).

    ``waypoints`` is the path data rho(pi_hat, m) of eq. (5), ordered from the
    seeker's position towards its goal; ``epsilon`` is eq. (6).
    """

    seeker: int
    step: int
    epsilon: float
    goal: Cell
    waypoints: tuple[Cell, ...]
    pos: Cell | None = None
    """The seeker's current cell, the first cell of pi_hat (None: not given). The
    paper's supporter does not use it; the 'seeker knowledge' extension infers
    from it the cells the seeker has sensed (docs/decisions.md)."""


@dataclass(frozen=True, slots=True)
class MapCells:
    """Map cells the supporter sends to one seeker in one period.

    Each cell costs ``b0`` bits on the paper's accounting. ``seq`` numbers the
    map-cell messages to one seeker (used by the reliable-delivery layer).
    """

    seeker: int
    step: int
    b0: int
    cells: tuple[CellValue, ...]
    seq: int = 0


@dataclass(frozen=True, slots=True)
class SensorPatch:
    """A vehicle's sensor output: the occupancy of its n x n window.

    The window is clipped to the map: ``(x0, y0)`` is its lower-left cell and
    ``values`` holds ``width * height`` occupancy values row by row, bottom row
    first (index ``(y - y0) * width + (x - x0)``).
    """

    agent: int
    step: int
    x0: int
    y0: int
    width: int
    height: int
    values: tuple[int, ...]

    def cells(self) -> list[CellValue]:
        """The patch as ``(o, x, y)`` tuples, row-major from the lower-left."""
        return [
            (self.values[j * self.width + i], self.x0 + i, self.y0 + j)
            for j in range(self.height)
            for i in range(self.width)
        ]


@dataclass(frozen=True, slots=True)
class StepTick:
    """The lockstep clock: step ``step`` begins (sent by the clock owner).

    ``state`` is ``RunState.FINISHED`` / ``ABORTED`` on the tick that ends the run.
    """

    step: int
    state: RunState = RunState.RUNNING


@dataclass(frozen=True, slots=True)
class StepDone:
    """An agent reports it has finished its part of step ``step``."""

    agent: int
    step: int
    status: StepStatus = StepStatus.OK


@dataclass(frozen=True, slots=True)
class CellsAck:
    """A seeker acknowledges :class:`MapCells` messages by ``seq`` (modulo 2**16).

    ``seq`` is the newest message received, and ``seq - 1 - i`` (modulo 2**16)
    also arrived for each bit ``i`` set in the 32-bit ``bitmap``. A window
    backwards, not a cumulative ack: resent cells travel in new messages, so a
    lost seq is never filled in and a cumulative ack would stall at it.
    """

    seeker: int
    seq: int
    bitmap: int = 0
