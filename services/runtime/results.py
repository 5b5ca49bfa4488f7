"""A run on disk: ``result.json`` (the numbers) and ``arrays.npz`` (the maps and paths for figures).

Both the in-process ``flysend run`` and the clock of ``flysend launch`` write
them, so a figure or a table can be made from either without re-running.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from services.core.simulator import RunResult, SeekerResult


def _atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    tmp.replace(path)


def save_run(res: RunResult, out: Path) -> Path:
    """Write ``out/result.json`` and ``out/arrays.npz``; returns the result.json path."""
    out.mkdir(parents=True, exist_ok=True)
    arrays = {"supporter_trajectory": np.asarray(res.supporter_trajectory, dtype=np.int32).reshape(-1, 2)}
    for s in res.seekers:
        arrays[f"s{s.id}_trajectory"] = np.asarray(s.trajectory, dtype=np.int32).reshape(-1, 2)
        for name in ("sensed", "received", "belief", "known"):
            arrays[f"s{s.id}_{name}"] = getattr(s, name)
    tmp = out / "arrays.tmp.npz"
    np.savez_compressed(tmp, **arrays)
    tmp.replace(out / "arrays.npz")
    path = out / "result.json"
    _atomic(path, (json.dumps(res.to_json(), indent=2) + "\n").encode())
    return path


def load_run(out: Path) -> RunResult:
    """The RunResult saved by :func:`save_run` (cells back to 0-indexed)."""
    data = json.loads((out / "result.json").read_text())
    arr = np.load(out / "arrays.npz")
    zero = lambda c: (c[0] - 1, c[1] - 1)  # noqa: E731
    seekers = []
    for s in data["seekers"]:
        k = s["id"]
        seekers.append(SeekerResult(k, zero(s["start"]), zero(s["goal"]), s["reached"], s["cost"], s["steps"],
                                    s["cells_received"], [tuple(map(int, c)) for c in arr[f"s{k}_trajectory"]],
                                    arr[f"s{k}_sensed"], arr[f"s{k}_received"], arr[f"s{k}_belief"],
                                    arr[f"s{k}_known"]))
    known = {"framework", "budget_cells", "budget_bits", "b0_bits", "map", "trial", "seekers", "total_cost",
             "cells_sent", "bits_sent", "wire_bytes", "all_reached", "steps", "wall_s"}
    res = RunResult(data["framework"], data["budget_cells"], data["b0_bits"], data["map"], data["trial"], seekers,
                    data["cells_sent"], data["steps"], [tuple(map(int, c)) for c in arr["supporter_trajectory"]],
                    data.get("wire_bytes"), data.get("wall_s"), {k: v for k, v in data.items() if k not in known})
    return res
