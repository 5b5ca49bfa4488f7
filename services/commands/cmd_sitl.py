"""``flysend sitl uav|ugv``: the command line of one simulated vehicle (``sim_vehicles.sitl`` serves it)."""
from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from protocol.errors import UserError
from protocol.ids import agent_sysid
from protocol.udp import UdpEndpoint, parse_udp_url
from services.commands.cli import OneLineParser
from services.commands.scenario_args import add_scenario_args, resolve_scenario
from sim_vehicles.sitl import DEFAULT_HOME, make_framer, parse_home, scenario_cell_frame, serve, vehicle_checkpoint


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not v > 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return v


def register(sub) -> None:
    p = sub.add_parser("sitl", help="a simulated UAV or UGV speaking MAVLink 2 over UDP")
    p.add_argument("kind", choices=("uav", "ugv"), help="uav (the supporter's) or ugv (a seeker's)")
    add_scenario_args(p, framework=False)
    p.add_argument("--seeker", type=int, help="ugv: the seeker K whose UGV this is (1..r)")
    p.add_argument("--link", action="append", default=[], metavar="URL",
                   help="the companion's link (the flysend services): udpin:127.0.0.1:PORT or udpout:127.0.0.1:PORT "
                        "(repeatable; port 0 = any free port)")
    p.add_argument("--gcs", action="append", default=[], metavar="URL",
                   help="a ground station's link, e.g. udpout:127.0.0.1:14550 (repeatable): PX4's default streams, "
                        "no flysend dialect messages")
    p.add_argument("--gcs-dialect", action="store_true",
                   help="also send the flysend dialect's own messages (ids 54000-54005) on the --gcs links")
    p.add_argument("--speedup", type=_positive, default=1.0, help="free-running: time factor (default 1)")
    p.add_argument("--rate", type=_positive, default=1.0, help="free-running: steps per second at speedup 1")
    p.add_argument("--lockstep", action="store_true", help="move only on FLYSEND_STEP ticks from the companion")
    p.add_argument("--home", default=None, metavar="LAT,LON[,ALT]",
                   help=f"position of the local origin (default {DEFAULT_HOME[0]},{DEFAULT_HOME[1]},{DEFAULT_HOME[2]:g})")
    p.add_argument("--altitude", type=_positive, default=10.0, help="UAV flight altitude above home, m")
    p.add_argument("--allow-any-interface", action="store_true", help="allow non-loopback link addresses")
    p.add_argument("--signing-key-file", metavar="FILE",
                   help="MAVLink 2 signing key file (64 hex digits; or set FLYSEND_SIGNING_KEY): sign every frame, "
                        "drop unsigned, wrongly signed and replayed ones")
    p.set_defaults(func=cmd_sitl)


def build_vehicle(args: argparse.Namespace):
    """The :class:`SimVehicle` the arguments describe (scenario, team, kind, seeker)."""
    from sim_vehicles.vehicle import SimVehicle
    from sim_vehicles.world import World

    sc, team, _ = resolve_scenario(args)
    if args.kind == "uav":
        if args.seeker is not None:
            raise UserError("--seeker: only for a ugv (the uav is the supporter's)")
        agent, start, n = 0, team.supporter, sc.params.n_h
    else:
        r = len(team.seekers)
        if args.seeker is None:
            raise UserError(f"--seeker: required for a ugv (1..{r})")
        if not 1 <= args.seeker <= r:
            raise UserError(f"--seeker: {args.seeker} is not a seeker of this team (1..{r})")
        agent, start, n = args.seeker, team.seekers[args.seeker - 1][0], sc.params.n_s
    home = DEFAULT_HOME if args.home is None else parse_home(args.home)
    try:
        frame = scenario_cell_frame(sc, home)
    except ValueError as exc:
        raise UserError(f"--home: {exc}") from None
    world = World(sc.occ, phi_obs=sc.params.phi_obs)
    return SimVehicle(args.kind, agent_sysid(agent), world, tuple(start), n, frame, agent=agent,
                      lockstep=args.lockstep, rate_hz=args.rate, speedup=args.speedup,
                      altitude_m=args.altitude, phi_max=sc.params.phi_max)


def cmd_sitl(args: argparse.Namespace) -> int:
    if not args.link and not args.gcs:
        raise UserError("give a --gcs URL (a ground station) or a --link URL (a flysend service), or both")
    urls = list(args.link) + list(args.gcs)
    specs = [parse_udp_url(u, allow_any_interface=args.allow_any_interface) for u in urls]
    vehicle = build_vehicle(args)
    endpoints: list[UdpEndpoint] = []
    try:
        for s in specs:
            endpoints.append(UdpEndpoint(s, allow_any_interface=args.allow_any_interface))
        companion = make_framer(vehicle, args.signing_key_file) if args.link else None
        framers = [companion] * len(args.link) + [
            make_framer(vehicle, args.signing_key_file, gcs=True, dialect_out=args.gcs_dialect) for _ in args.gcs]
        return serve(vehicle, framers, endpoints, args.kind,
                     vehicle_checkpoint(vehicle, "uav" if args.kind == "uav" else f"ugv{args.seeker}"))
    finally:
        for e in endpoints:
            e.close()


def main(argv: Sequence[str] | None = None) -> int:
    """``flysend sitl ...`` without the rest of the CLI (``python -m services.commands.cmd_sitl uav ...``)."""
    parser = OneLineParser(prog="flysend")
    sub = parser.add_subparsers(dest="command", parser_class=OneLineParser)
    register(sub)
    args = parser.parse_args(["sitl", *(sys.argv[1:] if argv is None else argv)])
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"flysend: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
