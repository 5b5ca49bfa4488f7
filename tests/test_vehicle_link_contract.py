"""One contract for both vehicle links: in-process and MAVLink 2 over UDP to a `flysend sitl` process.

The UDP side runs real ``flysend sitl`` subprocesses (one UAV, one UGV) on free
loopback ports, started once per module; each test reboots its vehicle
(MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN) so that it starts from the power-on state.
The oracle is the ground truth: ``World.sense`` and the motion rules.
"""
from __future__ import annotations

import os
import random
import select
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from protocol.codec import frame_info
from protocol.mavlink_link import MavlinkVehicleLink
from protocol.vehicle_link import VehicleLinkError
from services.runtime.config import load_config
from sim_vehicles.links import InProcessVehicleLink
from sim_vehicles.mapio import GridMap, save_map
from sim_vehicles.sitl import scenario_cell_frame
from sim_vehicles.vehicle import SimVehicle
from sim_vehicles.world import MOVES_4, MOVES_8, World

pytestmark = pytest.mark.timeout(60)

ROOT = Path(__file__).resolve().parents[1]
W, H = 12, 10
MSG_MISSION_COUNT = 44

# 0-indexed. Seeker 1 starts at (2, 4): east (3, 4) is an obstacle, north (2, 5) is free.
OBSTACLES = [(3, 4)] + [(6, y) for y in range(2, 8)]
CONFIG = """\
name: contract
map: contract.yaml
params: {n_s: 3, n_h: 5}
team:
  supporter: [4, 4]
  seekers:
    - {start: [3, 5], goal: [11, 9]}
    - {start: [2, 9], goal: [11, 2]}
"""


@pytest.fixture(scope="module")
def scenario(tmp_path_factory):
    d = tmp_path_factory.mktemp("contract")
    occ = np.zeros((H, W), dtype=np.int16)
    for x, y in OBSTACLES:
        occ[y, x] = 100
    occ[0, 11] = 40  # a costly but traversable cell
    save_map(GridMap(occ, resolution=2.0, origin=(-3.0, 1.0, 0.0)), d / "contract.yaml")
    (d / "contract.cfg.yaml").write_text(CONFIG)
    sc = load_config(d / "contract.cfg.yaml")
    return d / "contract.cfg.yaml", sc, scenario_cell_frame(sc)


def _spawn_sitl(config: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "services.commands.cli", "sitl", *args, "--config", str(config),
                             "--link", "udpin:127.0.0.1:0", "--lockstep"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})


def _ready(proc: subprocess.Popen, args) -> tuple[subprocess.Popen, str]:
    """Wait for the sitl's ready line (stdout, no sleeping); its udpin URL."""
    ready, _, _ = select.select([proc.stdout], [], [], 30)
    line = proc.stdout.readline() if ready else ""
    if " ready on " not in line:
        proc.kill()
        raise RuntimeError(f"sitl {args} did not start: {line!r} {proc.stderr.read()}")
    return proc, line.split()[-1]


@pytest.fixture(scope="module")
def sitl(scenario):
    config = scenario[0]
    spawned = {"uav": _spawn_sitl(config, "uav"), "ugv": _spawn_sitl(config, "ugv", "--seeker", "1")}
    try:
        # Both start at once; each is ready when it prints its line.
        yield {kind: _ready(proc, kind)[1] for kind, proc in spawned.items()}
    finally:
        for proc in spawned.values():
            proc.terminate()
        for proc in spawned.values():
            out, _ = proc.communicate(timeout=10)
            assert proc.returncode == 0 and "stopped" in out


def _vehicle(scenario, kind: str) -> SimVehicle:
    _, sc, frame = scenario
    world = World(sc.occ, phi_obs=sc.params.phi_obs)
    if kind == "uav":
        return SimVehicle("uav", 1, world, sc.team.supporter, sc.params.n_h, frame, agent=0)
    return SimVehicle("ugv", 2, world, sc.team.seekers[0][0], sc.params.n_s, frame, agent=1)


