"""One in-process run through the real frames: the transport, the recorder, result.json.

The adapter around :func:`services.core.simulator.run_simulation`: it owns the
wall clock (``wall_s``), the files and the bus transport, so the core owns none.
"""
from __future__ import annotations

import time
from pathlib import Path

from services.core.scenario import FRAMEWORKS, Scenario, scenario_b0
from services.core.simulator import RunResult, run_simulation


def write_result(res: RunResult, out: Path) -> Path:
    from services.runtime.results import save_run

    return save_run(res, out)


def make_transport(sc: Scenario, framework: str, budget: int | None, team, run_id: str = "run", *, on_reject=None,
                   counting: bool = False):
    """The in-process bus transport: real MAVLink 2 frames through a budget gate.

    ``counting``: the sweep's fast path on perfect links — map cells encoded and
    metered by the same codec and gate, values handed over without decoding.
    """
    from protocol.cells import CellCodec, cell_bits
    from protocol.transport import BusTransport, CountingTransport

    occ_bits, coord_bits, _ = cell_bits(sc.width, sc.height, sc.params.phi_max)
    codec = CellCodec(occ_bits, coord_bits, scenario_b0(sc))
    policy = FRAMEWORKS[framework][0]
    budget_bits = budget * codec.b0 if policy == "milp" else None
    if counting and (sc.links is None or sc.links.perfect):
        return CountingTransport(run_id, list(range(1, len(team.seekers) + 1)), codec, (sc.width, sc.height),
                                 budget_bits=budget_bits, period_steps=sc.params.T)
    return BusTransport(run_id, list(range(1, len(team.seekers) + 1)), codec, (sc.width, sc.height),
                        budget_bits=budget_bits, period_steps=sc.params.T, on_reject=on_reject,
                        signing=signing_config(), links=sc.links)


def signing_config(key_file: str | None = None):
    """MAVLink 2 signing for every bus link when a key is configured ($FLYSEND_SIGNING_KEY or a key file).

    The signing timestamp follows a counter, not the wall clock: runs stay
    reproducible, and each link's timestamps still only grow.
    """
    import itertools
    import os

    from protocol.signing import SigningConfig, load_signing_key

    key = load_signing_key(os.environ, key_file)
    if key is None:
        return None
    ticks = itertools.count(1)
    return SigningConfig(key, 0, lambda: next(ticks))


def run_metadata(sc: Scenario, framework: str, budget: int | None, trial, run_id: str) -> dict:
    policy = FRAMEWORKS[framework][0]
    b0 = scenario_b0(sc)
    return {"b0_bits": b0, "budget_bits": budget * b0 if policy == "milp" else None,
            "budget_cells": budget if policy == "milp" else None, "period_steps": sc.params.T,
            "map": sc.name, "framework": framework, "run_id": run_id, "trial": trial,
            "width": sc.width, "height": sc.height, "version": flysend_version(),
            "map_offset": f"{sc.map_offset[0]},{sc.map_offset[1]}"}


def flysend_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("flysend")
    except PackageNotFoundError:
        return "unknown"


def run_one(sc: Scenario, framework: str, budget: int, team, trial, out: Path | None, *,
            wire_log: bool = True, fast: bool = False, live=None) -> RunResult:
    """One in-process run through the real frames; writes result.json (and wire.mcap) to ``out``.

    ``live``: a sink that also gets every wire-log channel and message (``services.runtime.live``).
    """
    from services.runtime.recording import WireRecorder

    t0 = time.perf_counter()  # wall time is measured here, at the adapter, never in the algorithms
    start_unix_ns = time.time_ns()  # the run's wall-clock start: dates the log (tlog export, live view)
    run_id = "run"
    recorder = None
    if out is not None and wire_log:
        out.mkdir(parents=True, exist_ok=True)
        holder: list = []
        transport = make_transport(sc, framework, budget, team, run_id,
                                   on_reject=lambda *a: holder[0].on_reject(*a) if holder else None)
        if live is not None:
            live.start_unix_ns = start_unix_ns
            live.begin_run()
        signing = signing_config()
        recorder = WireRecorder(out / "wire.mcap", run_metadata(sc, framework, budget, trial, run_id), transport,
                                sc=sc, team=team, run_id=run_id, start_unix_ns=start_unix_ns, live=live,
                                signing_key=None if signing is None else signing.key)
        holder.append(recorder)
    else:
        transport = make_transport(sc, framework, budget, team, run_id, counting=fast)
    try:
        res = run_simulation(sc, framework, budget, team=team, trial=trial, transport=transport, recorder=recorder)
    finally:
        if recorder is not None:
            recorder.close()
    st = transport.stats()
    res.wire_bytes = sum(v for k, v in st["wire_bytes_by_key"].items() if k.endswith("/cells"))
    counted_only = type(transport).__name__ == "CountingTransport"
    # The fast path meters only the map-cell frames: say so rather than under-count.
    res.extra["wire_bytes_total"] = None if counted_only else st["wire_bytes"]
    res.extra["frames"] = None if counted_only else st["frames"]
    res.extra["max_bits_per_period"] = st["max_bits_per_period"]
    res.extra["budget_refused"] = st["refused"]
    res.extra["rejections"] = st["rejections"]
    if sc.links is not None and not sc.links.perfect:
        res.extra["link"]["models"] = sc.links.to_json()
    if st["cells_sent"] != res.cells_sent:
        raise RuntimeError(f"bus counted {st['cells_sent']} cells, supporter {res.cells_sent}")
    res.wall_s = round(time.perf_counter() - t0, 4)
    if out is not None:
        write_result(res, out)
    return res
