"""The start of a run: the clock ticks step 0 on an explicit READY from every agent it expects.

Issue 14, item 1: the clock used to count subscription tokens on its tick key, so any local
process subscribed to ``flysend/**`` before the agents stood in for a missing agent, the clock
ticked step 0 before that agent listened, and the run hung there. Now each agent, once it is
subscribed and its outputs reach their named consumers, says READY (a FLYSEND_STEP_DONE, signed
when signing is on); the clock waits for those by identity and for a bounded time.
"""
from __future__ import annotations

import itertools
import subprocess
import sys
import threading

import pytest

from protocol import keys
from protocol.codec import Codec
from protocol.dialect import flysend
from protocol.ids import COMPANION_COMPID, agent_sysid
from protocol.messages import StepDone, StepStatus
from protocol.signing import SigningConfig
from protocol.zenoh_bus import ZenohBus
from protocol.zenoh_config import ZenohEndpoint, free_tcp_port
from services.core.simulator import run_simulation
from services.processes.agents import (CLOCK_NAME, ClockService, RunSpec, SeekerService, ServiceError,
                                       SupporterService, process_name)
from services.runtime.config import load_config
from services.runtime.runs import make_transport
from sim_vehicles.world import World
from test_agents import WorldLink, same

KEY = bytes(range(32))


def signing() -> SigningConfig:
    ticks = itertools.count(1)
    return SigningConfig(KEY, 0, lambda: next(ticks))


@pytest.fixture(scope="module")
def maze():
    return load_config("configs/maze30.yaml")


def member(port: int, name: str | None) -> ZenohBus:
    return ZenohBus(ZenohEndpoint(mode="peer", listen=("tcp/127.0.0.1:0",), connect=(f"tcp/127.0.0.1:{port}",),
                                  gossip=True, connect_timeout_s=20), name=name)


def readies(frames, spec: RunSpec) -> set[int]:
    """Agents whose READY the foreign subscriber has seen so far."""
    from protocol.codec import Decoder

    dec = Decoder(flysend, cell_codec=spec.cell_codec(), map_size=spec.map_size)
    out = set()
    for key, frame in frames:
        kind, agent = keys.parse_key(key)
        if kind == "done":
            out |= {v.agent for v in dec.feed(frame) if isinstance(v, StepDone) and v.status == StepStatus.READY}
    return out


@pytest.mark.parametrize("signed", [False, True])
def test_a_foreign_subscriber_joined_before_the_agents_neither_hangs_nor_changes_the_run(maze, signed):
    run_id = f"foreign{int(signed)}"
    spec = RunSpec(maze, "milp1", 9, maze.team, None, run_id)
    ref = run_simulation(maze, "milp1", 9, transport=make_transport(maze, "milp1", 9, maze.team))
    port = free_tcp_port()
    buses = [ZenohBus(ZenohEndpoint.peer_listening(port, gossip=True), name=CLOCK_NAME)]
    clock = ClockService(spec, buses[0], None, timeout_s=30, wire_log=False, signing=signing() if signed else None)
    # The foreign process: the project's own bus class, on flysend/**, there before any agent.
    foreign = member(port, None)
    buses.append(foreign)
    seen = foreign.subscribe("flysend/**")
    if signed:  # it also claims that the last seeker is ready (unsigned: the clock must not believe it)
        forger = Codec(flysend, agent_sysid(3), COMPANION_COMPID, cell_codec=spec.cell_codec())
        done3 = keys.done_key(run_id, 3)
        foreign.wait_for_subscribers(done3, 1, 20)
        for frame in forger.encode(StepDone(3, 0, StepStatus.READY)):
            foreign.publish(done3, frame)
    world = World(maze.occ, maze.params.phi_obs)
    errors: list[Exception] = []
    result: list = []

    def wrap(fn):
        def run():
            try:
                fn()
            except Exception as exc:  # noqa: BLE001 - reported below
                errors.append(exc)
        return threading.Thread(target=run, daemon=True)

    def service(agent: int):
        bus = member(port, process_name(agent))
        buses.append(bus)
        kw = dict(timeout_s=30, signing=signing() if signed else None, checkpoint=None)
        if agent == 0:
            return SupporterService(spec, bus, WorldLink(world, 0, spec.team.supporter, maze.params.n_h, "uav"), **kw)
        start = spec.team.seekers[agent - 1][0]
        return SeekerService(spec, agent, bus, WorldLink(world, agent, start, maze.params.n_s, "ugv"), **kw)

    threads = [wrap(lambda: result.append(clock.run()))]
    try:
        threads[0].start()
        first = [service(a) for a in spec.agents[:-1]]
        for svc in first:
            threads.append(wrap(svc.run))
            threads[-1].start()
        # Every seeker but the last has said READY (the foreign subscriber hears it too; the supporter
        # waits for the last seeker's inbox before it can): every agent but the last is subscribed, so the
        # old clock, counting tokens on its tick key, would tick step 0 now, before the last seeker exists.
        heard: list = []
        while readies(heard, spec) < set(spec.agents[1:-1]):
            heard.append(seen.get(30))
        last = service(spec.agents[-1])
        threads.append(wrap(last.run))
        threads[-1].start()
        for t in threads:
            t.join(120)
        assert not errors, errors
        assert all(not t.is_alive() for t in threads)
    finally:
        for b in reversed(buses):
            b.close()
    same(ref, result[0])


def test_the_clock_names_the_agents_that_never_said_ready(maze, run_id):
    spec = RunSpec(maze, "milp1", 9, maze.team, None, run_id)
    port = free_tcp_port()
    with ZenohBus(ZenohEndpoint.peer_listening(port), name=CLOCK_NAME) as bus, member(port, None) as foreign:
        foreign.subscribe("flysend/**")
        clock = ClockService(spec, bus, None, timeout_s=30, ready_timeout_s=0.5, wire_log=False)
        with pytest.raises(ServiceError) as info:
            clock.run()
    msg = str(info.value)
    assert msg == "clock: no READY from supporter, seeker1, seeker2, seeker3 within 0.5 s " \
                  "(not started, or not on this bus?)", msg


def test_a_clock_alone_exits_with_one_line_naming_the_missing_agents(tmp_path):
    done = subprocess.run([sys.executable, "-m", "services.commands.cli", "service", "clock",
                           "--config", "configs/terrain32.yaml", "--framework", "fi1", "--out", str(tmp_path),
                           "--zenoh-listen", f"tcp/127.0.0.1:{free_tcp_port()}", "--timeout-s", "0.5"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode != 0
    assert done.stderr.count("\n") == 1 and "Traceback" not in done.stderr, done.stderr
    assert "no READY from supporter, seeker1, seeker2, seeker3 within 0.5 s" in done.stderr, done.stderr
