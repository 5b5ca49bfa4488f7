"""Crashed processes: a real `flysend launch` survives SIGKILL of any service or vehicle, and its
wire log survives SIGKILL of the recorder.

Each launch test starts the launcher as a subprocess, waits for the clock's progress line
``clock: step 10 recorded`` (never a sleep), SIGKILLs one child found in /proc by its
command line, and checks: exit 0, every seeker at its goal, result.json's ``restarts``
naming the killed process at a plausible step, the supervisor's restart line, the
restarted process appending to its log, and no live process carrying the test's token.
"""
from __future__ import annotations

import json
import os
import pickle
import queue
import re
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest

from protocol import keys
from protocol.codec import Decoder
from protocol.dialect import flysend
from protocol.errors import UserError
from protocol.ids import SUPPORTER_AGENT
from protocol.messages import MapCells, PathRequest, RunState, StepDone, StepStatus, StepTick
from protocol.wirelog_read import read_log, recover
from protocol import checkpoint
from services.processes.launch_plan import ProcessSpec
from services.processes.supervisor import Supervisor
from test_agents import WorldLink
from test_supervisor import live_with_token

ROOT = Path(__file__).resolve().parents[1]
CONFIG = "configs/terrain32.yaml"
KILL_AT = 10
LAUNCH_TIMEOUT_S = 150


def _ppid(pid: int) -> int | None:
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, ValueError, IndexError):
        return None


def _ancestors(pid: int) -> list[int]:
    out = []
    while (parent := _ppid(pid)) not in (None, 0, 1) and len(out) < 64:
        out.append(parent)
        pid = parent
    return out


# How each launched process is recognised in /proc (its argv, see services/processes/launch_plan.py).
PATTERNS = {"clock": "service clock", "supporter": "service supporter", "uav": "sitl uav"}


def pattern_of(name: str) -> str:
    if name in PATTERNS:
        return PATTERNS[name]
    if name.startswith("seeker"):
        return f"service seeker --seeker {name[6:]} "
    return f"sitl ugv --seeker {name[3:]} "


