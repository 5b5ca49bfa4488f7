"""``flysend conformance agent``: a seeker or supporter written by someone else, checked against docs/protocol.md.

The checker plays the rest of a run on a Zenoh router it opens on 127.0.0.1:

* the lockstep clock (its own, below: it ticks, waits for every agent's step
  report, ends the run and collects the final reports) and a recorder that sees
  every frame on ``flysend/<run>/**``;
* the other agents, as the flysend services (``services.processes.agents``) in
  threads, each on its own Zenoh session, each with an in-process simulated
  vehicle (``sim_vehicles.links``);
* the agent under test's own vehicle: a lockstep :class:`SimVehicle` served on
  ``udpin:127.0.0.1:PORT`` (the agent's companion link, docs/protocol.md §7).

The agent under test is a command (``--cmd``) the checker starts with these
placeholders filled in: ``{connect}`` (the Zenoh endpoint, ``tcp/127.0.0.1:PORT``),
``{run}`` (run id), ``{seeker}`` (its seeker id), ``{vehicle}`` (its vehicle's
URL, ``udpout:127.0.0.1:PORT``), ``{run_file}`` (a JSON run description: map,
team, budget, b0, key file), ``{config}``, ``{framework}``, ``{budget_cells}``,
``{key_file}`` (empty without a key) and ``{python}``. Its output goes to
``--log FILE`` (default: discarded unless a check fails, then its tail is shown).

For a seeker the played supporter's radio to it duplicates and delays map-cell
frames and goes silent for two steps (protocol.faults), and with a key the
checker also forges an unsigned FINISHED tick and a wrongly signed MAP_CELLS stamped 30 s ahead.
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from protocol import keys
from protocol.bus import BusTimeout
from protocol.codec import Codec, Decoder
from protocol.dialect import flysend
from protocol.endpoints import ClockEndpoint, open_report
from protocol.errors import UserError
from protocol.faults import LinkModel, LinkPlan
from protocol.ids import CLOCK_SYSID, COMPANION_COMPID, SUPPORTER_AGENT, agent_sysid
from protocol.messages import CellsAck, MapCells, PathRequest, RunState, StepDone, StepStatus
from protocol.signing import SigningConfig, load_signing_key
from protocol.zenoh_bus import ZenohBus
from protocol.zenoh_config import ZenohEndpoint, free_tcp_port, tcp_endpoint
from services.conformance.report import Check, Report
from services.core.scenario import FRAMEWORKS, Team
from services.processes.agents import (CLOCK_NAME, RunSpec, SeekerService, ServiceError, SupporterService,
                                       process_name)

SPEC = "docs/protocol.md"
ROOT = Path(__file__).resolve().parents[2]
DEFAULT_CONFIG = ROOT / "configs" / "terrain32.yaml"
FORGED_SEQ = 60000
"""The seq of the forged MAP_CELLS (an agent must never acknowledge it)."""
_END = (StepStatus.OK, StepStatus.ARRIVED, StepStatus.FAILED)


def add_agent_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--role", choices=("seeker", "supporter"), required=True, help="what the agent under test is")
    p.add_argument("--cmd", required=True, metavar="COMMAND",
                   help="how to start it, with placeholders {connect} {run} {seeker} {vehicle} {run_file} {config} "
                        "{framework} {budget_cells} {key_file} {python} (see docs/protocol.md)")
    p.add_argument("--config", default=str(DEFAULT_CONFIG), help="the scenario (default configs/terrain32.yaml)")
    p.add_argument("--framework", default="milp1", choices=[f for f in FRAMEWORKS if FRAMEWORKS[f][0] != "none"],
                   help="default milp1")
    p.add_argument("--budget-cells", type=int, default=9, metavar="N", help="B in cells per period (default 9)")
    p.add_argument("--seeker", type=int, default=1, metavar="K", help="--role seeker: which seeker (default 1)")
    p.add_argument("--steps", type=int, default=15, metavar="N", help="end the run after N steps (default 15)")
    p.add_argument("--signing-key-file", metavar="FILE", help="sign the run (and check the agent signs and "
                   "ignores forged frames)")
    p.add_argument("--timeout", type=float, default=30.0, metavar="S",
                   help="watchdog per step and for start-up (default 30 s)")
    p.add_argument("--log", metavar="FILE", help="the agent's stdout and stderr")


@dataclass
class AgentOptions:
    role: str
    cmd: str
    config: str = str(DEFAULT_CONFIG)
    framework: str = "milp1"
    budget_cells: int = 9
    seeker: int = 1
    steps: int = 15
    key_file: str | None = None
    timeout_s: float = 30.0
    log: str | None = None


def check_agent_from_args(args: argparse.Namespace) -> Report:
    if args.steps < 3 or args.steps > 10000:
        raise UserError(f"--steps: {args.steps} must be in 3..10000")
    if args.budget_cells < 0:
        raise UserError(f"--budget-cells: {args.budget_cells} must be >= 0")
    if not 0 < args.timeout <= 3600:
        raise UserError(f"--timeout: {args.timeout} must be in (0, 3600]")
    return check_agent(AgentOptions(args.role, args.cmd, args.config, args.framework, args.budget_cells, args.seeker,
                                    args.steps, args.signing_key_file, args.timeout, args.log))


FORGED_AHEAD_S = 30.0
"""The forged MAP_CELLS is stamped this far ahead of the wall clock: inside every receiver's 60 s
bound, so a receiver that records a frame's timestamp before checking its signature then takes every
honest frame of the next 30 s for a replay: it misses the cells that follow, and agent.acks and
agent.forgeries_ignored fail."""


def _now_ticks() -> int:
    """The wall clock as a signing timestamp (10 us units since 2015-01-01)."""
    from protocol.mavlink_link import SIGNING_EPOCH_UNIX_S
    from protocol.signing import timestamp_from_seconds

    return timestamp_from_seconds(max(0.0, time.time() - SIGNING_EPOCH_UNIX_S))


def _recorded_signing(key: bytes | None, now: list[int]) -> SigningConfig | None:
    """Signing for judging recorded frames: "now" is ``now[0]``, the time the recorder took the frame
    (set before each feed), so the 60 s bounds apply as they did live, however long the run."""
    return None if key is None else SigningConfig(key, 0, lambda: now[0])


def _signing(key: bytes | None, link_id: int = 0) -> SigningConfig | None:
    """Bus signing as a flysend process signs (cmd_service): the monotonic clock shifted to the signing
    epoch, so timestamps are wall-clock-like and within every receiver's 60 s bounds."""
    if key is None:
        return None
    from protocol.mavlink_link import monotonic_signing

    return monotonic_signing(key, link_id)


