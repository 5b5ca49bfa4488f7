"""``flysend service clock|supporter|seeker``: one agent as its own process.

Every service takes the scenario arguments of ``flysend run`` (so all
processes of a run agree on the map, the team and the budget), a run id, the
shared Zenoh arguments, and — for the supporter and the seekers — the URL of
its vehicle (``udpout:127.0.0.1:PORT`` to a ``flysend sitl`` process, or
``inprocess`` for a simulated vehicle inside the service).
"""
from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

from protocol.errors import UserError
from services.commands.argtypes import positive_float, positive_int


def _spec(args: argparse.Namespace):
    from protocol.keys import check_run_id
    from services.processes.agents import RunSpec
    from services.commands.scenario_args import resolve_scenario

    sc, team, budget = resolve_scenario(args)
    try:
        run_id = check_run_id(args.run_id)
    except ValueError as exc:
        raise UserError(f"--run-id: {exc}") from None
    return RunSpec(sc, args.framework, budget, team, args.trial, run_id)


def _bus(args: argparse.Namespace, name: str):
    """This process's Zenoh session, named ``name`` (its subscriptions count as that agent's)."""
    from protocol.zenoh_bus import ZenohBus, ZenohOpenError
    from protocol.zenoh_config import endpoint_from_args

    try:
        return ZenohBus(endpoint_from_args(args), name=name)
    except ZenohOpenError as exc:
        raise UserError(str(exc)) from None


def _signing(args: argparse.Namespace):
    """Bus signing for a service process: timestamps follow its monotonic clock, shifted once to the
    signing epoch, so a restarted process's frames are newer than its predecessor's (a counter from
    1 would be refused as replays) and stay within the receivers' 60 s "not from the future" bound."""
    import os

    from protocol.mavlink_link import monotonic_signing
    from protocol.signing import load_signing_key

    key = load_signing_key(os.environ, getattr(args, "signing_key_file", None))
    if key is None:
        return None
    return monotonic_signing(key)


def _vehicle_tap(bus, run: str, agent: int):
    """Copies of every vehicle-link frame onto the bus (``vehicle/<sysid>/tx|rx``), for the recorder."""
    from protocol import keys
    from protocol.ids import agent_sysid

    sysid = agent_sysid(agent)
    tx, rx = keys.vehicle_tx_key(run, sysid), keys.vehicle_rx_key(run, sysid)

    def tap(direction: str, frame: bytes) -> None:
        bus.publish(tx if direction == "out" else rx, frame)

    return tap


def _link(args: argparse.Namespace, spec, agent: int, tap=None):
    """The vehicle link of ``agent`` (0 = the UAV, k = UGV k); MAVLink 2 signed when a key is configured."""
    import os

    from protocol.ids import agent_sysid
    from protocol.mavlink_link import MavlinkVehicleLink, monotonic_signing_offset
    from protocol.signing import load_signing_key
    from sim_vehicles.sitl import DEFAULT_HOME, parse_home, scenario_cell_frame

    key = load_signing_key(os.environ, getattr(args, "signing_key_file", None))
    signing = {} if key is None else {"signing_key": key,
                                      "signing_offset_s": monotonic_signing_offset()}
    home = DEFAULT_HOME if args.home is None else parse_home(args.home)
    frame = scenario_cell_frame(spec.sc, home)
    if args.vehicle == "inprocess":
        from sim_vehicles.links import InProcessVehicleLink
        from sim_vehicles.vehicle import SimVehicle
        from sim_vehicles.world import World

        p = spec.sc.params
        world = World(spec.sc.occ, p.phi_obs)
        start = spec.team.supporter if agent == 0 else spec.team.seekers[agent - 1][0]
        vehicle = SimVehicle("uav" if agent == 0 else "ugv", agent_sysid(agent), world, start,
                             p.n_h if agent == 0 else p.n_s, frame, phi_max=p.phi_max)
        return InProcessVehicleLink(vehicle, timeout_s=args.timeout_s, tap=tap, **signing)
    try:
        return MavlinkVehicleLink(args.vehicle, sysid=agent_sysid(agent), cell_frame=frame,
                                  timeout_s=args.timeout_s, tap=tap, **signing)
    except ValueError as exc:
        raise UserError(f"--vehicle: {exc}") from None


def _install_signal_handlers() -> None:
    def stop(signum, _frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)


