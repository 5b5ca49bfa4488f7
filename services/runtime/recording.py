"""Recording a run to the MCAP wire log: every bus frame, plus Foxglove views and vehicle telemetry.

An adapter (it writes a file), kept out of the algorithms: the simulator calls
:meth:`WireRecorder.end_step` after each step with the agents, and the recorder
writes the frames the transport saw during the step, each agent's map as a
``foxglove.Grid`` and positions/paths as a ``foxglove.SceneUpdate``, then
flushes, so a killed run loses at most its last step.

The in-process run has no vehicle processes, so :class:`VehicleTelemetry` gives it the
traffic a launch's vehicles send (HEARTBEAT, GLOBAL_POSITION_INT, LOCAL_POSITION_NED on
``vehicle/<sysid>/rx``), packed by the same simulated autopilot code: both kinds of run
export the same kind of tlog. The clock of a launch sees only the bus, so
:class:`BusViews` rebuilds the same map and scene channels from the frames (sensor
patches, map cells).

The wall clock is read by the callers (the run's start, ``start_unix_ns`` in the
metadata); nothing here reads it.
"""
from __future__ import annotations

from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from protocol.wirelog import WireLogWriter

STEP_NS = 1_000_000_000
"""Simulated time of one step on the log's clock (1 s, the paper's T = 1)."""

COLOURS = [(0.0, 0.0, 1.0, 1.0), (0.13, 0.7, 0.67, 1.0), (0.58, 0.0, 0.83, 1.0), (1.0, 0.55, 0.0, 1.0),
           (0.86, 0.08, 0.24, 1.0), (0.5, 0.5, 0.0, 1.0)]
SUPPORTER_COLOUR = (1.0, 0.0, 0.0, 1.0)
SUPPORTER_TRAIL = 50
"""Cells of the supporter's path the scene shows (its path is long and periodic)."""


def wall_metadata(start_unix_ns: int | None) -> dict:
    """The metadata of the run's wall-clock start (``start_unix_ns``, ``start_utc``); {} when None."""
    if start_unix_ns is None:
        return {}
    utc = datetime.fromtimestamp(start_unix_ns / 1e9, tz=timezone.utc).isoformat(timespec="milliseconds")
    return {"start_unix_ns": int(start_unix_ns), "start_utc": utc}


def log_views(w: WireLogWriter, t: int, step: int, supporter_map, seeker_maps: dict, positions: dict,
              paths: dict) -> None:
    """The map channels (``/map/supporter``, ``/map/seeker/K``) and the ``/scene`` of one step."""
    if supporter_map is not None:
        w.log_grid("/map/supporter", supporter_map, log_time_ns=t, step=step)
    for sid, occ in seeker_maps.items():
        w.log_grid(f"/map/seeker/{sid}", occ, log_time_ns=t, step=step)
    colors = {name: (SUPPORTER_COLOUR if name == "supporter" else COLOURS[(int(name[6:]) - 1) % len(COLOURS)])
              for name in positions}
    w.log_scene("/scene", log_time_ns=t, step=step, positions=positions, paths=paths, colors=colors)


class VehicleTelemetry:
    """What each agent's vehicle would stream: HEARTBEAT and positions, from the agents' cells.

    One :class:`sim_vehicles.vehicle.SimVehicle` per agent (armed, in the scenario's cell
    frame) packs the messages, so they are the bytes a launch's vehicles send.
    """

    def __init__(self, sc, agents: dict[int, tuple[int, int]], run_id: str, signing_key: bytes | None = None) -> None:
        from protocol import keys
        from protocol.ids import agent_sysid
        from sim_vehicles.sitl import scenario_cell_frame
        from sim_vehicles.vehicle import SimVehicle, VehicleFramer
        from sim_vehicles.world import World

        p = sc.params
        world = World(sc.occ, p.phi_obs)
        frame = scenario_cell_frame(sc)
        self._vehicles = {}
        for agent, start in agents.items():
            kind = "uav" if agent == 0 else "ugv"
            v = SimVehicle(kind, agent_sysid(agent), world, start, p.n_h if agent == 0 else p.n_s, frame,
                           agent=agent, phi_max=p.phi_max)
            v.armed = True
            framer = VehicleFramer(v, signing_key=signing_key)  # signed as the launch's vehicles are, given a key
            self._vehicles[agent] = (v, framer, keys.vehicle_rx_key(run_id, agent_sysid(agent)))

    def frames(self, step: int, positions: dict[int, tuple[int, int]]) -> list[tuple[str, bytes]]:
        now = float(step)  # the vehicles' boot clock: simulated seconds
        out = []
        for agent, pos in positions.items():
            v, framer, key = self._vehicles[agent]
            v.pos = (int(pos[0]), int(pos[1]))
            for msg in (v.heartbeat(), v.global_position(now), v.local_position(now)):
                out.append((key, framer.pack(msg)))
        return out