class Harness:
    """A connected link plus what the test needs to check it."""

    def __init__(self, link, vehicle: SimVehicle, frames: list) -> None:
        self.link, self.frames = link, frames
        self.world, self.start, self.n, self.agent = vehicle.world, vehicle.start, vehicle.n_sense, vehicle.agent

    def mission_counts(self) -> int:
        return sum(1 for d, f in self.frames if d == "out" and frame_info(f).msgid == MSG_MISSION_COUNT)

    def oracle(self, step: int, pos):
        return self.world.sense(self.agent, step, pos, self.n)


def _make(kind_of_link: str, scenario, request, kind: str, clock=None) -> Harness:
    frames: list = []
    tap = lambda d, f: frames.append((d, bytes(f)))  # noqa: E731
    vehicle = _vehicle(scenario, kind)
    if kind_of_link == "inprocess":
        link = InProcessVehicleLink(vehicle, tap=tap, **({} if clock is None else {"clock": clock}))
    else:
        url = request.getfixturevalue("sitl")[kind].replace("udpin", "udpout")
        link = MavlinkVehicleLink(url, sysid=vehicle.sysid, cell_frame=vehicle.frame, agent=vehicle.agent,
                                  tap=tap, timeout_s=5.0)
        request.addfinalizer(link.close)
        link.connect()
        link.reboot_vehicle()
    link.connect()
    frames.clear()
    return Harness(link, vehicle, frames)


@pytest.fixture(params=["inprocess", "udp"])
def make(request, scenario):
    return lambda kind: _make(request.param, scenario, request, kind)


# -- the contract -----------------------------------------------------------------


@pytest.mark.parametrize("kind", ["uav", "ugv"])
def test_connect_then_observe_gives_start_cell_and_true_patch(make, kind):
    h = make(kind)
    assert h.link.connected
    obs = h.link.observe(0)
    assert obs.step == 0 and obs.position == h.start
    assert obs.patch == h.oracle(0, h.start)
    assert obs.patch.width == obs.patch.height == h.n  # the start is not near an edge
    # A repeated tick (a retry) reports the same without moving.
    assert h.link.observe(0) == obs


def test_ugv_move_accepted_and_refused(make):
    h = make("ugv")
    link = h.link
    x, y = link.observe(0).position
    assert (x, y) == (2, 4)
    assert not h.world.traversable((3, 4))
    assert link.move((3, 4)) is False                      # obstacle
    assert link.observe(1).position == (2, 4)
    assert any("(4, 5): obstacle" in t for t in link.statustext)  # named 1-indexed
    assert link.move((3, 5)) is False                      # diagonal
    assert any("(4, 6): not a neighbour" in t for t in link.statustext)
    assert link.move((2, 6)) is False                      # two cells away
    assert link.move((-1, 4)) is False                     # off the map
    assert link.observe(2).position == (2, 4)
    assert link.move((2, 5)) is True
    obs = link.observe(3)
    assert obs.position == (2, 5) and obs.patch == h.oracle(3, (2, 5))
    assert link.move((2, 5)) is True                       # hold
    assert link.observe(4).position == (2, 5)
    assert link.move((1, 5)) is True and link.move((2, 4)) is True  # the last command wins
    assert link.observe(5).position == (2, 4)


def _walk(rng: random.Random, start, n: int, moves=MOVES_8):
    path, pos = [], start
    while len(path) < n:
        dx, dy = rng.choice(moves)
        nxt = (pos[0] + dx, pos[1] + dy)
        if 0 <= nxt[0] < W and 0 <= nxt[1] < H:
            path.append(nxt)
            pos = nxt
    return path


def test_uav_flies_exactly_the_given_cells_one_per_tick(make):
    h = make("uav")
    link = h.link
    assert link.observe(0).position == h.start
    path = _walk(random.Random(3), h.start, 12)
    path[4] = path[3]  # a hover: the same cell twice
    path[5:] = _walk(random.Random(4), path[4], 7)
    link.set_path(path)
    for k in range(1, len(path) + 1):
        obs = link.observe(k)
        assert obs.position == path[k - 1], k
        assert obs.patch == h.oracle(k, path[k - 1])
        assert obs.mission_seq == (k if k < len(path) else None)
        link.set_path(path[k:])          # the mission already continues with these: no upload
    assert h.mission_counts() == 1 and link.uploads == 1
    assert link.observe(len(path) + 1).position == path[-1]  # holds at the end


