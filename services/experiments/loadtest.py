"""``flysend bench-load``: a load and soak benchmark of the bridge.

A 128×128 terrain and 20 seekers (by default) over the Zenoh bus: every agent
service has its own Zenoh session on loopback and its own simulated vehicle
speaking real MAVLink 2 frames (in-process links), the clock ticks them in
lockstep, then free-running at ``--rate`` Hz. Runs follow each other (a new
random team each) until ``--minutes`` have passed, and the process's resident
memory is sampled after every run, so a leak shows as a slope.

It reports, per mode: runs, steps, step time (lockstep: how long a step takes;
free-running: the jitter of the ticks against their schedule, and overruns),
missed steps (a step some agent did not report — 0 expected), and memory
(RSS after each run, once garbage is collected and free pages returned: first, after
the warm-up, last, max, and the slope per run after the warm-up). Not part of CI;
``tests/test_load.py`` runs short versions (and docs/security.md's soak).
"""
from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import yaml


def rss_mb() -> float:
    """Resident set size of this process, MB (Linux /proc)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def settled_rss_mb() -> float:
    """RSS once Python's garbage is collected and glibc has returned its free pages (``malloc_trim``).

    What is left is memory something still holds: a soak compares these, so that the
    allocator's free lists (which come and go with the load) do not read as a leak."""
    import ctypes
    import gc

    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc: the raw RSS
        pass
    return rss_mb()


def make_world(out: Path, size: int, seekers: int, n_h: int, seed: int) -> Path:
    """A size×size terrain (the generator of configs/maps) and a config with ``seekers`` seekers."""
    from sim_vehicles.mapio import GridMap, save_map
    from sim_vehicles.teams import random_team, team_to_external
    from sim_vehicles.worldgen import terrain

    out.mkdir(parents=True, exist_ok=True)
    occ = terrain(seed, size=size)
    save_map(GridMap(occ, 1.0, (0.0, 0.0, 0.0), f"terrain{size}"), out / f"terrain{size}.yaml")
    team = team_to_external(random_team(occ, seekers, 0, base_seed=seed))
    cfg = {
        "name": f"load{size}x{seekers}",
        "map": f"terrain{size}.yaml",
        "params": {"n_h": n_h},
        "team": {"supporter": list(team["supporter"]),
                 "seekers": [{"start": list(s["start"]), "goal": list(s["goal"])} for s in team["seekers"]]},
        "sim": {"seed": seed},
    }
    path = out / "load.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return path


def open_buses(n_agents: int, *, reuse_token_ids: bool = True) -> list:
    """One Zenoh session for the clock (listening) and one per agent, meshed by gossip on loopback.

    Opened once for the whole soak, as long-running agents would: the runs
    use fresh run ids (key prefixes) on the same sessions.
    """
    from protocol.zenoh_bus import ZenohBus
    from protocol.zenoh_config import ZenohEndpoint, free_tcp_port

    port = free_tcp_port()
    buses = [ZenohBus(ZenohEndpoint.peer_listening(port, gossip=True))]
    for _ in range(n_agents):
        buses.append(ZenohBus(ZenohEndpoint(mode="peer", listen=("tcp/127.0.0.1:0",),
                                            connect=(f"tcp/127.0.0.1:{port}",), gossip=True)))
    for b in buses:
        b.reuse_token_ids = reuse_token_ids
    return buses


def run_once(sc, team, trial: int, framework: str, budget: int, rate_hz: float | None, *, max_steps: int | None,
             buses: list, timeout_s: float = 60.0) -> dict:
    """One run: clock, supporter and seekers each on its own Zenoh session, in threads of this process."""
    from dataclasses import replace

    from protocol.ids import agent_sysid
    from services.processes.agents import ClockService, RunSpec, SeekerService, SupporterService
    from sim_vehicles.links import InProcessVehicleLink
    from sim_vehicles.sitl import scenario_cell_frame
    from sim_vehicles.vehicle import SimVehicle
    from sim_vehicles.world import World

    if max_steps is not None:
        sc = replace(sc, sim=replace(sc.sim, max_steps=max_steps))
    # One run id for the whole soak, as a deployed system keeps its keys: Zenoh keeps state for
    # every distinct key a session ever declared (measured: ~17 MB per fresh run id at 64x64 with
    # 8 seekers, ~1 MB per run with a fixed one), which a fresh id per run would show as a leak.
    spec = RunSpec(sc, framework, budget, team, trial, "load")
    p = sc.params
    frame = scenario_cell_frame(sc)
    world = World(sc.occ, p.phi_obs)
    free = iter(buses[1:])

    def peer():
        return next(free)

    def link(agent: int):
        start = team.supporter if agent == 0 else team.seekers[agent - 1][0]
        v = SimVehicle("uav" if agent == 0 else "ugv", agent_sysid(agent), world, start,
                       p.n_h if agent == 0 else p.n_s, frame, phi_max=p.phi_max)
        lk = InProcessVehicleLink(v, timeout_s=timeout_s)
        lk.connect(timeout_s)
        return lk

    clock = ClockService(spec, buses[0], None, timeout_s=timeout_s, wire_log=False, rate_hz=rate_hz,
                         now=time.monotonic, sleep=time.sleep)
    services = [SupporterService(spec, peer(), link(0), timeout_s=timeout_s)]
    services += [SeekerService(spec, sid, peer(), link(sid), timeout_s=timeout_s) for sid in spec.seeker_ids]
    errors: list[BaseException] = []

    def main(svc):
        try:
            svc.run()
        except BaseException as exc:  # noqa: BLE001 - counted as a failure of the run
            errors.append(exc)

    threads = [threading.Thread(target=main, args=(s,), daemon=True) for s in services]
    for t in threads:
        t.start()
    t0 = time.perf_counter()
    try:
        res = clock.run()
    finally:
        for t in threads:
            t.join(timeout_s)
        # The sessions stay; this run's subscriptions and publishers go.
        for s in [svc.inbox for svc in services] + [clock.tap, clock.ep.done_sub, clock.ep.report_sub]:
            s.close()
        from protocol.keys import run_prefix

        for b in buses:
            b.release(run_prefix(spec.run_id) + "/")
    wall = time.perf_counter() - t0
    steps = res.steps
    out = {"trial": trial, "mode": "free-running" if rate_hz else "lockstep", "steps": steps,
           "wall_s": round(wall, 3), "step_ms_mean": round(1000 * wall / max(steps, 1), 2),
           "all_reached": res.all_reached, "missed_steps": len(errors), "errors": [str(e)[:200] for e in errors],
           "rss_mb": round(settled_rss_mb(), 1), "py_objects": len(__import__("gc").get_objects())}
    if "timing" in res.extra:
        out["timing"] = res.extra["timing"]
    return out


