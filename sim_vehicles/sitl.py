"""``flysend sitl uav|ugv``: one simulated vehicle as a MAVLink 2 process on UDP.

Software-in-the-loop in the sense of PX4/ArduPilot SITL: the vehicle speaks
standard MAVLink 2 to its companion (the agent service) and to any ground
station, on one or more ``udpin:``/``udpout:`` links; the flysend dialect adds
the lockstep tick (FLYSEND_STEP) and the sensor output (FLYSEND_SENSOR_PATCH).
It prints one line when it is ready (``uav sysid 1 ready on udpin:127.0.0.1:PORT``)
and stops cleanly on SIGINT / SIGTERM.

The command line (``flysend sitl``) is ``services.commands.cmd_sitl``; this module
never imports ``services``.
"""
from __future__ import annotations

import json
import select
import signal
import time

from protocol.errors import UserError
from protocol.geo import CellFrame
from protocol.udp import UdpEndpoint

DEFAULT_HOME = (47.397742, 8.545594, 488.0)
"""Home (lat, lon, alt AMSL) of the local NED origin: the PX4 SITL default, Zurich."""


def parse_home(text: str) -> tuple[float, float, float]:
    """``LAT,LON[,ALT]`` -> (lat, lon, alt); UserError naming --home."""
    parts = text.split(",")
    try:
        vals = [float(v) for v in parts]
    except ValueError:
        vals = []
    if len(vals) not in (2, 3):
        raise UserError(f"--home: expected LAT,LON[,ALT] in degrees and metres, got {text!r}")
    return vals[0], vals[1], vals[2] if len(vals) == 3 else 0.0


def scenario_cell_frame(sc, home: tuple[float, float, float] = DEFAULT_HOME) -> CellFrame:
    """The :class:`CellFrame` of a scenario: its map's resolution and origin, home at the map frame origin."""
    from sim_vehicles.mapio import load_map

    grid = load_map(sc.map_path)
    return CellFrame(sc.width, sc.height, float(grid.resolution), (float(grid.origin[0]), float(grid.origin[1])),
                     home_lat_deg=home[0], home_lon_deg=home[1], home_alt_m=home[2])


def make_framer(vehicle, signing_key_file: str | None = None):
    """The vehicle's framer, signing with the configured key (timestamps from the monotonic ``now``)."""
    import os

    from protocol.mavlink_link import signing_offset
    from protocol.signing import load_signing_key
    from sim_vehicles.vehicle import VehicleFramer

    key = load_signing_key(os.environ, signing_key_file)
    if key is None:
        return VehicleFramer(vehicle)
    return VehicleFramer(vehicle, signing_key=key, signing_offset_s=signing_offset(time.time(), time.monotonic()))


def serve(vehicle, framer, endpoints: list[UdpEndpoint], kind: str, persist: _Persist | None = None) -> int:
    stop = []

    def on_signal(signum, frame) -> None:
        stop.append(signum)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        print(f"{kind} sysid {vehicle.sysid} ready on {' '.join(e.url for e in endpoints)}", flush=True)
        tick = 0.05 if vehicle.lockstep else min(0.05, 0.5 / vehicle.steps_per_s)
        socks = {e.fileno(): e for e in endpoints}
        while not stop:
            now = time.monotonic()
            for f in framer.poll(now):
                for e in endpoints:
                    e.send(f)
            try:
                ready, _, _ = select.select(list(socks), [], [], tick)
            except InterruptedError:
                continue
            for fd in ready:
                e = socks[fd]
                while (got := e.recv()) is not None:
                    data, addr = got
                    replies = framer.feed(data, time.monotonic())
                    # Saved before answering: what a companion has seen is in the checkpoint.
                    for f in persist.after_input(framer, bool(endpoints[0].peers)) if persist is not None else ():
                        for other in endpoints:
                            other.send(f)
                    for frame, broadcast in replies:
                        if broadcast:
                            for other in endpoints:
                                other.send(frame)
                        else:
                            e.send_to(frame, addr)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    # What a hostile or keyless peer tried: frames dropped per reason, commands refused.
    print(f"{kind} sysid {vehicle.sysid} counters {json.dumps(framer.counters(), sort_keys=True)}", flush=True)
    print(f"{kind} sysid {vehicle.sysid} stopped", flush=True)
    return 0


# -- checkpoints (protocol/checkpoint.py): a killed vehicle restarts where it was ------------

def vehicle_state(v) -> dict:
    """Everything of a :class:`SimVehicle` that a restart must keep (position, arming, mission and
    its progress, guided target, last lockstep step answered)."""
    m = v.mission
    return {"pos": v.pos, "armed": v.armed, "mission": m.state(),
            "mission_running": v.mission_running, "mission_finished": v.mission_finished,
            "mission_started": v._mission_started, "guided_target": v.guided_target,
            "last_step": v.last_step, "ticks": v.ticks, "uploads": v.uploads, "intervals": dict(v._intervals)}


def restore_vehicle(v, st: dict, now: float) -> None:
    """Put a freshly built :class:`SimVehicle` back in the state :func:`vehicle_state` saved."""
    m = v.mission
    v.pos, v.armed = tuple(st["pos"]), st["armed"]
    m.restore(st["mission"])
    v.mission_running, v.mission_finished = st["mission_running"], st["mission_finished"]
    v._mission_started, v.guided_target = st["mission_started"], st["guided_target"]
    v.last_step, v.ticks, v.uploads, v._intervals = st["last_step"], st["ticks"], st["uploads"], dict(st["intervals"])
    if v.last_step is not None:
        # A repeated FLYSEND_STEP(last_step) is answered with the same observation, rebuilt.
        obs = [v.mission_current(), v.local_position(now), v.global_position(now)]
        v._last_obs = obs + v._codec.to_mavlink(v.sense(v.last_step))


class _Persist:
    """A vehicle's checkpoint: saved whenever handling input changed its state; on a restart,
    loaded, and a STATUSTEXT saying so sent once a peer has been heard."""

    def __init__(self, vehicle, checkpoint) -> None:
        from protocol.checkpoint import VEHICLE_RESUMED_TEXT

        self.vehicle, self.checkpoint = vehicle, checkpoint
        self.announce: list = []
        if checkpoint.resume and (st := checkpoint.load()) is not None:
            restore_vehicle(vehicle, st, time.monotonic())
            text = f"{VEHICLE_RESUMED_TEXT} at step {vehicle.last_step}"
            self.announce = [vehicle.d.MAVLink_statustext_message(6, text.encode("ascii"))]  # MAV_SEVERITY_INFO
            print(f"{vehicle.kind} sysid {vehicle.sysid} resumed from {checkpoint.path} "
                  f"(step {vehicle.last_step}, cell {vehicle.pos})", flush=True)
        self.last = vehicle_state(vehicle)

    def after_input(self, framer, companion_heard: bool) -> list[bytes]:
        st = vehicle_state(self.vehicle)
        if st != self.last:
            self.checkpoint.save(st)
            self.last = st
        if not companion_heard:
            return []
        out, self.announce = [framer.pack(m) for m in self.announce], []
        return out


def vehicle_checkpoint(vehicle, name: str) -> _Persist | None:
    """The vehicle's checkpoint ``name`` (uav, ugvK) in the run's state directory, if it has one."""
    from protocol.checkpoint import Checkpoint

    ck = Checkpoint.from_env(name)
    return None if ck is None else _Persist(vehicle, ck)