def test_uav_path_reset_midway_reuploads_only_then(make):
    h = make("uav")
    link = h.link
    link.observe(0)
    first = _walk(random.Random(7), h.start, 8)
    link.set_path(first)
    link.set_path(first)                  # same path again: nothing to do
    for k in (1, 2, 3):
        assert link.observe(k).position == first[k - 1]
        link.set_path(first[k:])
    assert h.mission_counts() == 1
    second = _walk(random.Random(8), first[2], 5)
    link.set_path(second)
    assert h.mission_counts() == 2 and link.uploads == 2
    for k, cell in enumerate(second, start=4):
        assert link.observe(k).position == cell
        link.set_path(second[k - 3:])
    assert h.mission_counts() == 2
    link.set_path([])                     # nothing more: hold
    pos = link.observe(10).position
    assert pos == second[-1] and link.observe(11).position == pos


def test_uav_set_path_rejects_cells_off_the_map(make):
    h = make("uav")
    with pytest.raises(ValueError, match="off the"):
        h.link.set_path([(W, 0)])


def _scripted(link, kind: str, seed: int, steps: int = 15):
    """Observations of a seeded random command sequence."""
    rng = random.Random(seed)
    out = [link.observe(0)]
    for k in range(1, steps + 1):
        pos = out[-1].position
        if kind == "ugv":
            dx, dy = rng.choice(MOVES_8)  # diagonals are refused, obstacles too
            out.append(("move", link.move((pos[0] + dx, pos[1] + dy))))
        elif k % 5 == 1:
            link.set_path([c for c in _walk(rng, pos, 6)])
        out.append(link.observe(k))
    return out


@pytest.mark.parametrize("kind", ["uav", "ugv"])
def test_same_seed_same_observations_on_both_links(scenario, request, kind):
    runs = [_scripted(_make(which, scenario, request, kind).link, kind, seed=11) for which in ("inprocess", "udp")]
    assert runs[0] == runs[1]
    assert _scripted(_make("inprocess", scenario, request, kind).link, kind, seed=11) == runs[0]
    # ... and they are the ground truth: each patch is the true window at the reported cell.
    v = _vehicle(scenario, kind)
    prev = v.start
    for o in runs[0]:
        if isinstance(o, tuple):
            continue
        assert o.patch == v.world.sense(v.agent, o.step, o.position, v.n_sense)
        d = (o.position[0] - prev[0], o.position[1] - prev[1])
        assert d == (0, 0) or d in (MOVES_4 if kind == "ugv" else MOVES_8)
        assert kind == "uav" or v.world.traversable(o.position)
        prev = o.position


def test_timeout_raises_vehicle_link_error(scenario):
    link = MavlinkVehicleLink("udpout:127.0.0.1:9", sysid=1, cell_frame=scenario[2], timeout_s=0.3, retry_s=0.1)
    with link, pytest.raises(VehicleLinkError, match="no HEARTBEAT"):
        link.connect(timeout_s=0.3)


@pytest.mark.parametrize("kind", ["uav", "ugv"])
def test_in_process_frames_are_the_same_bytes_every_run(scenario, request, kind):
    runs = []
    for _ in range(2):
        ticks = iter(range(10**6))
        h = _make("inprocess", scenario, request, kind, clock=lambda: next(ticks) * 0.01)  # a virtual clock
        _scripted(h.link, kind, seed=5, steps=8)
        runs.append(list(h.frames))
    assert runs[0] == runs[1]
    assert {d for d, _ in runs[0]} == {"in", "out"}
    assert all(f[0] == 0xFD for _, f in runs[0])  # MAVLink 2 only
