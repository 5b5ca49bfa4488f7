"""Speed of the supporter's per-step computation: VoI chain (eqs. 12-14) and MILP (eq. 15).

A plain script, not a test:  .venv/bin/python bench/bench_voi_alloc.py [--quick]
Prints allocate_bandwidth calls/s for r = 3 and r = 20, and the per-step time of
the whole VoI -> allocation -> selection chain on a 256 x 256 map with 20
seekers and 40 way-points each (project target: < 50 ms per step).
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from services.allocation import allocate_bandwidth
from services.core.voi import (
    explored_waypoints,
    informative_mask,
    region_of_interest,
    select_cells,
    transfer_map,
    value_of_information,
)

PHI_U, ALPHA, BETA, SIGMA = 50, 1.0, 0.1, 3.0


def bench_allocation(r: int, budget: int, n: int, rng: np.random.Generator) -> tuple[float, float]:
    cases = []
    for _ in range(n):
        e = rng.choice([0.0, 0.1, 0.25, 0.5, 0.5, 0.8, 1.0], r)
        d = rng.integers(0, 400, r)
        cases.append((e, d, e * budget / r))
    t0 = time.perf_counter()
    for e, d, m in cases:
        allocate_bandwidth(e, d, budget, m)
    dt = time.perf_counter() - t0
    return n / dt, 1e6 * dt / n


def make_step(rng: np.random.Generator, size: int, seekers: int, waypoints: int):
    occ = np.where(rng.random((size, size)) < 0.25, 100, 0).astype(np.int16)
    known = np.zeros((size, size), bool)
    known[: size * 3 // 5, :] = True  # the supporter has explored 60 % of the map
    sent = [known & (rng.random((size, size)) < 0.1) for _ in range(seekers)]
    paths = []
    for _ in range(seekers):
        start = rng.integers(0, size, 2)
        steps = rng.integers(-4, 5, (waypoints, 2))
        paths.append([tuple(int(v) for v in np.clip(p, 0, size - 1)) for p in start + np.cumsum(steps, axis=0)])
    eps = rng.random(seekers)
    return occ, known, sent, paths, eps


def supporter_step(occ, known, sent, paths, eps, budget: int, timers: dict[str, float]) -> int:
    vois, counts = [], []
    t0 = time.perf_counter()
    for s, path in enumerate(paths):
        roi = region_of_interest(occ.shape, explored_waypoints(path, known), ALPHA, BETA, SIGMA)
        voi = value_of_information(roi, transfer_map(sent[s], occ, PHI_U), occ, known)
        vois.append(voi)
        counts.append(int(np.count_nonzero(informative_mask(voi))))
    t1 = time.perf_counter()
    alloc = allocate_bandwidth(eps, counts, budget, eps * budget / len(paths))
    t2 = time.perf_counter()
    sent_cells = sum(len(select_cells(v, b)) for v, b in zip(vois, alloc))
    t3 = time.perf_counter()
    timers["voi"] += t1 - t0
    timers["milp"] += t2 - t1
    timers["select"] += t3 - t2
    return sent_cells


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    n_alloc = 300 if args.quick else 3000
    n_steps = 5 if args.quick else 30

    print("allocate_bandwidth (HiGHS, eq. 15)")
    print(f"{'r':>4} {'budget':>7} {'calls/s':>10} {'us/call':>9}")
    for r, budget in ((3, 27), (20, 180)):
        allocate_bandwidth([0.5] * r, [10] * r, budget, 0)  # warm the solver instance
        rate, us = bench_allocation(r, budget, n_alloc, rng)
        print(f"{r:>4} {budget:>7} {rate:>10.0f} {us:>9.1f}")

    size, seekers, wps, budget = 256, 20, 40, 180
    occ, known, sent, paths, eps = make_step(rng, size, seekers, wps)
    supporter_step(occ, known, sent, paths, eps, budget, dict.fromkeys(("voi", "milp", "select"), 0.0))
    per_step = []
    timers = dict.fromkeys(("voi", "milp", "select"), 0.0)
    for _ in range(n_steps):
        t0 = time.perf_counter()
        supporter_step(occ, known, sent, paths, eps, budget, timers)
        per_step.append(time.perf_counter() - t0)
    print()
    print(f"supporter step: {size}x{size} map, {seekers} seekers x {wps} way-points, B = {budget} cells")
    print(f"{'part':>22} {'ms/step':>8}")
    for name, label in (("voi", "VoI maps (eqs. 12-14)"), ("milp", "allocation (eq. 15)"), ("select", "select_cells")):
        print(f"{label:>22} {1e3 * timers[name] / n_steps:>8.2f}")
    print(f"{'total median':>22} {1e3 * statistics.median(per_step):>8.2f}")
    print(f"{'total max':>22} {1e3 * max(per_step):>8.2f}   (target < 50)")


if __name__ == "__main__":
    main()