def cmd_clock(args: argparse.Namespace) -> int:
    from services.processes.agents import CLOCK_NAME, ClockService, ServiceError

    _install_signal_handlers()
    # The recorder thread records step k while the clock waits for step k + 1's reports: let a
    # report's arrival take the GIL from it within 0.5 ms rather than Python's default 5 ms.
    sys.setswitchinterval(min(sys.getswitchinterval(), 0.0005))
    spec = _spec(args)
    with _bus(args, CLOCK_NAME) as bus:
        import time

        start_unix_ns = time.time_ns()  # the run's wall-clock start, read here at the adapter
        live = None
        if args.foxglove is not None:
            from services.runtime.live import FoxgloveLive, parse_address

            live = FoxgloveLive(*parse_address(args.foxglove), start_unix_ns=start_unix_ns)
            print(f"foxglove: live view at {live.url}", flush=True)
        clock = ClockService(spec, bus, Path(args.out), timeout_s=args.timeout_s, wire_log=not args.no_wire_log,
                             signing=_signing(args), rate_hz=args.rate, now=time.monotonic, sleep=time.sleep,
                             wall=time.perf_counter, live=live, start_unix_ns=start_unix_ns,
                             progress=args.progress)
        print(f"clock ready: run {spec.run_id}, {len(spec.agents)} agent(s)", flush=True)
        try:
            res = clock.run()
        except ServiceError as exc:
            raise UserError(str(exc)) from None
        finally:
            if live is not None:
                live.close()
    if "timing" in res.extra:
        t = res.extra["timing"]
        print(f"free-running at {t['rate_hz']} Hz: {t['ticks']} ticks, jitter mean {t['jitter_ms_mean']} ms, "
              f"p99 {t['jitter_ms_p99']} ms, max {t['jitter_ms_max']} ms, {t['overruns']} overrun(s)", flush=True)
    print(f"result: {Path(args.out) / 'result.json'}", flush=True)
    return 0


def _run_agent(args: argparse.Namespace, agent: int) -> int:
    from protocol.vehicle_link import VehicleLinkError
    from services.processes.agents import SeekerService, ServiceError, SupporterService, process_name

    _install_signal_handlers()
    spec = _spec(args)
    if agent > len(spec.team.seekers):
        raise UserError(f"--seeker: the team has {len(spec.team.seekers)} seekers, not {agent}")
    if agent == 0 and spec.policy == "none":
        raise UserError("the UI framework communicates nothing: it runs no supporter")
    with _bus(args, process_name(agent)) as bus, _link(args, spec, agent, _vehicle_tap(bus, spec.run_id, agent)) as link:
        try:
            link.connect(args.timeout_s)
        except VehicleLinkError as exc:
            raise UserError(f"--vehicle {args.vehicle}: {exc}") from None
        if agent == 0:
            svc = SupporterService(spec, bus, link, timeout_s=args.timeout_s, signing=_signing(args))
        else:
            svc = SeekerService(spec, agent, bus, link, timeout_s=args.timeout_s, signing=_signing(args))
        name = "supporter" if agent == 0 else f"seeker {agent}"
        print(f"{name} ready: run {spec.run_id}, vehicle {args.vehicle}", flush=True)
        try:
            report = svc.run()
        except ServiceError as exc:
            raise UserError(str(exc)) from None
    if agent == 0:
        print(f"supporter done: {report['cells_sent']} cells sent", flush=True)
    else:
        state = "reached its goal" if report["reached"] else "did not reach its goal"
        print(f"seeker {agent} done: {state}, cost {report['cost']:.1f}, {report['steps']} steps", flush=True)
    return 0


def add_common(p: argparse.ArgumentParser) -> None:
    from protocol.zenoh_config import add_zenoh_args
    from services.commands.scenario_args import add_scenario_args

    add_scenario_args(p)
    p.add_argument("--run-id", default="run", help="the run's key prefix on the bus (default: %(default)s)")
    p.add_argument("--timeout-s", type=positive_float, default=60.0,
                   help="watchdog: give up when a peer is silent this long (wall time; default %(default)s)")
    p.add_argument("--signing-key-file", help="MAVLink 2 signing key file (64 hex digits); "
                   "or set FLYSEND_SIGNING_KEY")
    add_zenoh_args(p)


def register(sub) -> None:
    svc = sub.add_parser("service", help="run one agent service (used by `flysend launch` and docker-compose)")
    kinds = svc.add_subparsers(dest="service", metavar="SERVICE")
    kinds.required = True

    c = kinds.add_parser("clock", help="the lockstep clock and recorder; writes result.json and wire.mcap")
    add_common(c)
    c.add_argument("--out", required=True, help="output directory")
    c.add_argument("--no-wire-log", action="store_true", help="do not write wire.mcap")
    c.add_argument("--progress", action="store_true",
                   help="print 'clock: progress step=K max=N done=D/R cells=C bits=B' after every step")
    c.add_argument("--foxglove", nargs="?", const="", default=None, metavar="HOST:PORT",
                   help="serve the wire log's channels live over Foxglove's WebSocket protocol (default 127.0.0.1:8765)")
    c.add_argument("--rate", type=positive_float, default=None, metavar="HZ",
                   help="free-running: tick at HZ on the wall clock (hardware in the loop) and report step "
                        "jitter; default: lockstep")
    c.set_defaults(func=cmd_clock)

    for name in ("supporter", "seeker"):
        p = kinds.add_parser(name, help=f"the {name} service")
        add_common(p)
        if name == "seeker":
            p.add_argument("--seeker", type=positive_int, required=True, help="which seeker (1-indexed)")
        p.add_argument("--vehicle", required=True,
                       help="its vehicle: udpout:127.0.0.1:PORT / udpin:... (a flysend sitl or an autopilot), "
                       "or 'inprocess'")
        p.add_argument("--home", default=None, metavar="LAT,LON[,ALT]", help="home of the map frame")
        p.set_defaults(func=(lambda a: _run_agent(a, 0)) if name == "supporter"
                       else (lambda a: _run_agent(a, a.seeker)))


if __name__ == "__main__":
    from services.commands.cli import main

    sys.exit(main(["service", *sys.argv[1:]]))
