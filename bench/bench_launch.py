"""Benchmark of `flysend launch` against `flysend run` on the same trial (not a test).

For each repetition it runs, one after the other, the whole ``flysend run`` and the whole
``flysend launch`` process with the same ``--config/--framework/--budget-cells/--trial`` and
measures:

* whole-process wall time of each command and the CPU time (user + system) of it and every
  process it started (``RUSAGE_CHILDREN``), and their ratio (the issue's bar: launch <= 3x run);
* launch start-up: from starting ``flysend launch`` to the clock's tick 0 (the launcher and its
  fork server importing, nine processes forked, joining the bus and their vehicles, READY to the
  clock): the time of the clock's ``result:`` line less result.json's ``wall_s`` (tick 0 to the
  last report);
* CPU per process of the launch (result.json's ``process_cpu_s``, from the fork server's
  ``wait4``), and what is left for the launcher and its fork server;
* per-step lockstep cost: launch's ``wall_s`` (tick 0 to the last report, result.json) over its
  steps, against run's ``wall_s`` (the in-process simulation, same algorithms and frames) over
  its steps; the difference is what the processes, the bus and the MAVLink links add per step,
  beside a Zenoh round trip measured right before (``bench_bus``'s warm ping-pong between two
  processes, 64-byte frames). A lockstep step is ~10 hops between ~10 processes, each of which
  must be woken up: on a busy machine every hop also waits for a core.

The machine is shared: the 1-minute load average before each repetition is recorded, and the
medians over ``--repeat`` repetitions are reported.

Run: ``.venv/bin/python bench/bench_launch.py --repeat 3 --out out/bench/launch.json``.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))  # bench_bus


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _timed(argv: list[str], marker: str | None = None) -> dict:
    """Run ``argv`` to its end; wall and CPU time, and when a stdout line containing ``marker`` came."""
    cpu0, t0 = _cpu(), time.perf_counter()
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    seen_at, tail = None, []
    for line in proc.stdout:
        if marker is not None and seen_at is None and marker in line:
            seen_at = time.perf_counter() - t0
        tail = (tail + [line])[-20:]
    rc = proc.wait()
    wall, cpu = time.perf_counter() - t0, _cpu() - cpu0
    if rc != 0:
        raise SystemExit(f"{' '.join(argv[:4])} ... exited {rc}:\n{''.join(tail)}")
    return {"wall_s": round(wall, 3), "cpu_s": round(cpu, 3), "marker_s": None if seen_at is None else round(seen_at, 3)}


def once(args: argparse.Namespace, tmp: Path, i: int) -> dict:
    flysend = [sys.executable, "-m", "services.commands.cli"]
    scen = ["--config", args.config, "--framework", args.framework, "--budget-cells", str(args.budget_cells)]
    if args.trial is not None:
        scen += ["--trial", str(args.trial)]
    load = os.getloadavg()[0]
    from bench_bus import bench_topology

    rtt = bench_topology("peer", [64], 1000, 500)[0]["rtt_median_ms"]
    run = _timed(flysend + ["run", *scen, "--out", str(tmp / f"run{i}")])
    launch = _timed(flysend + ["launch", *scen, "--out", str(tmp / f"launch{i}")], "[clock] result:")
    r = json.loads((tmp / f"run{i}" / "result.json").read_text())
    lres = json.loads((tmp / f"launch{i}" / "result.json").read_text())
    if (r["total_cost"], r["steps"], r["cells_sent"]) != (lres["total_cost"], lres["steps"], lres["cells_sent"]):
        raise SystemExit(f"launch and run disagree: {lres['total_cost']} vs {r['total_cost']}")
    steps = lres["steps"] + 1  # ticks 0..steps
    run_step = 1000 * r["wall_s"] / steps
    launch_step = 1000 * lres["wall_s"] / steps
    procs = lres.get("process_cpu_s", {})
    return {
        "load_1min": round(load, 2), "steps": lres["steps"],
        "run_wall_s": run["wall_s"], "run_cpu_s": run["cpu_s"], "run_sim_s": r["wall_s"],
        "launch_wall_s": launch["wall_s"], "launch_cpu_s": launch["cpu_s"],
        "wall_ratio": round(launch["wall_s"] / run["wall_s"], 2), "cpu_ratio": round(launch["cpu_s"] / run["cpu_s"], 2),
        "start_to_step0_s": None if launch["marker_s"] is None else round(launch["marker_s"] - lres["wall_s"], 3),
        "ready_wait_s": lres.get("ready_s"),
        "process_cpu_s": procs, "launcher_cpu_s": round(launch["cpu_s"] - sum(procs.values()), 3),
        "lockstep_s": lres["wall_s"], "run_step_ms": round(run_step, 2), "launch_step_ms": round(launch_step, 2),
        "overhead_step_ms": round(launch_step - run_step, 2), "zenoh_rtt_ms": round(rtt, 3),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="configs/terrain32.yaml")
    ap.add_argument("--framework", default="milp1")
    ap.add_argument("--budget-cells", type=int, default=27)
    ap.add_argument("--trial", type=int, default=None)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", default=None, help="write the JSON here too")
    args = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-launch-") as tmp:
        for i in range(args.repeat):
            rows.append(once(args, Path(tmp), i))
            print(json.dumps(rows[-1]), flush=True)
    med = {k: statistics.median(r[k] for r in rows) for k in rows[0]
           if k != "process_cpu_s" and all(r[k] is not None for r in rows)}
    med["process_cpu_s"] = {name: statistics.median(r["process_cpu_s"].get(name, 0.0) for r in rows)
                            for name in rows[0]["process_cpu_s"]}
    doc = {"config": args.config, "framework": args.framework, "budget_cells": args.budget_cells, "trial": args.trial,
           "python": platform.python_version(), "cpus": os.cpu_count(), "repeat": args.repeat,
           "median": med, "runs": rows}
    print(f"median of {args.repeat}: run {med['run_wall_s']:.2f} s, launch {med['launch_wall_s']:.2f} s "
          f"(x{med['wall_ratio']:.2f} wall, x{med['cpu_ratio']:.2f} CPU); launch start to step 0 "
          f"{med.get('start_to_step0_s', float('nan')):.2f} s; per step: run {med['run_step_ms']:.1f} ms, "
          f"launch {med['launch_step_ms']:.1f} ms (+{med['overhead_step_ms']:.1f} ms; a warm Zenoh round trip "
          f"{med['zenoh_rtt_ms']:.2f} ms); CPU: launcher + fork server {med['launcher_cpu_s']:.2f} s, "
          + ", ".join(f"{k} {v:.2f}" for k, v in med["process_cpu_s"].items())
          + f" s; load {med['load_1min']:.1f} on {os.cpu_count()} CPUs")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(doc, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