def _spec(opts: AgentOptions) -> RunSpec:
    from services.runtime.config import load_config

    sc = load_config(opts.config)
    if opts.role == "seeker":
        r = len(sc.team.seekers)
        if not 1 <= opts.seeker <= r:
            raise UserError(f"--seeker: {opts.seeker} is not a seeker of this team (1..{r})")
    run = f"conf{os.getpid()}x{int(time.time() * 1000) % 100000}"
    return RunSpec(sc, opts.framework, opts.budget_cells, sc.team, None, run)


class _VehicleServer:
    """The agent under test's vehicle: a lockstep SimVehicle on udpin:127.0.0.1:0, served from a thread."""

    def __init__(self, spec: RunSpec, agent: int, key: bytes | None) -> None:
        from protocol.mavlink_link import monotonic_signing_offset
        from protocol.udp import UdpEndpoint
        from sim_vehicles.sitl import DEFAULT_HOME, scenario_cell_frame
        from sim_vehicles.vehicle import SimVehicle, VehicleFramer
        from sim_vehicles.world import World

        p = spec.sc.params
        start = spec.team.supporter if agent == SUPPORTER_AGENT else spec.team.seekers[agent - 1][0]
        self.frame = scenario_cell_frame(spec.sc, DEFAULT_HOME)
        self.vehicle = SimVehicle("uav" if agent == SUPPORTER_AGENT else "ugv", agent_sysid(agent),
                                  World(spec.sc.occ, p.phi_obs), tuple(start),
                                  p.n_h if agent == SUPPORTER_AGENT else p.n_s, self.frame, phi_max=p.phi_max,
                                  lockstep=True)
        kw = {} if key is None else {"signing_key": key,
                                     "signing_offset_s": monotonic_signing_offset()}
        self.framer = VehicleFramer(self.vehicle, **kw)
        self.ep = UdpEndpoint("udpin:127.0.0.1:0")
        self.url = f"udpout:127.0.0.1:{self.ep.local_port}"
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._serve, name="conformance-vehicle", daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        import select

        while not self._stop.is_set():
            for f in self.framer.poll(time.monotonic()):
                self.ep.send(f)
            ready, _, _ = select.select([self.ep.fileno()], [], [], 0.02)
            if not ready:
                continue
            while (got := self.ep.recv()) is not None:
                data, addr = got
                accepted = self.framer.decoder.accepted
                replies = self.framer.feed(data, time.monotonic())
                if self.framer.decoder.accepted > accepted and hasattr(self.ep, "add_peer"):
                    self.ep.add_peer(addr)  # a peer only once a frame passed every check (as flysend sitl)
                for frame, broadcast in replies:
                    if broadcast:
                        self.ep.send(frame)
                    else:
                        self.ep.send_to(frame, addr)

    def close(self) -> None:
        self._stop.set()
        self.thread.join(5)
        self.ep.close()


