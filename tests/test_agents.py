"""The agent services in threads on one bus equal the in-process simulator, number for number."""
from __future__ import annotations

import threading

import pytest

from protocol.bus import MemoryBus
from protocol.vehicle_link import VehicleLink, VehicleObservation
from protocol.zenoh_config import ZenohEndpoint, free_tcp_port
from services.processes.agents import ClockService, RunSpec, SeekerService, SupporterService
from services.runtime.runs import make_transport
from services.runtime.config import load_config, trial_team
from services.core.simulator import run_simulation
from sim_vehicles.world import World


class WorldLink(VehicleLink):
    """A minimal in-process vehicle for service tests (the SITL links have their own suite)."""

    def __init__(self, world: World, agent: int, start, n: int, kind: str) -> None:
        self.world, self.agent, self.pos, self.n, self.kind = world, agent, start, n, kind
        self.pending = None
        self.path: list = []

    def connect(self, timeout_s: float = 10.0) -> None:
        pass

    def observe(self, step: int) -> VehicleObservation:
        if self.kind == "ugv" and self.pending is not None:
            self.pos, self.pending = self.pending, None
        elif self.kind == "uav" and self.path:
            self.pos, _ = self.world.air_move(self.pos, self.path.pop(0))
        return VehicleObservation(step, self.pos, self.world.sense(self.agent, step, self.pos, self.n))

    def move(self, cell) -> bool:
        new, ok = self.world.ground_move(self.pos, cell)
        self.pending = cell if ok else None
        return ok

    def set_path(self, cells) -> None:
        self.path = list(cells)

    def close(self) -> None:
        pass


def run_services(spec: RunSpec, bus_factory, out=None):
    world = World(spec.sc.occ, spec.sc.params.phi_obs)
    buses = []

    def bus():
        b = bus_factory()
        buses.append(b)
        return b

    clock = ClockService(spec, bus(), out, timeout_s=20, wire_log=out is not None)
    services = []
    if spec.policy != "none":
        services.append(SupporterService(spec, bus(), WorldLink(world, 0, spec.team.supporter, spec.sc.params.n_h, "uav"),
                                         timeout_s=20))
    for sid in spec.seeker_ids:
        start = spec.team.seekers[sid - 1][0]
        services.append(SeekerService(spec, sid, bus(), WorldLink(world, sid, start, spec.sc.params.n_s, "ugv"),
                                      timeout_s=20))
    return drive(clock, [s.run for s in services], lambda: [b.close() for b in buses])


def drive(clock, mains, close):
    """Run each of ``mains`` in a thread and the clock here; then ``close()``; fail on any error."""
    errors = []

    def wrap(fn):
        try:
            fn()
        except Exception as exc:  # noqa: BLE001 - reported by the test
            errors.append(exc)

    threads = [threading.Thread(target=wrap, args=(fn,), daemon=True) for fn in mains]
    for t in threads:
        t.start()
    try:
        res = clock.run()
    finally:
        for t in threads:
            t.join(20)
        close()
    assert not errors, errors
    return res


def same(a, b):
    assert [s.cost for s in a.seekers] == [s.cost for s in b.seekers]
    assert [s.steps for s in a.seekers] == [s.steps for s in b.seekers]
    assert [s.reached for s in a.seekers] == [s.reached for s in b.seekers]
    assert [s.cells_received for s in a.seekers] == [s.cells_received for s in b.seekers]
    assert [s.trajectory for s in a.seekers] == [s.trajectory for s in b.seekers]
    assert a.cells_sent == b.cells_sent and a.steps == b.steps
    assert a.supporter_trajectory == b.supporter_trajectory


@pytest.fixture(scope="module")
def maze():
    return load_config("configs/maze30.yaml")


@pytest.mark.parametrize("framework", ["ui", "fi0", "fi1", "milp0", "milp1"])
def test_services_on_a_memory_bus_equal_the_simulator(maze, framework):
    spec = RunSpec(maze, framework, 9, maze.team, None, f"t-{framework}")
    ref = run_simulation(maze, framework, 9, transport=make_transport(maze, framework, 9, maze.team))
    shared = MemoryBus()
    got = run_services(spec, lambda: shared)
    same(ref, got)


def test_services_on_zenoh_equal_the_simulator(maze, tmp_path):
    team = trial_team(maze, 1)
    spec = RunSpec(maze, "milp1", 6, team, 1, "tz")
    ref = run_simulation(maze, "milp1", 6, team=team, trial=1,
                         transport=make_transport(maze, "milp1", 6, team))
    port = free_tcp_port()
    first = []

    def factory():
        from protocol.zenoh_bus import ZenohBus

        if not first:
            first.append(1)
            return ZenohBus(ZenohEndpoint.peer_listening(port, gossip=True))
        # Every peer listens (port 0: any free one) so that gossip can mesh them.
        return ZenohBus(ZenohEndpoint(mode="peer", listen=("tcp/127.0.0.1:0",),
                                      connect=(f"tcp/127.0.0.1:{port}",), gossip=True))

    got = run_services(spec, factory, out=tmp_path)
    same(ref, got)
    assert (tmp_path / "wire.mcap").stat().st_size > 0
    assert (tmp_path / "result.json").exists()
