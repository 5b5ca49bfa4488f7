"""``flysend sitl uav|ugv``: one simulated vehicle as a MAVLink 2 process on UDP.

Software-in-the-loop in the sense of PX4 SITL: the vehicle speaks standard
MAVLink 2 to its companion (the agent service, ``--link``) and, as a PX4
multicopter or rover, to any ground station (``--gcs``), on ``udpin:``/``udpout:``
links, one :class:`sim_vehicles.vehicle.VehicleFramer` each (a ground station's
with PX4's default streams and without the dialect); the flysend dialect adds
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
from sim_vehicles.vehicle import BROADCAST_TYPES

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
    """The :class:`CellFrame` of a scenario: its map's resolution and origin (moved by a crop to the
    known area), home at the map frame origin."""
    return CellFrame(sc.width, sc.height, float(sc.map_resolution), (float(sc.map_origin[0]), float(sc.map_origin[1])),
                     home_lat_deg=home[0], home_lon_deg=home[1], home_alt_m=home[2])


def make_framer(vehicle, signing_key_file: str | None = None, *, gcs: bool = False, dialect_out: bool | None = None):
    """One link's framer, signing with the configured key (timestamps from the monotonic ``now``).

    ``gcs``: a ground-station link (PX4's default streams; the dialect's own messages only with
    ``dialect_out``)."""
    import os

    from protocol.mavlink_link import monotonic_signing_offset
    from protocol.signing import load_signing_key
    from sim_vehicles.vehicle import VehicleFramer

    key = load_signing_key(os.environ, signing_key_file)
    if key is None:
        return VehicleFramer(vehicle, gcs=gcs, dialect_out=dialect_out)
    return VehicleFramer(vehicle, signing_key=key, signing_offset_s=monotonic_signing_offset(),
                         gcs=gcs, dialect_out=dialect_out)


def _counters(framers) -> dict:
    """Every link's counters, summed."""
    total: dict = {"accepted": 0, "rejected": {}, "refused": {}, "ignored": 0}
    for f in framers:
        c = f.counters()
        total["accepted"] += c["accepted"]
        total["ignored"] += c["ignored"]
        for reason, n in c["rejected"].items():
            total["rejected"][reason] = total["rejected"].get(reason, 0) + n
        total["refused"] = c["refused"]  # the vehicle's, the same for every link
    total["rejected"] = dict(sorted(total["rejected"].items()))
    return total


def serve(vehicle, framers, endpoints: list[UdpEndpoint], kind: str, persist: _Persist | None = None) -> int:
    """Serve ``endpoints[i]`` with ``framers[i]`` (one framer for all of them: the old single-link form)
    until SIGINT / SIGTERM."""
    if not isinstance(framers, (list, tuple)):
        framers = [framers] * len(endpoints)
    links = list(zip(endpoints, framers))
    distinct = list({id(f): f for f in framers}.values())
    stop = []

    def on_signal(signum, frame) -> None:
        stop.append(signum)

    def send_all(msgs, obs=()) -> None:
        for e, fr in links:
            # A ground station gets the free-running steps' reports only with the dialect (--gcs-dialect).
            for f in fr.frames(list(msgs) + (list(obs) if fr.dialect_out else [])):
                e.send(f)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        print(f"{kind} sysid {vehicle.sysid} ready on {' '.join(e.url for e in endpoints)}", flush=True)
        tick = 0.05 if vehicle.lockstep else min(0.05, 0.5 / vehicle.steps_per_s)
        socks = {e.fileno(): (e, fr) for e, fr in links}
        while not stop:
            now = time.monotonic()
            events, obs = vehicle.advance(now)
            send_all(events, obs)
            for e, fr in links:
                for f in fr.telemetry(now):
                    e.send(f)
            wake = min(fr.streams.wake() for _, fr in links) - time.monotonic()
            try:
                ready, _, _ = select.select(list(socks), [], [], min(tick, max(0.0, wake)))
            except InterruptedError:
                continue
            for fd in ready:
                e, fr = socks[fd]
                while (got := e.recv()) is not None:
                    data, addr = got
                    accepted = fr.decoder.accepted
                    replies = fr.handle(data, time.monotonic())
                    if fr.decoder.accepted > accepted:  # a peer only once a frame passed every check
                        e.add_peer(addr)
                    # Saved before answering: what a companion has seen is in the checkpoint.
                    if persist is not None:
                        send_all(persist.after_input(bool(endpoints[0].peers)))
                    for m in replies:  # in order: an ACK before the message it announces
                        if m.get_type() in BROADCAST_TYPES:
                            send_all([m])
                        else:
                            for f in fr.frames([m]):
                                e.send_to(f, addr)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    # What a hostile or keyless peer tried: frames dropped per reason, commands refused.
    print(f"{kind} sysid {vehicle.sysid} counters {json.dumps(_counters(distinct), sort_keys=True)}", flush=True)
    print(f"{kind} sysid {vehicle.sysid} stopped", flush=True)
    return 0


# -- checkpoints (protocol/checkpoint.py): a killed vehicle restarts where it was ------------

def vehicle_state(v) -> dict:
    """:meth:`SimVehicle.state` (the name the checkpoint code used first)."""
    return v.state()


def restore_vehicle(v, st: dict, now: float) -> None:
    """:meth:`SimVehicle.restore` (the name the checkpoint code used first)."""
    v.restore(st, now)


class _Persist:
    """A vehicle's checkpoint: saved whenever handling input changed its state; on a restart,
    loaded, and a STATUSTEXT saying so sent once a peer has been heard."""

    def __init__(self, vehicle, checkpoint) -> None:
        from protocol.checkpoint import VEHICLE_RESUMED_TEXT

        self.vehicle, self.checkpoint = vehicle, checkpoint
        self.announce: list = []
        if checkpoint.resume and (st := checkpoint.load()) is not None:
            vehicle.restore(st, time.monotonic())
            text = f"{VEHICLE_RESUMED_TEXT} at step {vehicle.last_step}"
            self.announce = [vehicle.d.MAVLink_statustext_message(6, text.encode("ascii"))]  # MAV_SEVERITY_INFO
            print(f"{vehicle.kind} sysid {vehicle.sysid} resumed from {checkpoint.path} "
                  f"(step {vehicle.last_step}, cell {vehicle.pos})", flush=True)
        self.last = vehicle.state()

    def after_input(self, companion_heard: bool) -> list:
        """Save the state if it changed; the messages to announce (once a companion has been heard)."""
        st = self.vehicle.state()
        if st != self.last:
            self.checkpoint.save(st)
            self.last = st
        if not companion_heard:
            return []
        out, self.announce = self.announce, []
        return out


def vehicle_checkpoint(vehicle, name: str) -> _Persist | None:
    """The vehicle's checkpoint ``name`` (uav, ugvK) in the run's state directory, if it has one."""
    from protocol.checkpoint import Checkpoint

    ck = Checkpoint.from_env(name)
    return None if ck is None else _Persist(vehicle, ck)
