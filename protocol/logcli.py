"""``flysend log``: inspect, recover and export wire logs.

``flysend log inspect FILE.mcap [--json]``
    frames and bytes per channel; per period (``step // period_steps``) the
    cells and bits (cells x b0, the paper's accounting) sent to each seeker,
    read from the FLYSEND_MAP_CELLS frame headers; periods over
    ``budget_bits``; rejected frames by reason. Works on killed files.
``flysend log export-tlog FILE.mcap OUT.tlog``
    the MAVLink 2 frames as a MAVProxy / QGroundControl telemetry log.
``flysend log recover FILE.mcap [-o OUT.mcap]``
    rewrite a killed log as a finished MCAP (default ``FILE.recovered.mcap``).

A frame that was logged on several keys (e.g. by the sender and by a
receiver) went over the channel once, so identical map-cells frames within a
period are counted once (and reported as ``duplicate_frames``); frames whose
bytes differ (a retransmission carries a new MAVLink sequence number) are
each counted.
"""
from __future__ import annotations

import argparse
import json
from collections import Counter, defaultdict
from collections.abc import Callable

from protocol.errors import UserError
from protocol.tlog import export_tlog
from protocol.wirelog import JSON_ENCODING, REJECTIONS_TOPIC
from protocol.wirelog_read import LogContents, read_log, recover

HeaderFn = Callable[[bytes], "tuple[int, int, int, int, int] | None"]


def _default_header_fn() -> HeaderFn | None:
    try:
        from protocol.codec import map_cells_header
    except ImportError:
        return None
    return map_cells_header


def _int_or_none(value: str | None, what: str, path: str) -> int | None:
    if value is None or value.strip().lower() in ("", "none", "null"):
        return None
    try:
        return int(float(value))
    except ValueError:
        raise UserError(f"wire log {path}: metadata {what}={value!r} is not a number") from None


def summarize(contents: LogContents, header_fn: HeaderFn | None = None) -> dict:
    """The ``inspect --json`` object of a read log.

    ``header_fn(frame) -> (seeker, step, seq, b0, count) | None`` reads a
    FLYSEND_MAP_CELLS header (``protocol.codec.map_cells_header`` by default).
    """
    if header_fn is None:
        header_fn = _default_header_fn()
    md = contents.metadata
    b0_bits = _int_or_none(md.get("b0_bits"), "b0_bits", contents.path)
    budget_bits = _int_or_none(md.get("budget_bits"), "budget_bits", contents.path)
    period_steps = _int_or_none(md.get("period_steps"), "period_steps", contents.path) or 1
    if period_steps < 1:
        raise UserError(f"wire log {contents.path}: metadata period_steps={period_steps} must be >= 1")

    frames: Counter[str] = Counter()
    nbytes: Counter[str] = Counter()
    # period -> seeker -> [cells, bits, frames]
    periods: dict[int, dict[int, list[int]]] = defaultdict(lambda: defaultdict(lambda: [0, 0, 0]))
    seen: dict[int, set[bytes]] = defaultdict(set)
    duplicates = 0
    b0_mismatches = 0
    rejections: Counter[str] = Counter()
    rejections_by_key: Counter[str] = Counter()
    bad_rejection_records = 0

    for topic, encoding, _t, _step, data in contents.records:
        frames[topic] += 1
        nbytes[topic] += len(data)
        if topic == REJECTIONS_TOPIC and encoding == JSON_ENCODING:
            try:
                obj = json.loads(data)
                rejections[str(obj["reason"])] += 1
                rejections_by_key[str(obj.get("key", ""))] += 1
            except (ValueError, KeyError, TypeError):
                bad_rejection_records += 1
            continue
        if encoding != "mavlink2" or header_fn is None:
            continue
        header = header_fn(data)
        if header is None:
            continue
        seeker, step, _seq, b0, count = header
        if b0_bits is not None and b0 != b0_bits:
            b0_mismatches += 1
        period = step // period_steps
        if data in seen[period]:
            duplicates += 1
            continue
        seen[period].add(data)
        acc = periods[period][seeker]
        acc[0] += count
        acc[1] += count * b0
        acc[2] += 1

    period_list = []
    for period in sorted(periods):
        seekers = periods[period]
        bits = sum(v[1] for v in seekers.values())
        period_list.append({
            "period": period,
            "first_step": period * period_steps,
            "cells": sum(v[0] for v in seekers.values()),
            "bits": bits,
            "over_budget": budget_bits is not None and bits > budget_bits,
            "seekers": {
                str(s): {"cells": v[0], "bits": v[1], "frames": v[2]} for s, v in sorted(seekers.items())
            },
        })
    violations = [p["period"] for p in period_list if p["over_budget"]]
    channels = [
        {
            "topic": topic,
            "encoding": info.encoding,
            "schema": info.schema_name,
            "frames": frames[topic],
            "bytes": nbytes[topic],
        }
        for topic, info in contents.channels.items()
    ]
    return {
        "file": contents.path,
        "complete": contents.complete,
        "skipped": list(getattr(contents, "skipped", [])),
        "metadata": dict(md),
        "b0_bits": b0_bits,
        "budget_bits": budget_bits,
        "period_steps": period_steps,
        "messages": len(contents.records),
        "channels": channels,
        "cells_decoded": header_fn is not None,
        "periods": period_list,
        "total_bits": sum(p["bits"] for p in period_list),
        "total_cells": sum(p["cells"] for p in period_list),
        "max_bits_per_period": max((p["bits"] for p in period_list), default=0),
        "budget_violations": len(violations),
        "violating_periods": violations,
        "duplicate_frames": duplicates,
        "b0_mismatches": b0_mismatches,
        "rejections": {
            "total": sum(rejections.values()),
            "by_reason": dict(sorted(rejections.items())),
            "by_key": dict(sorted(rejections_by_key.items())),
            "unreadable": bad_rejection_records,
        },
    }


