"""The vehicle link: what an agent service sees of its vehicle.

Two implementations share this interface and one contract test suite
(``tests/test_vehicle_link_contract.py``): an in-process link that drives a
simulated vehicle core directly, and a MAVLink endpoint link that talks
standard MAVLink 2 (common.xml, plus the flysend dialect's lockstep and sensor
messages) over UDP to a vehicle process — a flysend SITL now, a real autopilot
later.

Lockstep contract (docs/hil.md): during step k the service commands a motion
(:meth:`move` for a UGV, :meth:`set_path` for a UAV); the vehicle applies it
when the service calls :meth:`observe` for step k + 1, then senses and reports.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

from protocol.messages import Cell, SensorPatch


@dataclass(frozen=True)
class VehicleObservation:
    step: int
    position: Cell
    patch: SensorPatch
    mission_seq: int | None = None
    """The mission item the vehicle flies to next (UAV), if a mission is loaded."""


class VehicleLinkError(RuntimeError):
    """The vehicle did not answer in time, refused a mission, or reported nonsense."""


class VehicleLink(ABC):
    """A service's handle on its vehicle. Time, where needed, is passed in."""

    @abstractmethod
    def connect(self, timeout_s: float = 10.0) -> None:
        """Wait for the vehicle's HEARTBEAT (compid 1), arm it; raise VehicleLinkError on timeout."""

    @abstractmethod
    def observe(self, step: int) -> VehicleObservation:
        """Lockstep tick ``step``: the vehicle applies the pending motion, senses and reports."""

    @abstractmethod
    def move(self, cell: Cell) -> bool:
        """UGV: command a one-cell move (SET_POSITION_TARGET_LOCAL_NED) for the next tick.

        Returns False when the vehicle refuses (an obstacle, not a neighbour);
        the vehicle then stays where it is.
        """

    @abstractmethod
    def set_path(self, cells: list[Cell]) -> None:
        """UAV: make the vehicle's mission fly ``cells`` (one per tick), starting with the next tick.

        Uploads a new mission (mission microservice) only when the loaded one
        does not already continue with exactly these cells, and starts it
        (MAV_CMD_MISSION_START) if it is not running.
        """

    @abstractmethod
    def close(self) -> None: ...

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