def summarize(runs: list[dict], warmup: int | None = None) -> dict:
    """Per mode: runs, steps, missed steps, step time; memory: RSS after the ``warmup`` first runs
    (default: a quarter of them, at least one) against the last, and the slope in between."""
    rss = [r["rss_mb"] for r in runs]
    modes = {}
    for mode in ("lockstep", "free-running"):
        rs = [r for r in runs if r["mode"] == mode]
        if not rs:
            continue
        m = {"runs": len(rs), "steps": sum(r["steps"] for r in rs),
             "missed_steps": sum(r["missed_steps"] for r in rs),
             "step_ms_mean": round(float(np.mean([r["step_ms_mean"] for r in rs])), 2)}
        if mode == "free-running":
            m["overruns"] = sum(r["timing"]["overruns"] for r in rs)
            m["jitter_ms_mean"] = round(float(np.mean([r["timing"]["jitter_ms_mean"] for r in rs])), 3)
            m["jitter_ms_p99_max"] = max(r["timing"]["jitter_ms_p99"] for r in rs)
        modes[mode] = m
    mem = {}
    if rss:
        # The first runs warm the allocator, caches, lazy imports and Zenoh's shared-memory pools
        # (measured: ~60 runs of 10 steps at 128x128 with 21 sessions before RSS levels off): judge
        # the growth from the end of the warm-up on (a leak shows as a steady slope).
        w = min(max(1, len(rss) // 4) if warmup is None else warmup, len(rss) - 1) if len(rss) > 1 else 0
        tail = rss[w:]
        slope = float(np.polyfit(range(len(tail)), tail, 1)[0]) if len(tail) > 2 else 0.0
        mem = {"first": rss[0], "warmup_runs": w, "after_warmup": rss[w], "last": rss[-1], "max": max(rss),
               "growth_after_warmup": round(rss[-1] - rss[w], 1), "mb_per_run_after_warmup": round(slope, 3)}
    return {"modes": modes, "rss_mb": mem}


def _soak(args, sc, out: Path, buses, modes, deadline) -> int:
    from services.runtime.config import trial_team

    runs: list[dict] = []
    trial = 0
    while True:
        team = sc.team if trial == 0 else trial_team(sc, trial)
        for rate in modes:
            r = run_once(sc, team, trial, args.framework, args.budget_cells, rate, max_steps=args.max_steps,
                         buses=buses)
            runs.append(r)
            extra = (f", jitter mean {r['timing']['jitter_ms_mean']} ms, {r['timing']['overruns']} overruns"
                     if "timing" in r else "")
            print(f"run {len(runs)} ({r['mode']}, trial {trial}): {r['steps']} steps in {r['wall_s']} s "
                  f"({r['step_ms_mean']} ms/step){extra}, missed {r['missed_steps']}, RSS {r['rss_mb']} MB",
                  flush=True)
        trial += 1
        if (trial >= args.runs) if args.runs else (time.monotonic() >= deadline):
            break
    summary = {"size": args.size, "seekers": args.seekers, "framework": args.framework,
               "budget_cells": args.budget_cells, "rate_hz": args.rate, "minutes": args.minutes,
               **summarize(runs, args.warmup), "runs": runs}
    out.mkdir(parents=True, exist_ok=True)
    (out / "load.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps({k: v for k, v in summary.items() if k != "runs"}, indent=2))
    print(f"results: {out / 'load.json'}")
    return 0 if all(m["missed_steps"] == 0 for m in summary["modes"].values()) else 1
