"""Recording a run to the MCAP wire log: every bus frame, plus Foxglove views.

An adapter (it writes a file), kept out of the algorithms: the simulator calls
:meth:`WireRecorder.end_step` after each step with the agents, and the recorder
writes the frames the transport saw during the step, each agent's map as a
``foxglove.Grid`` and positions/paths as a ``foxglove.SceneUpdate``, then
flushes, so a killed run loses at most its last step.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from protocol.wirelog import WireLogWriter

STEP_NS = 1_000_000_000
"""Simulated time of one step on the log's clock (1 s, the paper's T = 1)."""

COLOURS = [(0.0, 0.0, 1.0, 1.0), (0.13, 0.7, 0.67, 1.0), (0.58, 0.0, 0.83, 1.0), (1.0, 0.55, 0.0, 1.0),
           (0.86, 0.08, 0.24, 1.0), (0.5, 0.5, 0.0, 1.0)]


class WireRecorder:
    def __init__(self, path: str | Path, metadata: dict, transport, *, grids: bool = True) -> None:
        self.writer = WireLogWriter(path, metadata=metadata)
        self.transport = transport
        self.grids = grids
        self._step = 0

    def on_reject(self, key: str, reason: str, frame: bytes) -> None:
        self.writer.log_rejection(key, reason, frame, self._step * STEP_NS, self._step)

    def end_step(self, step: int, supporter, seekers) -> None:
        self._step = step
        t = step * STEP_NS
        w = self.writer
        for key, frame in self.transport.recorded():
            w.log_frame(key, frame, t, step)
        if self.grids:
            if supporter is not None:
                w.log_grid("/map/supporter", np.where(supporter.known, supporter.occ, -1), log_time_ns=t, step=step)
            for s in seekers:
                w.log_grid(f"/map/seeker/{s.sid}", np.where(s.known, s.belief, -1), log_time_ns=t, step=step)
            positions = {f"seeker{s.sid}": s.pos for s in seekers}
            paths = {f"seeker{s.sid}": s.trajectory for s in seekers}
            colors = {f"seeker{s.sid}": COLOURS[(s.sid - 1) % len(COLOURS)] for s in seekers}
            if supporter is not None:
                positions["supporter"] = supporter.pos
                paths["supporter"] = supporter.trajectory[-50:]
                colors["supporter"] = (1.0, 0.0, 0.0, 1.0)
            w.log_scene("/scene", log_time_ns=t, step=step, positions=positions, paths=paths, colors=colors)
        w.end_step(step)

    def close(self) -> None:
        self.writer.close()