def format_summary(s: dict) -> str:
    """The human-readable ``inspect`` report."""
    lines = [f"wire log {s['file']}"]
    if s["complete"]:
        lines.append("  file: complete (finished by its writer)")
    else:
        lines.append(
            "  file: INCOMPLETE (writer killed, still running or damaged): read every chunk that passes "
            "its CRC; the step in progress when it stopped may be missing"
        )
    for what in s.get("skipped", []):
        lines.append(f"  skipped: {what}")
    md = s["metadata"]
    if md:
        lines.append("  run: " + ", ".join(f"{k}={v}" for k, v in md.items()))
    else:
        lines.append("  run: no flysend metadata record")
    budget = "none" if s["budget_bits"] is None else f"{s['budget_bits']} bits"
    lines.append(f"  b0={s['b0_bits']} bits/cell, budget={budget} per period of {s['period_steps']} step(s)")
    lines.append(f"  {s['messages']} messages on {len(s['channels'])} channels:")
    width = max((len(c["topic"]) for c in s["channels"]), default=5)
    for c in s["channels"]:
        lines.append(f"    {c['topic']:<{width}}  {c['encoding']:<8}  {c['frames']:>8} frames  {c['bytes']:>10} bytes")
    if not s["cells_decoded"]:
        lines.append("  map cells: not decoded (protocol.codec.map_cells_header unavailable)")
    elif not s["periods"]:
        lines.append("  map cells: none sent")
    else:
        lines.append(
            f"  map cells: {s['total_cells']} cells, {s['total_bits']} bits in {len(s['periods'])} periods; "
            f"max {s['max_bits_per_period']} bits/period"
        )
        for p in s["periods"]:
            flag = "  OVER BUDGET" if p["over_budget"] else ""
            per = ", ".join(f"seeker {k}: {v['cells']} cells/{v['bits']} bits" for k, v in p["seekers"].items())
            lines.append(f"    period {p['period']} (step {p['first_step']}): {p['bits']} bits ({per}){flag}")
        if s["duplicate_frames"]:
            lines.append(f"  {s['duplicate_frames']} map-cells frames logged on more than one key (counted once)")
    if s["b0_mismatches"]:
        lines.append(f"  WARNING: {s['b0_mismatches']} map-cells frames carry a b0 other than the run's b0_bits")
    if s["budget_bits"] is not None:
        lines.append(f"  budget violations: {s['budget_violations']}"
                     + (f" (periods {', '.join(map(str, s['violating_periods']))})" if s["violating_periods"] else ""))
    rej = s["rejections"]
    if rej["total"]:
        reasons = ", ".join(f"{k}: {v}" for k, v in rej["by_reason"].items())
        lines.append(f"  rejected frames: {rej['total']} ({reasons})")
    else:
        lines.append("  rejected frames: 0")
    return "\n".join(lines)


