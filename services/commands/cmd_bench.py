"""``flysend bench``: speed benchmarks (services.experiments.bench measures)."""
from __future__ import annotations

import argparse
from pathlib import Path

from services.experiments.bench import run_benchmarks, write_report

def cmd_bench(args: argparse.Namespace) -> int:
    from protocol.errors import UserError

    if args.jobs is not None and args.jobs < 1:
        raise UserError(f"--jobs: must be >= 1 (got {args.jobs})")
    doc = run_benchmarks(args.quick, args.jobs)
    j, md = write_report(doc, Path(args.out))
    print(md.read_text())
    print(f"bench: {j} and {md} ({doc['total_s']} s)")
    return 0


def register(sub) -> None:
    p = sub.add_parser("bench", help="measure run, step and sweep speed on this machine; write bench.json/bench.md")
    p.add_argument("--quick", action="store_true", help="a small version (well under a minute)")
    p.add_argument("--jobs", type=int, help="worker processes of the sweep (default: min(2, cores))")
    p.add_argument("--out", default="out/bench", help="output directory (default: %(default)s)")
    p.set_defaults(func=cmd_bench)