@dataclass
class _Seen:
    """One frame the recorder saw: during which step, on which key."""

    step: int
    key: str
    frame: bytes
    state: str = "running"
    at: int = 0
    """When the recorder took it (a signing timestamp: within a step of its arrival)."""


@dataclass
class _Run:
    spec: RunSpec
    opts: AgentOptions
    key: bytes | None
    report: Report
    agent: int
    seen: list[_Seen] = field(default_factory=list)
    ticks: list[int] = field(default_factory=list)
    dones: dict[int, dict[int, StepStatus]] = field(default_factory=lambda: defaultdict(dict))
    finished_at: int = -1
    reports: dict[int, dict] = field(default_factory=dict)
    forged_at: int | None = None
    forged: set[bytes] = field(default_factory=set)
    """The checker's own forged frames (not the agent's)."""
    errors: list[str] = field(default_factory=list)
    radio: dict = field(default_factory=dict)
    unacked: dict[int, int] = field(default_factory=dict)
    """Seeker under test, milp: seq -> step of the map-cell messages it should have acknowledged and did not."""
    outage: tuple[int, int] = (4, 5)

    def add(self, name: str, passed: bool, detail: str, section: str, required: bool = True) -> None:
        self.report.add(Check(name, bool(passed), detail, f"{SPEC} §{section}", required))


def check_agent(opts: AgentOptions) -> Report:
    """Play a run around the agent ``opts.cmd`` and check it (docs/protocol.md)."""
    key = load_signing_key({}, opts.key_file) if opts.key_file else None
    spec = _spec(opts)
    agent = opts.seeker if opts.role == "seeker" else SUPPORTER_AGENT
    report = Report("conformance agent", f"{opts.role} {opts.cmd}")
    run = _Run(spec, opts, key, report, agent)
    play = spec
    if opts.role == "seeker":
        # Faults on the played supporter's radio to the seeker under test: duplicates, one step late, silent.
        model = LinkModel(dup=0.4, delay=1, outages=(run.outage,))
        play = replace(spec, sc=replace(spec.sc, links=LinkPlan(overrides={f"cells/{agent}": model}, seed=7)))
    _execute(run, play)
    return report