# --------------------------------------------------------------------------- commands
def _cmd_inspect(args: argparse.Namespace) -> int:
    summary = summarize(read_log(args.file))
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(format_summary(summary))
    return 0


def _refuse_input_as_output(src: str, out: str, what: str) -> None:
    """UserError when ``out`` is ``src`` itself (same path, a link to it, or a hard link)."""
    import os

    if os.path.exists(out) and os.path.exists(src) and os.path.samefile(src, out):
        raise UserError(f"{what}: output {out} is the input file; give another name")


def _cmd_export_tlog(args: argparse.Namespace) -> int:
    _refuse_input_as_output(args.file, args.out, "export-tlog")
    contents = read_log(args.file)
    raw = contents.metadata.get("start_unix_ns")
    try:
        start = None if raw is None else int(raw)  # int(), not float(): ns since 1970 need 61 bits
    except ValueError:
        raise UserError(f"wire log {contents.path}: metadata start_unix_ns={raw!r} is not an integer") from None
    if start is not None and start < 0:
        raise UserError(f"wire log {contents.path}: metadata start_unix_ns={raw!r} is negative")
    n = export_tlog(contents.records, args.out, start_unix_ns=start or 0)
    note = "" if contents.complete else " (input incomplete: complete chunks only)"
    if start is None:
        when = "; the log records no wall-clock start (start_unix_ns), so frames are dated from 1970-01-01"
    else:
        when = f", dated from the run's start {contents.metadata.get('start_utc', start)}"
    print(f"wrote {n} MAVLink frames to {args.out}{when}{note}")
    return 0


def default_recovered_path(path: str) -> str:
    """``run.mcap`` -> ``run.recovered.mcap``."""
    stem = path[:-5] if path.endswith(".mcap") else path
    return stem + ".recovered.mcap"


def _cmd_recover(args: argparse.Namespace) -> int:
    out = args.out or default_recovered_path(args.file)
    contents = read_log(args.file)
    n = recover(args.file, out)
    note = " (the input was already complete)" if contents.complete else ""
    print(f"recovered {n} messages from {args.file} into {out}{note}")
    for what in contents.skipped:
        print(f"  skipped: {what}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``log`` with its sub-commands to the ``flysend`` parser."""
    log = subparsers.add_parser(
        "log", help="inspect, recover and export wire logs (MCAP)",
        description="Inspect, recover and export flysend wire logs (MCAP).",
    )
    sub = log.add_subparsers(dest="log_command", metavar="SUBCOMMAND")
    sub.required = True

    p = sub.add_parser("inspect", help="frames, bytes, bits per period, budget violations, rejections")
    p.add_argument("file", metavar="FILE.mcap")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_inspect)

    p = sub.add_parser("export-tlog", help="write the MAVLink frames as a telemetry log (.tlog)")
    p.add_argument("file", metavar="FILE.mcap")
    p.add_argument("out", metavar="OUT.tlog")
    p.set_defaults(func=_cmd_export_tlog)

    p = sub.add_parser("recover", help="rewrite a killed log as a finished MCAP")
    p.add_argument("file", metavar="FILE.mcap")
    p.add_argument("-o", "--out", metavar="OUT.mcap", help="output file (default FILE.recovered.mcap)")
    p.set_defaults(func=_cmd_recover)
