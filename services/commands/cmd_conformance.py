"""``flysend conformance vehicle URL`` and ``flysend conformance agent``: protocol conformance as a command.

Both print a table (check, verdict, evidence), write ``--json FILE`` and
``--junit FILE`` (services/conformance/report.py), and exit 1 when a required
check fails (0 when all pass, 2 on bad input).
"""
from __future__ import annotations

import argparse
import sys

from protocol.errors import UserError


def register(sub) -> None:
    p = sub.add_parser("conformance", help="check a MAVLink vehicle or a third-party agent against the protocols")
    kinds = p.add_subparsers(dest="conformance_kind", metavar="KIND", parser_class=type(p))
    kinds.required = True

    v = kinds.add_parser("vehicle", help="a MAVLink vehicle (autopilot or SITL) at URL",
                         description="Checks a MAVLink vehicle against the MAVLink services (heartbeat, command, "
                         "mission, parameter, telemetry, signing). It arms the vehicle and flies a 3-item mission "
                         "(--no-arm to skip): use a SITL or a vehicle on the bench without propellers. Whatever "
                         "happens, it leaves the vehicle held, disarmed and without a mission.")
    v.add_argument("url", metavar="URL", help="udpin:HOST:PORT (listen), udpout:HOST:PORT (send to) or tcp:HOST:PORT")
    v.add_argument("--signing-key-file", metavar="FILE",
                   help="the vehicle's MAVLink 2 signing key (64 hex digits): sign, and check that unsigned, "
                        "wrongly signed and replayed frames are refused")
    v.add_argument("--only", metavar="GROUPS", default=None,
                   help="comma-separated groups to run: heartbeat,command,mission,param,telemetry,signing (default all)")
    v.add_argument("--no-arm", action="store_true", help="never arm: skip the mission flight")
    v.add_argument("--mission-distance-m", type=float, default=3.0, metavar="M",
                   help="the test mission flies M metres north and back (default 3)")
    v.add_argument("--timeout", type=float, default=10.0, metavar="S", help="wait S s for the first heartbeat (default 10)")
    v.add_argument("--allow-any-interface", action="store_true", help="allow a non-loopback vehicle address")
    _outputs(v)
    v.set_defaults(func=cmd_vehicle)

    a = kinds.add_parser("agent", help="a seeker or supporter written by someone else, on a Zenoh bus",
                         description="Plays the rest of a run (clock, the other agents, the vehicles) on a Zenoh bus "
                         "on 127.0.0.1 and checks the agent under test (docs/protocol.md).")
    from services.conformance.agent import add_agent_args

    add_agent_args(a)
    _outputs(a)
    a.set_defaults(func=cmd_agent)


def _outputs(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", metavar="FILE", help='write {"passed": bool, "checks": [{"name", "passed", "detail"}, ...]}')
    p.add_argument("--junit", metavar="FILE", help="write JUnit XML (one testcase per check)")


def _finish(report, args: argparse.Namespace) -> int:
    report.write(args.json, args.junit)
    print(report.table(), flush=True)
    return 0 if report.passed else 1


def cmd_vehicle(args: argparse.Namespace) -> int:
    from protocol.signing import load_signing_key
    from services.conformance.link import parse_url
    from services.conformance.report import check_output_paths
    from services.conformance.vehicle import GROUPS, Options, check_vehicle

    parse_url(args.url, allow_any_interface=args.allow_any_interface)
    check_output_paths(args.json, args.junit)
    groups = GROUPS
    if args.only is not None:
        groups = tuple(g.strip() for g in args.only.split(",") if g.strip())
        unknown = [g for g in groups if g not in GROUPS]
        if unknown or not groups:
            raise UserError(f"--only: unknown group {', '.join(unknown) or '(none)'}; choose from {','.join(GROUPS)}")
    if not 0 < args.mission_distance_m <= 1000:
        raise UserError(f"--mission-distance-m: {args.mission_distance_m} must be in (0, 1000]")
    if not 0 < args.timeout <= 600:
        raise UserError(f"--timeout: {args.timeout} must be in (0, 600]")
    key = load_signing_key({}, args.signing_key_file) if args.signing_key_file else None
    opts = Options(arm=not args.no_arm, mission_distance_m=args.mission_distance_m, timeout_s=args.timeout,
                   groups=groups, signing_key=key)
    return _finish(check_vehicle(args.url, opts, allow_any_interface=args.allow_any_interface), args)


def cmd_agent(args: argparse.Namespace) -> int:
    from services.conformance.agent import check_agent_from_args
    from services.conformance.report import check_output_paths

    check_output_paths(args.json, args.junit)
    return _finish(check_agent_from_args(args), args)


if __name__ == "__main__":  # pragma: no cover
    from services.commands.cli import main

    sys.exit(main(["conformance", *sys.argv[1:]]))
