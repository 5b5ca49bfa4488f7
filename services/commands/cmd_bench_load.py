"""``flysend bench-load``: the load and soak test (services.experiments.loadtest runs it)."""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from services.experiments.loadtest import _soak, make_world, open_buses

def cmd_bench_load(args: argparse.Namespace) -> int:
    from services.runtime.config import load_config

    out = Path(args.out)
    cfg = make_world(out / "world", args.size, args.seekers, args.n_h, args.seed)
    sc = load_config(cfg)
    deadline = time.monotonic() + 60.0 * args.minutes
    modes = {"lockstep": [None], "realtime": [args.rate], "both": [None, args.rate]}[args.mode]
    buses = open_buses(1 + len(sc.team.seekers), reuse_token_ids=not args.fresh_token_ids)
    try:
        return _soak(args, sc, out, buses, modes, deadline)
    finally:
        for b in buses:
            b.close()


def register(sub) -> None:
    p = sub.add_parser("bench-load", help="load/soak benchmark: a big map, many seekers, over Zenoh (not CI)")
    p.add_argument("--size", type=int, default=128, help="map side in cells (default: %(default)s)")
    p.add_argument("--seekers", type=int, default=20, help="seekers (default: %(default)s)")
    p.add_argument("--n-h", type=int, default=15, help="supporter window (default: %(default)s)")
    p.add_argument("--framework", default="milp1", help="framework (default: %(default)s)")
    p.add_argument("--budget-cells", type=int, default=60, help="budget in cells (default: %(default)s)")
    p.add_argument("--rate", type=float, default=10.0, help="free-running tick rate, Hz (default: %(default)s)")
    p.add_argument("--mode", choices=("lockstep", "realtime", "both"), default="both")
    p.add_argument("--minutes", type=float, default=10.0, help="soak duration (default: %(default)s)")
    p.add_argument("--runs", type=int, default=0, help="run this many trials instead of soaking for --minutes")
    p.add_argument("--max-steps", type=int, default=None, help="cap each run's steps")
    p.add_argument("--warmup", type=int, default=None,
                   help="runs before memory growth is judged (default: a quarter of the runs)")
    p.add_argument("--fresh-token-ids", action="store_true",
                   help="a fresh liveliness token key per subscription, as before issue 14 "
                        "(shows the memory growth that caused; docs/security.md)")
    p.add_argument("--seed", type=int, default=0, help="terrain and team seed (default: %(default)s)")
    p.add_argument("--out", default="out/load", help="output directory (default: %(default)s)")
    p.set_defaults(func=cmd_bench_load)
