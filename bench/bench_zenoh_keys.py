"""Pure Zenoh, no flysend code: does a session's memory come back after undeclaring?

``--sessions`` peer sessions meshed by gossip on loopback, in this process (as
``flysend bench-load`` runs them). Every cycle, each session declares a subscriber
and a liveliness token, then undeclares both. With ``--keys same`` the key
expressions are the same every cycle; with ``--keys fresh`` they carry the cycle
number (as a fresh token id per subscription, or a fresh run id, did). RSS is read
after each cycle once Python's garbage is collected and glibc has returned its
free pages (``malloc_trim``).

Measured with eclipse-zenoh 1.10.2: ``same`` stays flat; ``fresh`` grows for as
long as it runs, i.e. Zenoh keeps state for every distinct key expression a
session ever saw, after it was undeclared. That cannot be freed from Python;
flysend keeps its set of keys bounded instead (docs/security.md, "Memory over
many runs").

    python bench/bench_zenoh_keys.py --sessions 21 --cycles 40
"""
from __future__ import annotations

import argparse
import ctypes
import gc
import json
import socket
import sys
import time


def settled_rss_mb() -> float:
    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS in /proc/self/status")


def _config(zenoh, listen: str, connect: str | None):
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("listen/endpoints", json.dumps([listen]))
    c.insert_json5("connect/endpoints", json.dumps([connect] if connect else []))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "true")
    return c


def cycles(zenoh, sessions: list, n: int, fresh: bool) -> list[float]:
    """RSS after each of ``n`` declare/undeclare cycles."""
    out = []
    for c in range(n):
        tag = str(c) if fresh else "0"
        decl = []
        for i, z in enumerate(sessions):
            key = f"bench/{tag}/seeker/{i}/cells"
            decl.append(z.declare_subscriber(key, lambda sample: None))
            decl.append(z.liveliness().declare_token(f"flysend_bus/sub/s{i}-{tag}/{key}"))
        for d in decl:
            d.undeclare()
        out.append(round(settled_rss_mb(), 1))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sessions", type=int, default=21)
    ap.add_argument("--cycles", type=int, default=40)
    ap.add_argument("--warmup", type=int, default=5, help="cycles before growth is judged")
    args = ap.parse_args(argv)
    if args.sessions < 2 or args.cycles <= args.warmup + 1:
        ap.error("need at least 2 sessions and more cycles than --warmup + 1")
    import zenoh

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    sessions = [zenoh.open(_config(zenoh, f"tcp/127.0.0.1:{port}", None))]
    sessions += [zenoh.open(_config(zenoh, "tcp/127.0.0.1:0", f"tcp/127.0.0.1:{port}"))
                 for _ in range(args.sessions - 1)]
    try:
        time.sleep(0.5)  # let gossip connect the mesh (the numbers do not depend on it)
        from importlib.metadata import version

        result = {"zenoh": version("eclipse-zenoh"), "sessions": args.sessions, "cycles": args.cycles}
        for mode in ("same", "fresh"):
            rss = cycles(zenoh, sessions, args.cycles, mode == "fresh")
            w = args.warmup
            growth = rss[-1] - rss[w]
            result[mode] = {"rss_after_warmup_mb": rss[w], "rss_last_mb": rss[-1],
                            "growth_mb": round(growth, 1), "mb_per_cycle": round(growth / (len(rss) - 1 - w), 3)}
            print(f"{mode:5} keys: RSS {rss[w]} MB after {w + 1} cycles, {rss[-1]} MB after {len(rss)}: "
                  f"{growth:+.1f} MB", flush=True)
    finally:
        for z in sessions:
            z.close()
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
