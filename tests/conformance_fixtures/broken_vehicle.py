"""``flysend sitl`` with one MAVLink rule broken, for ``flysend conformance vehicle``'s own tests.

    python tests/conformance_fixtures/broken_vehicle.py BREAK uav --config C --link URL [...]

BREAK is one of :data:`BREAKS`; the rest is ``flysend sitl``'s command line. Each break patches the
simulated vehicle (sim_vehicles.vehicle.SimVehicle, protocol.mission) in this process only.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import protocol.mission as mission  # noqa: E402
import sim_vehicles.vehicle as V  # noqa: E402


def no_mission() -> None:
    """The mission microservice is missing: every MISSION_* message goes unanswered."""
    mission.MissionServer.handle = lambda self, msg, now: []


def accept_all() -> None:
    """Every command is ACKed ACCEPTED, whatever happened (refusals and unknown commands included)."""
    orig = V.SimVehicle._command

    def _command(self, msg, now):
        out = orig(self, msg, now)
        for m in out:
            if m.get_type() == "COMMAND_ACK":
                m.result = V.MAV_RESULT_ACCEPTED
        return out

    V.SimVehicle._command = _command


def arm_ignored() -> None:
    """ARM is ACKed ACCEPTED but the vehicle stays disarmed."""
    orig = V.SimVehicle._command

    def _command(self, msg, now):
        if msg.command == V.MAV_CMD_COMPONENT_ARM_DISARM and msg.param1 == 1.0:
            return [self._ack(msg, msg.command, V.MAV_RESULT_ACCEPTED)]
        return orig(self, msg, now)

    V.SimVehicle._command = _command


def float_cast_bytewise() -> None:
    """AUTOPILOT_VERSION claims the bytewise parameter encoding; integers are still sent C-cast (5 -> 5.0)."""
    orig = V.SimVehicle.autopilot_version

    def autopilot_version(self):
        m = orig(self)
        m.capabilities |= 16  # MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
        return m

    V.SimVehicle.autopilot_version = autopilot_version
    if hasattr(V, "param_to_wire"):  # a vehicle that encodes bytewise: make it C-cast instead
        V.param_to_wire = lambda value, ptype: float(value)


def unsigned_accepted() -> None:
    """With a signing key the vehicle signs what it sends but takes unsigned and wrongly signed frames."""
    orig = V.VehicleFramer.__init__

    def __init__(self, vehicle, **kw):
        orig(self, vehicle, **kw)
        self.decoder.signing = None  # signatures no longer checked on the way in

    V.VehicleFramer.__init__ = __init__


def impossible_items_accepted() -> None:
    """Mission items are stored without checking their coordinates (issue 14 item 5, before the fix)."""
    mission.check_item = lambda item: None


BREAKS = {f.__name__: f for f in (no_mission, accept_all, arm_ignored, float_cast_bytewise, unsigned_accepted,
                                  impossible_items_accepted)}


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in BREAKS:
        print(f"usage: broken_vehicle.py {{{','.join(BREAKS)}}} uav|ugv SITL-ARGS...", file=sys.stderr)
        return 2
    BREAKS[argv[0]]()
    from services.commands.cmd_sitl import main as sitl_main

    return sitl_main(argv[1:])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
