"""The in-process vehicle link: a service drives a :class:`SimVehicle` without a socket.

:class:`InProcessVehicleLink` is :class:`protocol.mavlink_link.MavlinkCompanion`
over a loopback transport: every request is packed into a real MAVLink 2 frame
by the link's codec, parsed by the vehicle's own ``MAVLink`` object, answered
and packed again, so in-process runs carry exactly the bytes a UDP run would
(and ``tap`` sees them, e.g. to copy them to the bus recorder).
"""
from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable

from protocol.mavlink_link import MavlinkCompanion, Tap
from sim_vehicles.vehicle import SimVehicle, VehicleFramer


class LoopbackTransport:
    """Frames go straight into a :class:`VehicleFramer`; its answers queue up for ``recv``."""

    synchronous = True

    def __init__(self, vehicle: SimVehicle, clock: Callable[[], float], *, signing_key: bytes | None = None,
                 signing_offset_s: float = 0.0) -> None:
        self.framer = VehicleFramer(vehicle, signing_key=signing_key, signing_offset_s=signing_offset_s)
        self.clock = clock
        self._queue: deque[bytes] = deque()

    def send(self, data: bytes) -> None:
        self._queue.extend(f for f, _ in self.framer.feed(data, self.clock()))

    def recv(self, timeout_s: float) -> bytes | None:
        if not self._queue:
            self._queue.extend(self.framer.poll(self.clock()))
        return self._queue.popleft() if self._queue else None

    def close(self) -> None:
        self._queue.clear()


class InProcessVehicleLink(MavlinkCompanion):
    """The :class:`protocol.vehicle_link.VehicleLink` of an in-process simulated vehicle.

    With ``signing_key`` both ends sign and verify, with timestamps from
    ``clock`` (shared by the link and the vehicle) plus ``signing_offset_s``.
    """

    def __init__(self, vehicle: SimVehicle, *, tap: Tap | None = None,
                 clock: Callable[[], float] = time.monotonic, timeout_s: float = 5.0,
                 signing_key: bytes | None = None, signing_offset_s: float = 0.0) -> None:
        transport = LoopbackTransport(vehicle, clock, signing_key=signing_key, signing_offset_s=signing_offset_s)
        super().__init__(transport, sysid=vehicle.sysid, cell_frame=vehicle.frame,
                         dialect=vehicle.d, agent=vehicle.agent, tap=tap, timeout_s=timeout_s, clock=clock,
                         phi_max=vehicle.phi_max, altitude_m=vehicle.altitude_m,
                         signing_key=signing_key, signing_offset_s=signing_offset_s)
        self.vehicle = vehicle
