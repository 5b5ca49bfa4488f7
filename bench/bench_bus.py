"""Benchmark of the Zenoh bus between two processes on loopback (not a test).

For each topology (peer-to-peer; two clients through a router process) and
payload size it measures:

* one-way throughput: the parent publishes ``--frames`` frames on a cells key
  (RELIABLE, congestion control BLOCK, as map data is sent); the child counts
  them and answers on the ack key once all have arrived. frames/s = N / (time
  from the first publish to the answer).
* round-trip latency: ``--pings`` frames, one at a time, echoed by the child
  (vehicle tx -> vehicle rx); median and p99 of the round trip.

Run: ``.venv/bin/python bench/bench_bus.py --out out/bench/bus.json``.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import sys
import threading
import time
from pathlib import Path

import numpy as np

from protocol import keys
from protocol.bus import BusClosed
from protocol.zenoh_bus import ZenohBus
from protocol.zenoh_config import ZenohEndpoint, free_tcp_port

RUN = "bench"
STOP = b"stop"
TIMEOUT = 60.0


def _router(port: int, ready, stop) -> None:
    with ZenohBus(ZenohEndpoint.router(port)):
        ready.set()
        stop.wait()


def _child(endpoint: ZenohEndpoint, batch: int) -> None:
    """Counts cells frames (answers every ``batch``) and echoes vehicle tx frames."""
    with ZenohBus(endpoint) as bus:
        ack, rx = keys.ack_key(RUN, 0), keys.vehicle_rx_key(RUN, 0)
        bus.wait_for_subscribers(ack, timeout=TIMEOUT)
        bus.wait_for_subscribers(rx, timeout=TIMEOUT)
        cells = bus.subscribe(keys.cells_key(RUN, 0))
        pings = bus.subscribe(keys.vehicle_tx_key(RUN, 0))

        def sink() -> None:
            n = 0
            while True:
                try:
                    cells.get()
                except BusClosed:
                    return
                n += 1
                if n % batch == 0:
                    bus.publish(ack, n.to_bytes(8, "big"))

        threading.Thread(target=sink, daemon=True).start()
        while True:
            _, frame = pings.get()
            if frame == STOP:
                break
            bus.publish(rx, frame)


def _measure(bus: ZenohBus, payload: int, frames: int, pings: int, acks, pongs) -> dict:
    cells, tx = keys.cells_key(RUN, 0), keys.vehicle_tx_key(RUN, 0)
    bus.wait_for_subscribers(cells, timeout=TIMEOUT)
    bus.wait_for_subscribers(tx, timeout=TIMEOUT)
    body = bytes(range(256)) * 2
    rates = []
    for _ in range(3):
        t0 = time.perf_counter_ns()
        for i in range(frames):
            bus.publish(cells, i.to_bytes(4, "big") + body[: payload - 4])
        acks.get(timeout=TIMEOUT)
        rates.append(frames / ((time.perf_counter_ns() - t0) / 1e9))
    rtts = []
    for i in range(pings + 200):
        frame = i.to_bytes(4, "big") + body[: payload - 4]
        t0 = time.perf_counter_ns()
        bus.publish(tx, frame)
        _, got = pongs.get(timeout=TIMEOUT)
        dt = time.perf_counter_ns() - t0
        if got != frame:
            raise RuntimeError("echo returned a different frame")
        if i >= 200:  # the first ones warm up the path
            rtts.append(dt / 1e6)
    rate = float(np.median(rates))
    return {
        "payload_bytes": payload,
        "frames": frames,
        "frames_per_s": rate,
        "mbit_per_s": rate * payload * 8 / 1e6,
        "pings": pings,
        "rtt_median_ms": float(np.median(rtts)),
        "rtt_p99_ms": float(np.percentile(rtts, 99)),
    }


def bench_topology(topology: str, payloads: list[int], frames: int, pings: int) -> list[dict]:
    ctx = mp.get_context("spawn")
    port = free_tcp_port()
    router = stop = None
    if topology == "router":
        ready, stop = ctx.Event(), ctx.Event()
        router = ctx.Process(target=_router, args=(port, ready, stop), daemon=True)
        router.start()
        if not ready.wait(TIMEOUT):
            raise RuntimeError("router process did not start")
        mine, theirs = ZenohEndpoint.client(port), ZenohEndpoint.client(port)
    else:
        mine, theirs = ZenohEndpoint.peer_listening(port), ZenohEndpoint.peer_connecting(port)
    results = []
    try:
        with ZenohBus(mine) as bus:
            acks = bus.subscribe(keys.ack_key(RUN, 0))
            pongs = bus.subscribe(keys.vehicle_rx_key(RUN, 0))
            child = ctx.Process(target=_child, args=(theirs, frames), daemon=True)
            child.start()
            try:
                for payload in payloads:
                    results.append({"topology": topology, **_measure(bus, payload, frames, pings, acks, pongs)})
            finally:
                bus.publish(keys.vehicle_tx_key(RUN, 0), STOP)
                child.join(TIMEOUT)
                if child.is_alive():
                    child.terminate()
    finally:
        if router is not None:
            stop.set()
            router.join(TIMEOUT)
    return results


def run(payloads=(64, 255), frames: int = 10_000, pings: int = 2000, topologies=("peer", "router")) -> dict:
    """Every measurement, plus what machine it ran on."""
    from importlib.metadata import version

    results = [r for t in topologies for r in bench_topology(t, list(payloads), frames, pings)]
    return {
        "machine": {
            "python": platform.python_version(),
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "eclipse-zenoh": version("eclipse-zenoh"),
        },
        "results": results,
    }


def table(report: dict) -> str:
    lines = [
        f"{'topology':<9} {'payload':>7} {'frames/s':>11} {'Mbit/s':>8} {'rtt median':>11} {'rtt p99':>9}",
    ]
    for r in report["results"]:
        lines.append(
            f"{r['topology']:<9} {r['payload_bytes']:>6}B {r['frames_per_s']:>11,.0f} {r['mbit_per_s']:>8.1f} "
            f"{r['rtt_median_ms']:>8.3f} ms {r['rtt_p99_ms']:>6.3f} ms"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, help="write the results as JSON here")
    p.add_argument("--frames", type=int, default=10_000, help="frames per throughput burst (default 10000)")
    p.add_argument("--pings", type=int, default=2000, help="timed round trips (default 2000)")
    p.add_argument("--payload", type=int, action="append", help="payload bytes, 4..280 (default 64 and 255)")
    p.add_argument("--topology", choices=("peer", "router"), action="append", help="default: both")
    a = p.parse_args(argv)
    payloads = a.payload or [64, 255]
    if any(not 4 <= n <= 280 for n in payloads):
        p.error("--payload must be 4..280 bytes (MAVLink 2 frames are at most 280)")
    report = run(payloads, a.frames, a.pings, a.topology or ("peer", "router"))
    print(table(report))
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(report, indent=2) + "\n")
        print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