def _execute(run: _Run, play: RunSpec) -> None:
    spec, opts, key = run.spec, run.opts, run.key
    port = free_tcp_port()
    # Sessions named as flysend names them (docs/protocol.md §2): their tokens say whose they are.
    router = ZenohBus(ZenohEndpoint(mode="router", listen=(tcp_endpoint(port),)), name=CLOCK_NAME)
    threads: list[threading.Thread] = []
    buses: list[ZenohBus] = [router]
    vehicle = None
    proc = None
    tmp = tempfile.TemporaryDirectory(prefix="flysend-conformance-")
    log_path = Path(opts.log) if opts.log else Path(tmp.name) / "agent.log"
    try:
        tap = router.subscribe(keys.all_keys(spec.run_id))
        clock = ClockEndpoint(router, spec.run_id, spec.cell_codec(), spec.map_size, signing=_signing(key))
        vehicle = _VehicleServer(spec, run.agent, key)
        played = [a for a in spec.agents if a != run.agent]
        services = []
        for a in played:
            bus = ZenohBus(ZenohEndpoint(mode="client", connect=(tcp_endpoint(port),)), name=process_name(a))
            buses.append(bus)
            link = _inprocess_link(spec, a, key)
            link.connect(opts.timeout_s)
            kw = dict(timeout_s=opts.timeout_s, signing=_signing(key), checkpoint=None)
            svc = SupporterService(play, bus, link, **kw) if a == SUPPORTER_AGENT else SeekerService(play, a, bus, link, **kw)
            services.append(svc)
            t = threading.Thread(target=_run_service, args=(svc, run), name=f"played-{a}", daemon=True)
            threads.append(t)
        run_file = Path(tmp.name) / "run.json"
        run_file.write_text(json.dumps(_run_description(spec, run.agent, port, vehicle, opts), indent=2))
        argv = _argv(opts, spec, port, vehicle.url, run_file)
        for t in threads:
            t.start()
        with open(log_path, "wb") as log:
            proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                    cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
            _clock(run, router, clock, tap, proc)
            try:
                rc = proc.wait(opts.timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                rc = None
        _drain(run, tap, run.finished_at, state="finished")  # what the agent sent before it exited
        for t in threads:
            t.join(opts.timeout_s)
        for svc in services:
            if isinstance(svc, SupporterService):
                run.radio = svc.radio.stats()
        tail = log_path.read_text(errors="replace").strip().splitlines()[-3:] if log_path.exists() else []
        run.add("agent.exit", rc == 0, f"exit status {rc}" + ("" if rc == 0 else f"; last output: {' | '.join(tail)}"),
                "6 (the end of a run)")
        _analyse(run)
    except (ServiceError, BusTimeout) as exc:
        run.add("agent.run", False, str(exc), "6")
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait(5)
        if vehicle is not None:
            vehicle.close()
        for b in reversed(buses):
            b.close()
        tmp.cleanup()


def _inprocess_link(spec: RunSpec, agent: int, key: bytes | None):
    from protocol.mavlink_link import monotonic_signing_offset
    from sim_vehicles.links import InProcessVehicleLink
    from sim_vehicles.sitl import DEFAULT_HOME, scenario_cell_frame
    from sim_vehicles.vehicle import SimVehicle
    from sim_vehicles.world import World

    p = spec.sc.params
    start = spec.team.supporter if agent == SUPPORTER_AGENT else spec.team.seekers[agent - 1][0]
    v = SimVehicle("uav" if agent == SUPPORTER_AGENT else "ugv", agent_sysid(agent), World(spec.sc.occ, p.phi_obs),
                   tuple(start), p.n_h if agent == SUPPORTER_AGENT else p.n_s, scenario_cell_frame(spec.sc, DEFAULT_HOME),
                   phi_max=p.phi_max)
    kw = {} if key is None else {"signing_key": key, "signing_offset_s": monotonic_signing_offset()}
    return InProcessVehicleLink(v, **kw)


def _run_service(svc, run: _Run) -> None:
    try:
        svc.run()
    except Exception as exc:  # noqa: BLE001 - a played agent giving up is evidence about the agent under test
        run.errors.append(f"played agent {svc.agent}: {exc}")


def _run_description(spec: RunSpec, agent: int, port: int, vehicle: _VehicleServer, opts: AgentOptions) -> dict:
    """The JSON ``{run_file}``: everything an agent needs to know about the run (docs/protocol.md §1)."""
    from protocol.cells import cell_bits

    occ_bits, coord_bits, _ = cell_bits(spec.sc.width, spec.sc.height, spec.sc.params.phi_max)
    f = vehicle.frame
    p = spec.sc.params
    return {
        "run": spec.run_id, "agent": agent, "zenoh_connect": tcp_endpoint(port), "vehicle": vehicle.url,
        "framework": spec.framework, "policy": spec.policy,
        "map": {"width": spec.sc.width, "height": spec.sc.height, "resolution_m": f.resolution_m,
                "origin_xy_m": list(f.origin_xy)},
        "cells": {"b0": spec.b0, "occ_bits": occ_bits, "coord_bits": coord_bits, "phi_max": p.phi_max,
                  "phi_obs": p.phi_obs},
        "budget": {"cells": spec.budget_cells, "bits": spec.budget_bits, "period_steps": p.T},
        "ack_timeout_steps": p.ack_timeout,
        "supporter": {"start": list(spec.team.supporter)},
        "seekers": {str(i + 1): {"start": list(s), "goal": list(g)} for i, (s, g) in enumerate(spec.team.seekers)},
        "signing_key_file": str(Path(opts.key_file).resolve()) if opts.key_file else None,
    }


def _argv(opts: AgentOptions, spec: RunSpec, port: int, vehicle_url: str, run_file: Path) -> list[str]:
    fields = {"connect": tcp_endpoint(port), "run": spec.run_id, "seeker": str(opts.seeker), "vehicle": vehicle_url,
              "run_file": str(run_file), "config": str(Path(opts.config).resolve()), "framework": spec.framework,
              "budget_cells": str(spec.budget_cells), "key_file": str(Path(opts.key_file).resolve()) if opts.key_file
              else "", "python": sys.executable}
    try:
        return [part.format(**fields) for part in shlex.split(opts.cmd)]
    except (KeyError, ValueError, IndexError) as exc:
        raise UserError(f"--cmd: {exc} (placeholders: {', '.join('{' + k + '}' for k in fields)})") from None


def _clock(run: _Run, router: ZenohBus, clock: ClockEndpoint, tap, proc: subprocess.Popen) -> None:
    """Tick until the step limit or every seeker is out; then FINISHED and the final reports."""
    spec, opts = run.spec, run.opts
    agents = spec.agents
    t0 = time.monotonic()
    ready: set[int] = set()
    deadline = t0 + opts.timeout_s
    while set(agents) - ready and time.monotonic() < deadline:
        try:
            d = clock.next_done(max(0.01, deadline - time.monotonic()))
        except BusTimeout:
            break
        run.dones[d.step][d.agent] = d.status
        if d.status == StepStatus.READY:
            ready.add(d.agent)
    me = process_name(run.agent)
    run.add("agent.ready", run.agent in ready,
            f"FLYSEND_STEP_DONE(0, READY) from {me} {time.monotonic() - t0:.1f} s after the start" if run.agent in ready
            else f"no READY from {me} within {opts.timeout_s:g} s (exit status {proc.poll()})", "2 and 5 (READY)")
    try:
        router.wait_for_subscribers(clock.tick_key, timeout=opts.timeout_s,
                                    names={CLOCK_NAME: 1, **{process_name(a): 1 for a in agents}})
        run.add("agent.subscribes", True, f"every agent's inbox hears {clock.tick_key} "
                f"{time.monotonic() - t0:.1f} s after the start", "2 (subscriptions and their tokens)")
    except BusTimeout as exc:
        run.add("agent.subscribes", False, f"{exc} (did the agent declare its liveliness tokens, named "
                f"{me}-n-…, or die? exit status {proc.poll()})", "2 (subscriptions and their tokens)")
        raise ServiceError("the agent under test never joined the run") from None
    if set(agents) - ready:
        raise ServiceError(f"no READY from {sorted(set(agents) - ready)}" + (f"; {'; '.join(run.errors)}"
                                                                              if run.errors else ""))
    _drain(run, tap, 0)  # READY and whatever came before it, stamped now (not after the run)
    step = 0
    seekers = set(spec.seeker_ids)
    for step in range(opts.steps):
        clock.tick(step)
        run.ticks.append(step)
        if run.key is not None and step == 2:
            _forge(run, router, step)
        out: set[int] = set()
        seen: dict[int, StepStatus] = {}
        deadline = time.monotonic() + opts.timeout_s
        while set(agents) - set(seen):
            left = deadline - time.monotonic()
            try:
                d = clock.next_done(max(0.01, left))
            except BusTimeout:
                _drain(run, tap, step)
                missing = sorted(set(agents) - set(seen))
                raise ServiceError(f"no step {step} report (FLYSEND_STEP_DONE) from agent(s) {missing} within "
                                   f"{opts.timeout_s:g} s" + (f"; {'; '.join(run.errors)}" if run.errors else "")
                                   + (f"; agent exit status {proc.poll()}" if proc.poll() is not None else "")) from None
            run.dones[d.step][d.agent] = d.status
            if d.step == step and d.status in _END:
                seen[d.agent] = d.status
        _drain(run, tap, step)
        out = {a for a, st in seen.items() if a in seekers and st != StepStatus.OK}
        if seekers <= out:
            break
    clock.tick(step, RunState.FINISHED)
    run.finished_at = step
    deadline = time.monotonic() + opts.timeout_s
    while set(agents) - set(run.reports) and time.monotonic() < deadline:
        try:
            a, rep = clock.next_report(0.1)
        except BusTimeout:
            continue
        run.reports[a] = rep


def _drain(run: _Run, tap, step: int, state: str = "running") -> None:
    at = _now_ticks()
    for key, frame in tap.drain():
        run.seen.append(_Seen(step, key, frame, state, at))


def _forge(run: _Run, bus: ZenohBus, step: int) -> None:
    """With a key: an unsigned FINISHED tick and a MAP_CELLS signed with another key, both to be ignored."""
    from protocol.mavlink_link import SIGNING_EPOCH_UNIX_S, clock_signing
    from protocol.messages import StepTick

    spec = run.spec
    unsigned = Codec(flysend, CLOCK_SYSID, COMPANION_COMPID, cell_codec=spec.cell_codec())
    for f in unsigned.encode(StepTick(step, RunState.FINISHED)):
        run.forged.add(f)
        bus.publish(keys.tick_key(spec.run_id), f)
    wrong = Codec(flysend, agent_sysid(SUPPORTER_AGENT), COMPANION_COMPID, cell_codec=spec.cell_codec(),
                  signing=clock_signing(bytes(reversed(run.key)), time.time,
                                        FORGED_AHEAD_S - SIGNING_EPOCH_UNIX_S))
    for sid in spec.seeker_ids if run.agent == SUPPORTER_AGENT else [run.agent]:
        msg = MapCells(sid, step, spec.b0, ((0, 0, 0),), FORGED_SEQ)
        for f in wrong.encode(msg):
            run.forged.add(f)
            bus.publish(keys.cells_key(spec.run_id, sid), f)
    run.forged_at = step


# -- analysis -------------------------------------------------------------------------------------

def _own_keys(run: _Run) -> dict[str, str]:
    """Keys the agent under test publishes on -> the kind of value each must carry."""
    r, a = run.spec.run_id, run.agent
    if a == SUPPORTER_AGENT:
        out = {keys.cells_key(r, s): "cells" for s in run.spec.seeker_ids}
    else:
        out = {keys.request_key(r, a): "request", keys.ack_key(r, a): "ack"}
    out[keys.done_key(r, a)] = "done"
    return out


def _decode(run: _Run) -> tuple[list[tuple[_Seen, Any]], dict[str, int], list[str]]:
    """Every value the agent published (with its frame), rejections by reason, format problems."""
    spec = run.spec
    own = _own_keys(run)
    decoders: dict[str, Decoder] = {}
    values: list[tuple[_Seen, Any]] = []
    problems: list[str] = []
    rejected: dict[str, int] = defaultdict(int)
    want_type = {"cells": MapCells, "request": PathRequest, "ack": CellsAck, "done": StepDone}
    sysid = agent_sysid(run.agent)
    now = [0]
    for s in run.seen:
        kind = own.get(s.key)
        if kind is None or s.frame in run.forged:
            continue
        if len(s.frame) >= 10 and s.frame[0] == 0xFD and (s.frame[5], s.frame[6]) != (sysid, COMPANION_COMPID):
            problems.append(f"{s.key}: frame from sysid {s.frame[5]} compid {s.frame[6]}, expected {sysid}/"
                            f"{COMPANION_COMPID}")
        dec = decoders.setdefault(s.key, Decoder(flysend, cell_codec=spec.cell_codec(), map_size=spec.map_size,
                                                 signing=_recorded_signing(run.key, now),
                                                 on_reject=lambda reason, frame: rejected.__setitem__(
                                                     reason, rejected[reason] + 1)))
        now[0] = s.at
        for v in dec.feed(s.frame):
            if not isinstance(v, want_type[kind]):
                problems.append(f"{s.key}: carries {type(v).__name__}, expected {want_type[kind].__name__}")
                continue
            who = v.agent if isinstance(v, StepDone) else v.seeker
            expect = run.agent if kind != "cells" else keys.parse_key(s.key)[1]
            if who != expect:
                problems.append(f"{s.key}: {type(v).__name__} for agent {who}, expected {expect}")
                continue
            values.append((s, v))
    return values, dict(rejected), problems


def _covers(ack: CellsAck, seq: int) -> bool:
    if ack.seq == seq:
        return True
    i = (ack.seq - 1 - seq) % 65536
    return i < 32 and bool(ack.bitmap >> i & 1)


def _analyse(run: _Run) -> None:
    spec = run.spec
    values, rejected, problems = _decode(run)
    n_frames = sum(1 for s in run.seen if s.key in _own_keys(run) and s.frame not in run.forged)
    sec_fmt = "4 (messages) and 8 (signing)" if run.key else "4 (messages)"
    run.add("agent.message_format", n_frames > 0 and not rejected and not problems,
            f"{n_frames} frames on the agent's keys; rejected: {rejected or 'none'}"
            + (f"; {'; '.join(problems[:3])}" if problems else ""), sec_fmt)
    dones = [(s, v) for s, v in values if isinstance(v, StepDone)]
    _step_protocol(run, dones)
    if run.agent == SUPPORTER_AGENT:
        _supporter_checks(run, values)
    else:
        _seeker_checks(run, values, dones)
    if run.key is not None:
        _forgeries(run, values)
    rep = run.reports.get(run.agent)
    run.add("agent.final_report", rep is not None,
            f"report/{run.agent}: a JSON object with agent {run.agent}" + (" in an HMAC envelope" if run.key else "")
            if rep is not None else f"no valid final report on report/{run.agent}" + (
                " (JSON object with \"agent\"; with a key, {\"body\", \"mac\"})"), "6 (the end of a run)")


def _step_protocol(run: _Run, dones: list[tuple[_Seen, StepDone]]) -> None:
    bad = []
    ends: dict[int, list[StepStatus]] = defaultdict(list)
    for s, d in dones:
        if d.step > s.step and s.state == "running":
            bad.append(f"StepDone({d.step}) during step {s.step}, before its tick")
        if d.status in _END:
            ends[d.step].append(d.status)
    for k in run.ticks:
        if k not in ends:
            bad.append(f"no end-of-step report for step {k}")
    out_at = None
    for k in sorted(ends):
        st = ends[k][-1]
        if out_at is not None and st == StepStatus.OK:
            bad.append(f"OK at step {k} after ARRIVED/FAILED at step {out_at}")
        if st in (StepStatus.ARRIVED, StepStatus.FAILED) and out_at is None:
            out_at = k
    if run.agent != SUPPORTER_AGENT and run.spec.policy != "none":
        requested = {d.step for _, d in dones if d.status == StepStatus.REQUESTED}
        for k in run.ticks:
            if ends.get(k) and ends[k][-1] == StepStatus.OK and k not in requested:
                bad.append(f"step {k} ended OK without REQUESTED")
    run.add("agent.step_protocol", not bad,
            f"{len(run.ticks)} ticks, an end-of-step report for each" if not bad else "; ".join(bad[:4]),
            "5 (one step)")


def _seeker_checks(run: _Run, values: list[tuple[_Seen, Any]], dones: list[tuple[_Seen, StepDone]]) -> None:
    spec, sid = run.spec, run.agent
    goal = tuple(spec.team.seekers[sid - 1][1])
    reqs = [(s, v) for s, v in values if isinstance(v, PathRequest)]
    requested = sorted({d.step for _, d in dones if d.status == StepStatus.REQUESTED})
    bad = []
    by_step = defaultdict(list)
    for s, r in reqs:
        by_step[r.step].append(r)
        if r.goal != goal:
            bad.append(f"request of step {r.step} names goal {r.goal}, not {goal}")
        if not 0.0 <= r.epsilon <= 1.0:
            bad.append(f"epsilon {r.epsilon} outside [0, 1]")
        if r.step != s.step:
            bad.append(f"request for step {r.step} sent during step {s.step}")
    for k in requested:
        if k not in by_step:
            bad.append(f"REQUESTED at step {k} without a FLYSEND_PATH_REQUEST")
    run.add("agent.path_requests", bool(reqs) and not bad,
            f"{len(reqs)} path requests for {len(requested)} requesting steps, goal {goal}"
            if not bad else "; ".join(bad[:4]), "4.1 (FLYSEND_PATH_REQUEST) and 5")
    # Acks: every map-cell message with cells that reached the seeker, acknowledged in time; no false ones.
    sent = {}
    now = [0]
    dec = Decoder(flysend, cell_codec=spec.cell_codec(), map_size=spec.map_size,
                  signing=_recorded_signing(run.key, now))
    cells_key = keys.cells_key(spec.run_id, sid)
    for s in run.seen:
        if s.key == cells_key:
            now[0] = s.at
            for v in dec.feed(s.frame):
                if isinstance(v, MapCells) and v.cells and v.seq not in sent:
                    sent[v.seq] = s.step
    acks = [(s, v) for s, v in values if isinstance(v, CellsAck)]
    if spec.policy == "milp":
        late = spec.sc.params.ack_timeout
        missing = [q for q, k in sent.items()
                   if k + late < run.finished_at and not any(_covers(a, q) and s.step <= k + late + 1 for s, a in acks)]
        run.unacked = {q: sent[q] for q in missing}
        false = sorted({q for _, a in acks for q in [a.seq] + [(a.seq - 1 - i) % 65536 for i in range(32)
                        if a.bitmap >> i & 1] if q not in sent})
        run.add("agent.acks", not missing and not false and (acks or not sent),
                f"{len(sent)} map-cell messages with cells delivered, {len(acks)} FLYSEND_CELLS_ACK"
                + (f"; not acknowledged within {late} steps: seq {missing[:5]}" if missing else "")
                + (f"; acknowledges seq never delivered: {false[:5]}" if false else ""),
                "4.6 (FLYSEND_CELLS_ACK) and 9 (reliable delivery)")
    radio = run.radio
    out_steps = [k for k in run.ticks if run.outage[0] <= k <= run.outage[1]]
    survived = all(any(st in _END for st in [run.dones.get(k, {}).get(sid)]) for k in out_steps)
    run.add("agent.duplicate_and_late_messages", radio.get("frames_duplicated", 0) > 0
            and radio.get("frames_delayed", 0) > 0 and "agent.step_protocol" not in {c.name for c in run.report.failed()},
            f"the supporter's radio duplicated {radio.get('frames_duplicated', 0)} and delayed "
            f"{radio.get('frames_delayed', 0)} map-cell frames by one step; the seeker kept the step protocol",
            "9 (duplicates and late messages)")
    run.add("agent.silent_peer", survived and bool(out_steps),
            f"no map cells reached the seeker in steps {run.outage[0]}..{run.outage[1]}; "
            + ("it finished each of those steps" if survived else "it did not finish them"), "9 (a silent supporter)")


def _forgeries(run: _Run, values: list[tuple[_Seen, Any]]) -> None:
    """The agent went on after the forged FINISHED tick, and (a seeker) never acknowledged the forged cells."""
    acks = [a for _, a in values if isinstance(a, CellsAck)]
    forged_acked = any(_covers(a, FORGED_SEQ) for a in acks)
    after = [k for k in run.ticks if run.forged_at is not None and k > run.forged_at]
    kept_on = all(run.dones.get(k, {}).get(run.agent) in _END for k in after)
    # A receiver that let the forged frame's timestamp (30 s ahead) into its replay state drops the
    # honest map cells that follow: they go unacknowledged.
    lost = sorted(q for q, k in run.unacked.items() if run.forged_at is not None and k >= run.forged_at)
    ok = not forged_acked and kept_on and bool(after) and not lost
    run.add("agent.forgeries_ignored", ok,
            f"at step {run.forged_at}: an unsigned FINISHED tick and a MAP_CELLS signed with another key, "
            f"stamped {FORGED_AHEAD_S:g} s ahead; "
            + ("the agent went on" + (" and acknowledged neither" if run.agent != SUPPORTER_AGENT else "")
               if ok else
               "it acknowledged the forged seq" if forged_acked else "it stopped" if not kept_on else
               f"the honest map cells after it went unacknowledged (seq {lost[:5]}): did the forged timestamp "
               "enter the replay state before the signature was checked?" if lost else "it never got that far"),
            "8 (signing)")


def _supporter_checks(run: _Run, values: list[tuple[_Seen, Any]]) -> None:
    spec = run.spec
    cells = [(s, v) for s, v in values if isinstance(v, MapCells)]
    T = spec.sc.params.T
    B = spec.budget_bits
    per_period: dict[int, int] = defaultdict(int)
    wrong_b0 = [v for _, v in cells if v.b0 != spec.b0]
    for s, v in cells:
        per_period[v.step // T] += len(v.cells) * spec.b0
    worst = max(per_period.values(), default=0)
    over = {p: b for p, b in per_period.items() if B is not None and b > B}
    run.add("agent.budget", not over and not wrong_b0,
            f"B = {B} bits per {T}-step period (b0 = {spec.b0}); most sent in one period {worst} bits"
            + (f"; over budget in period(s) {sorted(over)[:5]} ({max(over.values())} bits)" if over else "")
            + (f"; {len(wrong_b0)} messages with b0 != {spec.b0}" if wrong_b0 else ""), "10 (the budget)")
    # One FLYSEND_MAP_CELLS per active seeker and step (possibly empty).
    per = defaultdict(int)
    for s, v in cells:
        per[(v.seeker, v.step)] += 1
    out_since: dict[int, int] = {}
    for k in sorted(run.dones):
        for a, st in run.dones[k].items():
            if a != SUPPORTER_AGENT and st in (StepStatus.ARRIVED, StepStatus.FAILED):
                out_since.setdefault(a, k)
    missing = [(sid, k) for k in run.ticks for sid in spec.seeker_ids
               if k < out_since.get(sid, 10**9) and per.get((sid, k), 0) == 0]
    dup = [key for key, n in per.items() if n > 1]
    run.add("agent.cells_every_step", not missing and not dup,
            f"{len(cells)} FLYSEND_MAP_CELLS messages" + (f"; none for (seeker, step) {missing[:4]}" if missing else "")
            + (f"; several for {dup[:4]}" if dup else ""), "5 (one step, step 4)")