class Launch:
    """`flysend launch` as a subprocess; its merged output read line by line on a thread."""

    def __init__(self, out: Path, *extra: str) -> None:
        self.token = uuid.uuid4().hex
        self.out = out
        env = dict(os.environ, FLYSEND_TEST_TOKEN=self.token, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "services.commands.cli", "launch", "--config", CONFIG, "--framework", "milp1",
             "--budget-cells", "9", "--out", str(out), "--watchdog-s", str(LAUNCH_TIMEOUT_S), *extra],
            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.lines: list[str] = []
        self._q: queue.Queue[str | None] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line)
            self._q.put(line)
        self._q.put(None)

    def wait_for(self, regex: str, timeout: float = LAUNCH_TIMEOUT_S) -> re.Match:
        pat = re.compile(regex)
        limit = time.monotonic() + timeout
        while True:
            try:
                line = self._q.get(timeout=max(0.0, limit - time.monotonic()))
            except queue.Empty:
                raise AssertionError(f"no line matching {regex!r}; output:\n{self.text()[-4000:]}") from None
            if line is None:
                raise AssertionError(f"launcher ended before {regex!r}; output:\n{self.text()[-4000:]}")
            if m := pat.search(line):
                return m

    def pid_of(self, name: str) -> int:
        pat = pattern_of(name)
        for d in os.listdir("/proc"):
            # A process of the launch: forked by the launcher's fork server, or started by the launcher.
            if d.isdigit() and self.proc.pid in _ancestors(int(d)):
                try:
                    argv = " ".join(Path(f"/proc/{d}/cmdline").read_text().split("\0"))
                except OSError:
                    continue
                if pat in argv:
                    return int(d)
        raise AssertionError(f"no child process {name!r} ({pat!r})")

    def finish(self) -> int:
        try:
            rc = self.proc.wait(timeout=LAUNCH_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise
        # The reader thread has seen EOF once the launcher is gone and its pipe closed.
        while self._q.get() is not None:
            pass
        return rc

    def text(self) -> str:
        return "".join(self.lines)


def kill_mid_run(tmp_path: Path, name: str, *extra: str) -> tuple[Launch, int]:
    lau = Launch(tmp_path / "out", *extra)
    try:
        lau.wait_for(rf"^\[clock\] clock: step {KILL_AT} recorded")
        os.kill(lau.pid_of(name), signal.SIGKILL)
        rc = lau.finish()
    finally:
        if lau.proc.poll() is None:
            lau.proc.kill()
            lau.proc.wait()
    return lau, rc


@pytest.mark.timeout(LAUNCH_TIMEOUT_S + 30)
@pytest.mark.parametrize("name", ["supporter", "seeker2", "uav", "ugv1"])
def test_a_killed_process_is_restarted_and_the_run_completes(tmp_path, name):
    lau, rc = kill_mid_run(tmp_path, name)
    out = lau.out
    assert rc == 0, lau.text()[-4000:]
    res = json.loads((out / "result.json").read_text())
    assert res["all_reached"] and all(s["reached"] for s in res["seekers"])
    # The clock learnt of the restart (RESUMED from a service, VEHICLE_RESUMED via a vehicle's
    # companion) at a step after the kill and before the end.
    restarts = res["restarts"]
    assert [r["process"] for r in restarts] == [name], restarts
    assert isinstance(restarts[0]["step"], int) and KILL_AT < restarts[0]["step"] <= res["steps"], restarts
    assert f"flysend launch: {name} killed by SIGKILL; restarting it (1 of 3)" in lau.text()
    assert f"restarts: {name} (step {restarts[0]['step']})" in lau.text()
    # The restarted process appended to its predecessor's log and resumed from its checkpoint.
    log = (out / "logs" / f"{name}.log").read_text()
    assert log.count("ready") == 2 and "resumed from" in log, log
    assert (out / "state" / f"{name}.pkl").exists()
    assert live_with_token(lau.token) == []


@pytest.mark.timeout(LAUNCH_TIMEOUT_S + 30)
def test_a_killed_recorder_fails_the_run_and_its_wire_log_keeps_every_complete_step(tmp_path):
    # --grace-s 1: a service whose clock vanished may take a while to leave its Zenoh session.
    lau, rc = kill_mid_run(tmp_path, "clock", "--grace-s", "1")
    assert rc != 0
    assert "flysend launch: clock: killed by SIGKILL" in lau.text()
    assert "restarting it" not in lau.text()  # the main process is never restarted
    assert live_with_token(lau.token) == []
    out = lau.out
    assert not (out / "result.json").exists()
    logged = [int(m) for m in re.findall(r"clock: step (\d+) recorded", (out / "logs" / "clock.log").read_text())]
    assert logged and logged[-1] >= KILL_AT
    log = read_log(out / "wire.mcap")
    assert not log.complete and log.metadata["framework"] == "milp1"
    by_step: dict[int, list] = {}
    for r in log.records:
        by_step.setdefault(r.step, []).append(r)
    assert set(range(logged[-1] + 1)) <= set(by_step)

    from services.runtime.config import load_config
    from services.processes.agents import RunSpec

    sc = load_config(CONFIG)
    spec = RunSpec(sc, "milp1", 9, sc.team, None, "run")
    decoders: dict[str, Decoder] = {}
    agents = [SUPPORTER_AGENT, *spec.seeker_ids]
    for step in range(logged[-1] + 1):
        # What one lockstep step carries (docs/hil.md): the tick, every agent's report, and for
        # each active seeker its request, its REQUESTED and one map-cell message to it.
        got: dict[tuple, int] = {}
        for r in by_step[step]:
            if r.encoding != "mavlink2":
                continue  # the JSON channels: decoded twins, maps, scene, reports
            kind, ident = keys.parse_key(r.topic)
            if kind in ("tx", "rx"):
                continue  # vehicle-link copies: the lockstep tick to a vehicle is not the clock's
            dec = decoders.setdefault(r.topic, Decoder(flysend, cell_codec=spec.cell_codec(),
                                                       map_size=spec.map_size))
            for v in dec.feed(r.data):
                if isinstance(v, StepTick):
                    tag = ("tick", v.step, v.state)
                elif isinstance(v, StepDone):
                    assert v.agent == ident
                    tag = ("done", v.agent, v.step, v.status)
                elif isinstance(v, PathRequest):
                    tag = ("request", v.seeker, v.step)
                elif isinstance(v, MapCells):
                    tag = ("cells", v.seeker, v.step)
                else:
                    continue
                got[tag] = got.get(tag, 0) + 1
        assert got.get(("tick", step, RunState.RUNNING)) == 1, (step, got)
        ends = {a: st for (kind, a, s, st) in (t for t in got if t[0] == "done")
                if s == step and st in (StepStatus.OK, StepStatus.ARRIVED, StepStatus.FAILED)}
        assert set(ends) == set(agents), (step, got)
        for sid in spec.seeker_ids:
            if ends[sid] == StepStatus.OK:
                assert got.get(("request", sid, step)) == 1, (step, sid, got)
                assert got.get(("done", sid, step, StepStatus.REQUESTED)) == 1, (step, sid, got)
                assert got.get(("cells", sid, step)) == 1, (step, sid, got)
    # `flysend log recover` turns the killed file into a finished one with the same messages.
    n = recover(out / "wire.mcap", tmp_path / "recovered.mcap")
    again = read_log(tmp_path / "recovered.mcap")
    assert again.complete and n == len(log.records) == len(again.records)


# ---------------------------------------------------------------- the pieces, fast

def test_checkpoint_files_are_replaced_atomically(tmp_path, monkeypatch):
    ck = checkpoint.Checkpoint(tmp_path / "state", "seeker1")
    assert ck.load() is None
    ck.save({"step": 1})
    ck.save({"step": 2})
    assert ck.load() == {"step": 2} and ck.saves == 2 and ck.bytes > 0
    assert sorted(p.name for p in (tmp_path / "state").iterdir()) == ["seeker1.pkl"]  # no temporary left
    # A write that dies half-way leaves the previous checkpoint in place.

    def dying_replace(src, dst):
        raise KeyboardInterrupt

    monkeypatch.setattr(checkpoint.os, "replace", dying_replace)
    with pytest.raises(KeyboardInterrupt):
        ck.save({"step": 3})
    monkeypatch.undo()
    assert ck.load() == {"step": 2}
    checkpoint.clear(tmp_path / "state")
    assert list((tmp_path / "state").iterdir()) == []


def test_checkpoint_from_env_and_bad_files(tmp_path):
    assert checkpoint.Checkpoint.from_env("uav", {}) is None
    ck = checkpoint.Checkpoint.from_env("uav", {checkpoint.STATE_DIR_ENV: str(tmp_path)})
    assert ck.path == tmp_path / "uav.pkl" and not ck.resume
    assert checkpoint.Checkpoint.from_env("uav", {checkpoint.STATE_DIR_ENV: str(tmp_path),
                                                  checkpoint.RESUME_ENV: "1"}).resume
    ck.path.write_bytes(b"not a pickle")
    with pytest.raises(UserError, match="uav.pkl"):
        ck.load()
    ck.path.write_bytes(pickle.dumps({"format": checkpoint.FORMAT, "name": "ugv1", "state": {}}))
    with pytest.raises(UserError, match="not a format-1 checkpoint of uav"):
        ck.load()


CHILD = """\
import os, sys
name, mode, fifo = sys.argv[1:]
resumed = os.environ.get("FLYSEND_RESUME") == "1"
print(f"{name} start resumed={resumed}", flush=True)
if mode == "die-once" and not resumed:
    os.kill(os.getpid(), 9)
if mode == "always-die":
    sys.exit(3)
with open(fifo, "w") as f:  # the main process ends when we got here
    f.write("done")
"""


def _supervise(tmp_path, mode, max_restarts):
    import io

    script = tmp_path / "child.py"
    script.write_text(CHILD)
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    env = {"PYTHONUNBUFFERED": "1"}
    main = ProcessSpec("main", [sys.executable, "-c", f"print(open({str(fifo)!r}).read())"], env)
    child = ProcessSpec("child", [sys.executable, str(script), "child", mode, str(fifo)], env)
    stderr = io.StringIO()
    with Supervisor([main, child], tmp_path, main="main", stdout=io.StringIO(), stderr=stderr,
                    handle_signals=False, max_restarts=max_restarts, restart_env={"FLYSEND_RESUME": "1"},
                    grace_s=1) as sup:
        rc = sup.wait()
    return rc, stderr.getvalue(), sup, (tmp_path / "logs" / "child.log").read_text()


def test_supervisor_restarts_a_dead_child_with_the_restart_env(tmp_path):
    rc, err, sup, log = _supervise(tmp_path, "die-once", 2)
    assert rc == 0, err
    assert "flysend launch: child killed by SIGKILL; restarting it (1 of 2)" in err
    assert sup.restarts == [{"process": "child", "status": "killed by SIGKILL", "attempt": 1}]
    # the same log file, appended to; the restarted one was told to resume
    assert log == "child start resumed=False\nchild start resumed=True\n"


def test_supervisor_restarts_are_bounded(tmp_path):
    rc, err, sup, log = _supervise(tmp_path, "always-die", 2)
    assert rc == 1
    assert "restarting it (2 of 2)" in err and "restarting it (3 of" not in err
    assert "flysend launch: child: exited with status 3" in err  # out of restarts: the run fails
    assert [r["attempt"] for r in sup.restarts] == [1, 2]
    assert log.count("start") == 3


def test_the_main_process_is_never_restarted(tmp_path):
    import io

    env = {"PYTHONUNBUFFERED": "1"}
    main = ProcessSpec("main", [sys.executable, "-c", "import os; os.kill(os.getpid(), 9)"], env)
    stderr = io.StringIO()
    with Supervisor([main], tmp_path, main="main", stdout=io.StringIO(), stderr=stderr, handle_signals=False,
                    max_restarts=3) as sup:
        rc = sup.wait()
    assert rc != 0 and sup.restarts == [] and "restarting" not in stderr.getvalue()


# ---------------------------------------------------------------- the re-synchronisation, in process

class Crash(Exception):
    """Stands for SIGKILL inside a service thread."""


class StepLink(WorldLink):
    """An in-process vehicle with the SITL's lockstep contract: a repeated observe(k) answers again
    without moving (the test_agents WorldLink would move again)."""

    def __init__(self, world, agent: int, start, n: int, kind: str) -> None:
        super().__init__(world, agent, start, n, kind)
        self.last = None

    def observe(self, step: int):
        if self.last is None or self.last.step != step:
            self.last = super().observe(step)
        return self.last


def _arm(svc, where: str, step: int) -> None:
    """Make ``svc`` raise Crash (once) at ``where`` in step ``step``."""
    fired: list[bool] = []

    def once(hit: bool) -> None:
        if hit and not fired:
            fired.append(True)
            raise Crash

    if where == "observe":  # at the start of the step, before anything of it was sent
        orig = svc.link.observe
        svc.link.observe = lambda k: once(k == step) or orig(k)
    elif where == "receive":  # a seeker that sent its request and waits for the supporter's cells
        orig = svc._receive_until_supporter_done
        svc._receive_until_supporter_done = lambda k: once(k == step) or orig(k)
    elif where == "after_cells":  # a seeker that merged a step's map cells (from ``step`` on): they die with it
        at_save = [0]
        orig_end = svc._end_step

        def end(k, st) -> None:
            at_save[0] = svc.seeker.cells_received
            orig_end(k, st)

        svc._end_step = end
        orig = svc.link.move
        svc.link.move = lambda c: once(svc.observed >= step and svc.seeker.cells_received > at_save[0]) or orig(c)
    elif where == "set_path":  # the supporter after sending the step's cells, before its checkpoint
        orig = svc.link.set_path
        svc.link.set_path = lambda cells: once(svc.observed == step) or orig(cells)
    elif where == "after_save":  # checkpoint written, report not yet published
        orig = svc.clock.done
        ends = (StepStatus.OK, StepStatus.ARRIVED, StepStatus.FAILED)
        svc.clock.done = lambda k, st=None: once(k == step and st in ends) or orig(k, st)
    else:
        raise ValueError(where)


def run_with_a_crash(spec, state_dir: Path, victim: str, where: str, step: int, wire: list | None = None):
    """``wire``: if given, gets a subscription to every map-cells key (what the radio carried)."""
    from protocol.bus import MemoryBus
    from services.processes.agents import ClockService, SeekerService, SupporterService
    from sim_vehicles.world import World

    sc = spec.sc
    bus = MemoryBus()
    if wire is not None:
        wire.append(bus.subscribe(f"{keys.run_prefix(spec.run_id)}/seeker/*/cells"))
    world = World(sc.occ, sc.params.phi_obs)
    logged: list[str] = []
    clock = ClockService(spec, bus, None, timeout_s=20, wire_log=False, log=logged.append)

    def make(name: str, link, resume: bool):
        ck = checkpoint.Checkpoint(state_dir, name, resume=resume)
        if name == "supporter":
            return SupporterService(spec, bus, link, timeout_s=20, checkpoint=ck)
        return SeekerService(spec, int(name[6:]), bus, link, timeout_s=20, checkpoint=ck)

    links = {"supporter": StepLink(world, 0, spec.team.supporter, sc.params.n_h, "uav")}
    for sid in spec.seeker_ids:
        links[f"seeker{sid}"] = StepLink(world, sid, spec.team.seekers[sid - 1][0], sc.params.n_s, "ugv")
    crashed: list[str] = []

    def main(name: str) -> None:
        svc = make(name, links[name], False)
        if name == victim:
            _arm(svc, where, step)
        try:
            svc.run()
        except Crash:
            crashed.append(name)
            svc.inbox.close()  # the process is gone: so is its subscription
            make(name, links[name], True).run()

    from test_agents import drive

    res = drive(clock, [lambda n=n: main(n) for n in links], bus.close)
    assert crashed == ([victim] if victim else [])
    return res, clock, logged


@pytest.fixture(scope="module")
def maze_ref():
    from services.processes.agents import RunSpec
    from services.runtime.runs import make_transport
    from services.runtime.config import load_config
    from services.core.simulator import run_simulation

    sc = load_config("configs/maze30.yaml")
    spec = RunSpec(sc, "milp1", 9, sc.team, None, "restarts")
    return spec, run_simulation(sc, "milp1", 9, transport=make_transport(sc, "milp1", 9, sc.team))


def _same(a, b) -> None:
    assert [s.cost for s in a.seekers] == [s.cost for s in b.seekers]
    assert [s.trajectory for s in a.seekers] == [s.trajectory for s in b.seekers]
    assert [s.cells_received for s in a.seekers] == [s.cells_received for s in b.seekers]
    assert a.cells_sent == b.cells_sent and a.steps == b.steps
    assert a.supporter_trajectory == b.supporter_trajectory


@pytest.mark.parametrize("victim,where", [
    ("supporter", "observe"), ("supporter", "set_path"), ("supporter", "after_save"),
    ("seeker1", "observe"), ("seeker1", "after_save"),
])
def test_a_restart_that_loses_nothing_gives_the_uninterrupted_run(maze_ref, tmp_path, victim, where):
    """Killed before anything of the step left, or after its checkpoint, or (the supporter) after
    sending cells it then sends again under the same seqs: the run's numbers are unchanged."""
    spec, ref = maze_ref
    res, clock, logged = run_with_a_crash(spec, tmp_path, victim, where, 5)
    _same(ref, res)
    assert clock.restarts == [{"process": victim, "step": 5}], logged


def _wire_bits(sub, spec) -> dict[int, int]:
    """Bits per period of the map-cell frames the radio carried (cells x b0, from their headers)."""
    from protocol.codec import map_cells_header

    per: dict[int, int] = {}
    for _key, frame in sub.drain():
        _seeker, step, _seq, b0, count = map_cells_header(frame)
        per[step // spec.sc.params.T] = per.get(step // spec.sc.params.T, 0) + count * b0
    return per


def test_a_supporter_killed_between_sending_and_checkpointing_never_spends_a_budget_twice(maze_ref, tmp_path):
    """Killed right after sending step 5's cells, before its end-of-step checkpoint: the restarted
    supporter comes back from the write-ahead checkpoint of step 5 and does not send them again, so
    every period's bits on the wire stay within B and equal the uninterrupted run's."""
    spec, ref = maze_ref
    clean: list = []
    ref2, _clock, _ = run_with_a_crash(spec, tmp_path / "clean", "", "observe", 5, wire=clean)
    crashed: list = []
    res, clock, logged = run_with_a_crash(spec, tmp_path / "crash", "supporter", "set_path", 5, wire=crashed)
    _same(ref, res)
    assert clock.restarts == [{"process": "supporter", "step": 5}], logged
    want, got = _wire_bits(clean[0], spec), _wire_bits(crashed[0], spec)
    assert want[5 // spec.sc.params.T] > 0  # step 5 did send cells
    assert max(got.values()) <= spec.budget_bits
    assert got == want


@pytest.mark.parametrize("where", ["receive", "after_cells"])
def test_a_seeker_killed_mid_step_still_reaches_its_goal(maze_ref, tmp_path, where):
    """Killed after its request left (the supporter may have decided with it, and its cells may reach
    the dead process or the new one), or after merging cells that die with it: the run completes;
    cells that died with it come back by reliable delivery (no ack: they return to the candidates)."""
    spec, ref = maze_ref
    res, clock, _ = run_with_a_crash(spec, tmp_path, "seeker2", where, 5)
    assert res.all_reached
    assert [r["process"] for r in clock.restarts] == ["seeker2"] and clock.restarts[0]["step"] >= 5
    if where == "after_cells":
        assert res.extra["link"]["cells_resent"] > 0


# ---------------------------------------------------------------- vehicle checkpoints

@pytest.mark.parametrize("kind", ["uav", "ugv"])
def test_a_restored_vehicle_carries_on_exactly_where_the_original_was(kind):
    """vehicle_state -> pickle -> restore_vehicle into a freshly built vehicle: a repeated tick is
    answered as before, and the next ticks (the mission / guided target in flight) move both alike."""
    from protocol.ids import agent_sysid
    from services.runtime.config import load_config
    from sim_vehicles.links import InProcessVehicleLink
    from sim_vehicles.sitl import restore_vehicle, scenario_cell_frame, vehicle_state
    from sim_vehicles.vehicle import SimVehicle
    from sim_vehicles.world import World

    sc = load_config("configs/maze30.yaml")
    p = sc.params
    agent = 0 if kind == "uav" else 1
    start = sc.team.supporter if kind == "uav" else sc.team.seekers[0][0]

    def build():
        return SimVehicle(kind, agent_sysid(agent), World(sc.occ, p.phi_obs), start,
                          p.n_h if kind == "uav" else p.n_s, scenario_cell_frame(sc), phi_max=p.phi_max)

    a = build()
    link = InProcessVehicleLink(a)
    link.connect()
    link.observe(0)
    if kind == "uav":
        x, y = start
        link.set_path([(x + 1, y), (x + 2, y), (x + 3, y), (x + 3, y + 1), (x + 3, y + 2)])
    for k in range(1, 3):
        link.observe(k)
    if kind == "ugv":
        obs = link.observe(2)
        free = [c for c in [(obs.position[0] + 1, obs.position[1]), (obs.position[0], obs.position[1] + 1),
                            (obs.position[0] - 1, obs.position[1]), (obs.position[0], obs.position[1] - 1)]
                if 0 <= c[0] < sc.width and 0 <= c[1] < sc.height and sc.occ[c[1], c[0]] <= p.phi_obs]
        assert link.move(free[0])
    b = build()
    restore_vehicle(b, pickle.loads(pickle.dumps(vehicle_state(a))), 0.0)
    assert vehicle_state(b) == vehicle_state(a)
    other = InProcessVehicleLink(b)
    again = other.observe(2)  # the repeated tick: the same answer, no motion
    assert (again.position, again.patch) == (link.observe(2).position, link.observe(2).patch)
    seen = {again.position}
    for k in range(3, 7):
        oa, ob = link.observe(k), other.observe(k)
        assert (oa.position, oa.patch) == (ob.position, ob.patch), k
        seen.add(ob.position)
    assert len(seen) > 1  # the restored vehicle moved on (mission / guided target kept)
    assert vehicle_state(b) == vehicle_state(a)


def test_the_launcher_adds_restarts_the_clock_never_heard_of(tmp_path):
    from services.processes.launch_plan import reconcile_restarts

    result = tmp_path / "result.json"
    result.write_text(json.dumps({"all_reached": True, "restarts": [{"process": "seeker2", "step": 11}]}))
    performed = [{"process": "seeker2", "status": "killed by SIGKILL", "attempt": 1},
                 {"process": "ugv1", "status": "killed by SIGKILL", "attempt": 1}]
    data = reconcile_restarts(result, performed)
    assert data["restarts"] == [{"process": "seeker2", "step": 11}, {"process": "ugv1", "step": None}]
    assert json.loads(result.read_text()) == data
    assert reconcile_restarts(result, performed) == data  # nothing more to add


def test_a_vehicle_call_that_fails_once_is_repeated_after_a_new_hello(maze_ref, tmp_path, monkeypatch):
    """What a mission upload to a just-restarted UAV looks like (it answers MISSION_ERROR to items of an
    upload it no longer knows): the supporter reconnects and uploads again; nothing else changes."""
    from protocol.vehicle_link import VehicleLinkError
    from services.processes.agents import SupporterService

    spec, ref = maze_ref
    calls = {"connect": 0, "failed": 0}
    real_init = SupporterService.__init__

    def init(self, *a, **kw):
        real_init(self, *a, **kw)
        link, orig_set, orig_connect = self.link, self.link.set_path, self.link.connect

        def set_path(cells):
            if self.observed == 5 and not calls["failed"]:
                calls["failed"] += 1
                raise VehicleLinkError("mission upload failed: refused by the vehicle: MAV_MISSION_RESULT 1")
            orig_set(cells)

        def connect(timeout_s=10.0):
            calls["connect"] += 1
            orig_connect(timeout_s)

        link.set_path, link.connect = set_path, connect

    monkeypatch.setattr(SupporterService, "__init__", init)
    res, clock, _ = run_with_a_crash(spec, tmp_path, None, "", 0)
    _same(ref, res)
    assert calls == {"connect": 1, "failed": 1} and clock.restarts == []