class WireRecorder:
    """The in-process run's recorder (``services.runtime.runs.run_one``)."""

    def __init__(self, path: str | Path, metadata: dict, transport, *, grids: bool = True, sc=None, team=None,
                 run_id: str = "run", start_unix_ns: int | None = None, live=None,
                 signing_key: bytes | None = None) -> None:
        self.writer = WireLogWriter(path, metadata={**metadata, **wall_metadata(start_unix_ns)}, live=live)
        self.transport = transport
        self.grids = grids
        self._step = 0
        self.telemetry = None
        if sc is not None and team is not None:
            agents = {k: s for k, (s, _g) in enumerate(team.seekers, 1)}
            if metadata.get("framework") != "ui":  # UI runs no supporter
                agents[0] = team.supporter
            self.telemetry = VehicleTelemetry(sc, dict(sorted(agents.items())), run_id, signing_key)

    def on_reject(self, key: str, reason: str, frame: bytes) -> None:
        self.writer.log_rejection(key, reason, frame, self._step * STEP_NS, self._step)

    def end_step(self, step: int, supporter, seekers) -> None:
        self._step = step
        t = step * STEP_NS
        w = self.writer
        for key, frame in self.transport.recorded():
            w.log_frame(key, frame, t, step)
        if self.telemetry is not None:
            positions = {s.sid: s.pos for s in seekers}
            if supporter is not None:
                positions[0] = supporter.pos
            for key, frame in self.telemetry.frames(step, positions):
                w.log_frame(key, frame, t, step)
        if self.grids:
            sup_map = None if supporter is None else np.where(supporter.known, supporter.occ, -1)
            seeker_maps = {s.sid: np.where(s.known, s.belief, -1) for s in seekers}
            positions = {f"seeker{s.sid}": s.pos for s in seekers}
            paths = {f"seeker{s.sid}": s.trajectory for s in seekers}
            if supporter is not None:
                positions["supporter"] = supporter.pos
                paths["supporter"] = supporter.trajectory[-SUPPORTER_TRAIL:]
            log_views(w, t, step, sup_map, seeker_maps, positions, paths)
        w.end_step(step)

    def close(self) -> None:
        self.writer.close()


class BusViews:
    """The map and scene channels of a run rebuilt from its bus frames (the clock of a launch).

    An agent's map is what its sensor patches (``FLYSEND_SENSOR_PATCH`` on its vehicle's
    ``rx`` key) showed it, plus for a seeker the map cells sent to it; its position is the
    centre of its newest sensor window (the window is n x n around the vehicle, clipped at
    the map's edges).
    """

    def __init__(self, sc, seeker_ids: list[int], supporter: bool, cell_codec) -> None:
        from protocol.codec import Decoder
        from protocol.dialect import flysend

        self.shape = sc.occ.shape
        self.n = {0: sc.params.n_h, **{k: sc.params.n_s for k in seeker_ids}}
        self.agents = ([0] if supporter else []) + list(seeker_ids)
        self.occ = {a: np.full(self.shape, -1, dtype=np.int16) for a in self.agents}
        self.pos: dict[int, tuple[int, int]] = {}
        self.paths: dict[int, list[tuple[int, int]]] = {a: [] for a in self.agents}
        self._decoders: dict[str, Decoder] = {}
        self.cells_sent = 0
        """Map cells sent to the seekers so far (every map-cells message counted once)."""
        self._new = lambda: Decoder(flysend, cell_codec=cell_codec, map_size=(sc.width, sc.height),
                                    phi_max=sc.params.phi_max)

    def _centre(self, agent: int, x0: int, width: int, size: int) -> int:
        n = self.n.get(agent, width)
        if width >= n or x0 > 0:
            return x0 + n // 2
        return x0 + width - 1 - n // 2  # clipped at the lower edge

    def feed(self, key: str, frame: bytes) -> None:
        from protocol import keys
        from protocol.messages import MapCells, SensorPatch

        try:
            kind, ident = keys.parse_key(key)
        except ValueError:
            return
        if kind not in ("rx", "cells"):
            return
        dec = self._decoders.get(key)
        if dec is None:
            dec = self._decoders[key] = self._new()
        h, w = self.shape
        for v in dec.feed(frame):
            if isinstance(v, SensorPatch) and v.agent in self.occ:
                occ = self.occ[v.agent]
                vals = np.asarray(v.values, dtype=np.int16).reshape(v.height, v.width)
                occ[v.y0:v.y0 + v.height, v.x0:v.x0 + v.width] = vals
                cell = (min(self._centre(v.agent, v.x0, v.width, w), w - 1),
                        min(self._centre(v.agent, v.y0, v.height, h), h - 1))
                if self.pos.get(v.agent) != cell or not self.paths[v.agent]:
                    self.paths[v.agent].append(cell)
                self.pos[v.agent] = cell
            elif isinstance(v, MapCells) and v.seeker in self.occ:
                self.cells_sent += len(v.cells)
                occ = self.occ[v.seeker]
                for o, x, y in v.cells:
                    occ[y, x] = o

    def log(self, w: WireLogWriter, step: int) -> None:
        t = step * STEP_NS
        sup = self.occ.get(0)
        seeker_maps = {a: self.occ[a] for a in self.agents if a != 0}
        name = lambda a: "supporter" if a == 0 else f"seeker{a}"  # noqa: E731
        positions = {name(a): p for a, p in self.pos.items()}
        paths = {name(a): (self.paths[a][-SUPPORTER_TRAIL:] if a == 0 else self.paths[a])
                 for a in self.pos}
        log_views(w, t, step, sup, seeker_maps, positions, paths)
