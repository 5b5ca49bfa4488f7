"""``flysend bench``: how fast the simulator runs on this machine (benchmarks, not tests).

One invocation measures, on one machine in one process (plus a small worker pool):

* ``frameworks`` — wall time per trial of every framework on each shipped map
  (``run_one`` through the real frames, no wire log, the config's budget);
* ``step_parts`` — per step, the supporter's parts (VoI maps of eqs. 12-14,
  the MILP allocation of eq. 15, cell selection, exploration of eqs. 7-11) and
  its whole ``step``, and a seeker's planning (eq. 1 costs + the A* of eq. 4);
* ``scaling`` — per-step times on generated terrains of 64..1024 cells a side
  and teams of 3..50 seekers (MILP1, a fixed number of steps each), split into
  the seekers' planning (``Seeker.plan``: the incremental planner, eq. 4, with
  eqs. 5-6), VoI (eqs. 12-14), allocation (eq. 15) and bookkeeping (the rest
  of the step: sensing, frames, cell selection, exploration, moves); the first
  step (the planners' initial searches) is reported apart;
* ``sweep`` — runs and trials per second of a sweep on a process pool
  (``services.experiments.sweep.run_sweep`` when it is there, else a plain pool),
  and the issue-12 target's sweep: MILP1 on terrain32 only;
* ``startup`` — ``flysend run`` on the paper's team as a whole process, with
  ``PYTHONDONTWRITEBYTECODE=1``, from a copy of the sources with the install's
  ``.pyc`` and from one with no bytecode at all;
* ``targets`` — issue 12's targets against the numbers above.

Writes ``DIR/bench.json`` and ``DIR/bench.md`` (tables for the README). Timing
wraps the algorithm functions from outside; the algorithms never read a clock.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ("terrain32", "terrain64", "maze30")
FRAMEWORKS = ("ui", "fi0", "fi1", "milp0", "milp1")
SIZES = (64, 128, 256, 512, 1024)
TEAMS = (3, 10, 20, 50)
SWEEP_BUDGETS = (3, 6, 9, 12, 15, 18, 21, 24, 27, 30, 40, 50, 60)  # services.experiments.sweep.DEFAULT_BUDGETS
REPRODUCTION_RUNS = 50 * 3 * (3 + 2 * len(SWEEP_BUDGETS))
PARTS = ("voi", "allocation", "selection", "exploration", "supporter_step", "seeker_planning")
SCALE_PARTS = ("planning", "voi", "allocation", "bookkeeping", "whole")


@dataclasses.dataclass
class Plan:
    """How much to measure (``--quick`` is the small one)."""

    configs: tuple[str, ...]
    trials: int
    sizes: tuple[int, ...]
    teams: tuple[int, ...]
    scale_steps: int
    sweep_configs: tuple[str, ...]
    sweep_trials: int
    sweep_budgets: tuple[int, ...]
    jobs: int
    milp1_trials: int = 1
    startup_repeats: int = 1


def bench_plan(quick: bool, jobs: int | None = None) -> Plan:
    jobs = jobs or min(2, os.cpu_count() or 1)
    if quick:
        return Plan(("terrain32",), 1, (32, 64), (1, 5), 4, ("terrain32",), 1, (9, 27), jobs, 1, 1)
    # MILP1 sweep: 5 trials x 13 budgets = 65 runs (the issue measured 60)
    return Plan(CONFIGS, 3, SIZES, TEAMS, 20, CONFIGS, 1, SWEEP_BUDGETS, jobs, 5, 3)


# -- timing the parts ---------------------------------------------------------
class PartTimer:
    """Wall time of the supporter's and seekers' parts, summed per simulation step.

    A step starts when the supporter's ``step`` is entered; seeker planning
    between two supporter steps (sensing check, request, move) belongs to the
    later one. Without a supporter (UI) every planning call is its own sample.
    """

    def __init__(self, clock: Callable[[], float] = time.perf_counter) -> None:
        self.clock = clock  # perf_counter (wall) or process_time (CPU: what a shared machine distorts less)
        self.steps: list[dict[str, float]] = []
        self.calls: dict[str, list[float]] = defaultdict(list)
        self._cur: dict[str, float] = defaultdict(float)
        self.walls: list[float] = []  # wall time of each step's interval, aligned with ``steps``
        self._mark = clock()

    def add(self, part: str, dt: float) -> None:
        self._cur[part] += dt
        self.calls[part].append(dt)

    def end_step(self) -> None:
        now = self.clock()
        if self._cur:
            self.steps.append(dict(self._cur))
            self.walls.append(now - self._mark)
        self._mark = now
        self._cur = defaultdict(float)

    def finish(self) -> None:
        """What came after the last supporter step (the final sensing check) belongs to that step."""
        if self._cur and self.steps:
            for k, v in self._cur.items():
                self.steps[-1][k] = self.steps[-1].get(k, 0.0) + v
            self.walls[-1] += self.clock() - self._mark
            self._mark = self.clock()
            self._cur = defaultdict(float)
        else:
            self.end_step()

    def per_step(self, part: str) -> list[float]:
        return [s.get(part, 0.0) for s in self.steps]


def _timed(fn: Callable, timer: PartTimer, part: str, *, step_boundary: bool = False) -> Callable:
    clock = timer.clock

    def wrapper(*a, **kw):
        if step_boundary:
            timer.end_step()
        t0 = clock()
        try:
            return fn(*a, **kw)
        finally:
            timer.add(part, clock() - t0)

    wrapper.__wrapped__ = fn
    return wrapper


@contextlib.contextmanager
def instrumented(timer: PartTimer) -> Iterator[PartTimer]:
    """Patch the names services.core.supporter / services.core.seeker call, restore them afterwards."""
    import services.core.seeker as seeker_mod
    import services.core.supporter as sup_mod

    patches = [(sup_mod, name, "voi") for name in
               ("region_of_interest", "transfer_map", "value_of_information", "informative_mask")]
    patches += [(sup_mod, "allocate_bandwidth", "allocation"), (sup_mod, "select_cells", "selection")]
    saved = []
    for mod, name, part in patches:
        if hasattr(mod, name):
            saved.append((mod, name, getattr(mod, name)))
            setattr(mod, name, _timed(getattr(mod, name), timer, part))
    methods = [(sup_mod.Supporter, "step", "supporter_step", True),
               (sup_mod.Supporter, "_decide_motion", "exploration", False),
               (seeker_mod.Seeker, "plan", "seeker_planning", False)]  # eq. 4 (incremental) + eqs. 5-6
    for cls, name, part, boundary in methods:
        saved.append((cls, name, cls.__dict__[name]))
        setattr(cls, name, _timed(getattr(cls, name), timer, part, step_boundary=boundary))
    try:
        yield timer
    finally:
        timer.finish()
        for obj, name, fn in reversed(saved):
            setattr(obj, name, fn)


def _stats(xs: list[float]) -> dict:
    """Milliseconds: mean, median, p95, max and the sample count."""
    if not xs:
        return {"n": 0, "mean_ms": None, "median_ms": None, "p95_ms": None, "max_ms": None}
    ys = sorted(xs)
    p95 = ys[min(len(ys) - 1, int(round(0.95 * (len(ys) - 1))))]
    r = lambda v: round(1e3 * v, 4)  # noqa: E731
    return {"n": len(xs), "mean_ms": r(statistics.fmean(xs)), "median_ms": r(ys[len(ys) // 2]),
            "p95_ms": r(p95), "max_ms": r(ys[-1])}


def _parts_summary(timer: PartTimer) -> dict:
    stepped = bool(timer.calls.get("supporter_step"))  # no supporter (UI): no steps to sum over
    out = {part: _stats(timer.per_step(part) if stepped else []) for part in PARTS}
    out["seeker_planning_per_call"] = _stats(timer.calls.get("seeker_planning", []))
    return out


# -- the measurements ----------------------------------------------------------
def _scenario(config: str):
    from services.runtime.config import load_config

    return load_config(ROOT / "configs" / f"{config}.yaml")


def bench_frameworks(plan: Plan, log: Callable[[str], None]) -> tuple[dict, dict]:
    """Wall time per trial of each framework on each map, and the per-step parts of those runs."""
    from services.runtime.runs import run_one
    from services.runtime.config import trial_team

    walls: dict = {}
    parts: dict = {}
    for config in plan.configs:
        sc = _scenario(config)
        run_one(sc, "milp1", sc.sim.budget_cells, trial_team(sc, 0), 0, None, wire_log=False)  # warm-up
        walls[config] = {}
        parts[config] = {}
        for fw in FRAMEWORKS:
            timer = PartTimer()
            times, steps = [], []
            for trial in range(1, plan.trials + 1):
                team = trial_team(sc, trial)
                with instrumented(timer):
                    t0 = time.perf_counter()
                    res = run_one(sc, fw, sc.sim.budget_cells, team, trial, None, wire_log=False)
                    times.append(time.perf_counter() - t0)
                steps.append(res.steps)
            walls[config][fw] = {"trials": plan.trials, "mean_s": round(statistics.fmean(times), 4),
                                 "min_s": round(min(times), 4), "max_s": round(max(times), 4),
                                 "mean_steps": round(statistics.fmean(steps), 1),
                                 "ms_per_step": round(1e3 * sum(times) / max(sum(steps), 1), 3)}
            parts[config][fw] = _parts_summary(timer)
            log(f"  {config} {fw}: {walls[config][fw]['mean_s']:.3f} s per trial")
    return walls, parts


def scaled_scenario(size: int, seekers: int, steps: int, seed: int = 0):
    """A generated ``size`` x ``size`` terrain with a random team of ``seekers``, capped at ``steps``."""
    from services.core.scenario import Team
    from sim_vehicles.teams import random_team
    from sim_vehicles.worldgen import terrain

    base = _scenario("terrain64")
    occ = terrain(seed, size)
    t = random_team(occ, seekers, 0, base_seed=seed, phi_obs=base.params.phi_obs)
    team = Team(tuple(t["supporter"]), [(tuple(s["start"]), tuple(s["goal"])) for s in t["seekers"]])
    return dataclasses.replace(base, name=f"terrain{size}_gen", occ=occ, team=team,
                               sim=dataclasses.replace(base.sim, max_steps=steps))


def _scale_row(timer: PartTimer, steps: int, wall: float) -> dict:
    """Per-step ms of the scaling table's parts, over the steps after the first, and the first step."""
    per = []
    for st, whole in zip(timer.steps, timer.walls):
        planning, voi, alloc = st.get("seeker_planning", 0.0), st.get("voi", 0.0), st.get("allocation", 0.0)
        per.append({"planning": planning, "voi": voi, "allocation": alloc,
                    "bookkeeping": max(whole - planning - voi - alloc, 0.0), "whole": whole})
    steady = per[1:] or per
    r = lambda v: round(1e3 * v, 3)  # noqa: E731
    out = {part: r(statistics.fmean(p[part] for p in steady)) if steady else None for part in SCALE_PARTS}
    out["first_step_ms"] = r(per[0]["whole"]) if per else None
    return out


def bench_scaling(plan: Plan, log: Callable[[str], None]) -> list[dict]:
    """Per-step times on generated maps of each size with each team size (MILP1, the config budget)."""
    import gc

    from services.runtime.runs import run_one

    rows = []
    for size in plan.sizes:
        for r in plan.teams:
            sc = scaled_scenario(size, r, plan.scale_steps)
            gc.collect()
            timer = PartTimer(time.process_time)  # CPU time: the machine is shared
            with instrumented(timer):
                t0, c0 = time.perf_counter(), time.process_time()
                res = run_one(sc, "milp1", sc.sim.budget_cells, sc.team, None, None, wire_log=False)
                wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            summary = _parts_summary(timer)
            split = _scale_row(timer, res.steps, wall)
            rows.append({"size": size, "seekers": r, "steps": res.steps,
                         "wall_ms_per_step": round(1e3 * wall / max(res.steps, 1), 3),
                         "cpu_ms_per_step": round(1e3 * cpu / max(res.steps, 1), 3),
                         "split_ms": split, **summary})
            log(f"  {size}x{size}, {r} seekers: {split['whole']} ms/step (planning {split['planning']}, "
                f"VoI {split['voi']}, allocation {split['allocation']}, bookkeeping {split['bookkeeping']}); "
                f"first step {split['first_step_ms']} ms")
            del sc, res, timer
    return rows


def _pool_run(args: tuple) -> float:
    config, fw, budget, trial = args
    from services.runtime.runs import run_one
    from services.runtime.config import trial_team

    sc = _scenario(config)
    t0 = time.perf_counter()
    run_one(sc, fw, budget, trial_team(sc, trial), trial, None, wire_log=False)
    return time.perf_counter() - t0


def bench_sweep(plan: Plan, log: Callable[[str], None]) -> dict:
    """Runs and trials per second of a sweep on ``plan.jobs`` worker processes."""
    try:
        from services.experiments import sweep as experiments
    except ImportError:
        experiments = None
    per_trial = sum(len(plan.sweep_budgets) if fw.startswith("milp") else 1 for fw in FRAMEWORKS)
    t0 = time.perf_counter()
    runs = 0
    how = "ProcessPoolExecutor over run_one"
    if experiments is not None and hasattr(experiments, "run_sweep"):
        how = "services.experiments.sweep.run_sweep (fresh store)"
        with tempfile.TemporaryDirectory() as tmp, open(os.devnull, "w") as devnull:
            for config in plan.sweep_configs:
                res = experiments.run_sweep(_scenario(config), Path(tmp) / config, frameworks=list(FRAMEWORKS),
                                            budgets=list(plan.sweep_budgets), trials=plan.sweep_trials,
                                            jobs=plan.jobs, progress=False, log=devnull)
                runs += res.ran
    else:
        from concurrent.futures import ProcessPoolExecutor

        specs = [(c, fw, b, t) for c in plan.sweep_configs for t in range(plan.sweep_trials) for fw in FRAMEWORKS
                 for b in (plan.sweep_budgets if fw.startswith("milp") else (27,))]
        with ProcessPoolExecutor(max_workers=plan.jobs) as pool:
            runs = len(list(pool.map(_pool_run, specs)))
    wall = time.perf_counter() - t0
    trials = plan.sweep_trials * len(plan.sweep_configs)
    doc = {"how": how, "jobs": plan.jobs, "configs": list(plan.sweep_configs), "budgets": list(plan.sweep_budgets),
           "trials": trials, "runs": runs, "runs_per_trial": per_trial, "wall_s": round(wall, 3),
           "runs_per_s": round(runs / wall, 3), "trials_per_s": round(trials / wall, 4),
           # the full reproduction (50 trials x 29 runs on each of the three maps) at this run rate
           "reproduction_runs": REPRODUCTION_RUNS,
           "reproduction_estimate_min": round(REPRODUCTION_RUNS / (runs / wall) / 60, 1) if runs else None}
    log(f"  sweep: {runs} runs in {wall:.1f} s on {plan.jobs} workers = {doc['runs_per_s']} runs/s")
    if experiments is not None and hasattr(experiments, "run_sweep"):
        doc["milp1_terrain32"] = _milp1_sweep(experiments, plan)
        m = doc["milp1_terrain32"]
        log(f"  sweep MILP1 terrain32: {m['runs']} runs in {m['wall_s']} s = {m['runs_per_s']} runs/s")
    return doc


def _milp1_sweep(experiments, plan: Plan) -> dict:
    """Issue 12's sweep target: MILP1 on terrain32 over the default budgets, ``plan.jobs`` workers,
    a fresh store (what ``flysend sweep --frameworks milp1 --jobs 2`` does)."""
    c0 = _children_cpu()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp, open(os.devnull, "w") as devnull:
        res = experiments.run_sweep(_scenario("terrain32"), Path(tmp), frameworks=["milp1"],
                                    budgets=list(plan.sweep_budgets), trials=plan.milp1_trials,
                                    jobs=plan.jobs, progress=False, log=devnull)
    wall = time.perf_counter() - t0
    return {"runs": res.ran, "jobs": plan.jobs, "wall_s": round(wall, 3), "runs_per_s": round(res.ran / wall, 3),
            "cpu_s": round(_children_cpu() - c0 + 0.0, 3)}


def _children_cpu() -> float:
    import resource

    ru_self, ru_kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru_self.ru_utime + ru_self.ru_stime + ru_kids.ru_utime + ru_kids.ru_stime


def bench_startup(plan: Plan, log: Callable[[str], None]) -> dict:
    """``flysend run`` on the paper's team (terrain32, MILP1, B = 27, frames.png included) as a whole
    process under PYTHONDONTWRITEBYTECODE=1, from a copy of the sources: with the ``.pyc`` that
    ``make install`` compiles (``python -m compileall -q``) and with no bytecode at all."""
    import shutil
    import subprocess

    out: dict = {"command": "flysend run --config configs/terrain32.yaml --framework milp1 --budget-cells 27 "
                            "--out DIR", "env": "PYTHONDONTWRITEBYTECODE=1", "repeats": plan.startup_repeats}
    with tempfile.TemporaryDirectory(prefix="flysend-startup-") as tmp:
        src = Path(tmp) / "src"
        for pkg in ("protocol", "services", "sim_vehicles", "configs"):
            shutil.copytree(ROOT / pkg, src / pkg, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1", "PYTHONPATH": str(src)}
        argv = [sys.executable, "-m", "services.commands.cli", "run", "--config", "configs/terrain32.yaml",
                "--framework", "milp1", "--budget-cells", "27", "--out"]
        runs = iter(range(10**6))

        def measure() -> dict:
            import resource

            def kids() -> float:
                ru = resource.getrusage(resource.RUSAGE_CHILDREN)
                return ru.ru_utime + ru.ru_stime

            walls, cpus = [], []
            for _ in range(plan.startup_repeats):
                c0, t0 = kids(), time.perf_counter()
                # a fresh --out each time (flysend run refuses a non-empty one); a failed run is an error
                subprocess.run(argv + [str(Path(tmp) / f"run{next(runs)}")], cwd=src, env=env,
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, check=True, timeout=600)
                walls.append(time.perf_counter() - t0)
                cpus.append(kids() - c0)
            return {"wall_s": round(min(walls), 3), "cpu_s": round(min(cpus), 3),
                    "wall_s_all": [round(w, 3) for w in walls]}

        out["no_bytecode"] = measure()
        subprocess.run([sys.executable, "-m", "compileall", "-q", "protocol", "services", "sim_vehicles"],
                       cwd=src, check=True, timeout=600, stdout=subprocess.DEVNULL)
        out["compiled"] = measure()
    log(f"  flysend run, whole process: {out['compiled']['wall_s']} s with install-time .pyc, "
        f"{out['no_bytecode']['wall_s']} s with no bytecode")
    return out


def machine_facts() -> dict:
    import numpy
    import scipy

    from services.core import planning

    try:
        from importlib.metadata import version

        highs = version("highspy")
    except Exception:  # noqa: BLE001 - a fact we could not read is just missing
        highs = None
    return {"cores": os.cpu_count(), "affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
            else None, "machine": platform.machine(), "processor": platform.processor() or None,
            "system": f"{platform.system()} {platform.release()}", "python": platform.python_version(),
            "numpy": numpy.__version__, "scipy": scipy.__version__, "highspy": highs,
            "compiled_astar": planning._astar is not None, "compiled_dstar": planning._dstar is not None}


def run_benchmarks(quick: bool = False, jobs: int | None = None, log: Callable[[str], None] | None = None) -> dict:
    log = log or (lambda s: print(s, file=sys.stderr, flush=True))
    plan = bench_plan(quick, jobs)
    t0 = time.perf_counter()
    doc: dict = {"quick": quick, "machine": machine_facts(), "plan": dataclasses.asdict(plan)}
    log("frameworks ...")
    doc["frameworks"], doc["step_parts"] = bench_frameworks(plan, log)
    log("scaling ...")
    doc["scaling"] = bench_scaling(plan, log)
    log("sweep ...")
    doc["sweep"] = bench_sweep(plan, log)
    log("start-up ...")
    doc["startup"] = bench_startup(plan, log)
    doc["targets"] = targets(doc)
    doc["total_s"] = round(time.perf_counter() - t0, 2)
    return doc


def targets(doc: dict) -> list[dict]:
    """Issue 12's targets, each with what was measured and whether it holds (None: not measured)."""
    rows = {(r["size"], r["seekers"]): r for r in doc["scaling"]}
    out = []
    big = rows.get((256, 20))
    out.append({"target": "256x256, 20 seekers, MILP1: whole in-process step <= 40 ms",
                "measured": None if big is None else
                f"{big['split_ms']['whole']:.1f} ms CPU (steps 2..{big['steps']}; "
                f"{big['cpu_ms_per_step']:.1f} ms with the first step; wall {big['wall_ms_per_step']:.1f} ms)",
                "met": None if big is None else big["split_ms"]["whole"] <= 40.0})
    huge = rows.get((1024, 20))
    out.append({"target": "1024x1024, 20 seekers: a run completes",
                "measured": None if huge is None else
                f"{huge['steps']} steps at {huge['split_ms']['whole']:.0f} ms CPU/step (first step "
                f"{huge['split_ms']['first_step_ms'] / 1e3:.1f} s); a whole run: see the README",
                "met": None if huge is None else huge["steps"] == doc["plan"]["scale_steps"]})
    st = doc.get("startup") or {}
    if st:
        out.append({"target": "flysend run, paper's team, whole process incl. frames.png: <= 2 s, no bytecode cache",
                    "measured": f"{st['no_bytecode']['wall_s']:.2f} s wall ({st['no_bytecode']['cpu_s']:.2f} s CPU) "
                                f"with no .pyc; {st['compiled']['wall_s']:.2f} s wall "
                                f"({st['compiled']['cpu_s']:.2f} s CPU) with install-time .pyc",
                    "met": st["no_bytecode"]["wall_s"] <= 2.0})
    m = (doc.get("sweep") or {}).get("milp1_terrain32")
    if m:
        out.append({"target": f"flysend sweep, MILP1 on terrain32, --jobs {m['jobs']}: >= 8 runs/s",
                    "measured": f"{m['runs_per_s']:.1f} runs/s ({m['runs']} runs in {m['wall_s']:.1f} s)",
                    "met": m["runs_per_s"] >= 8.0})
    sw = doc.get("sweep") or {}
    if sw.get("reproduction_estimate_min") is not None:
        out.append({"target": "flysend reproduce --trials 50 on 2 cores: well under 10 min",
                    "measured": f"~{sw['reproduction_estimate_min']} min estimated from the sweep's "
                                f"{sw['runs_per_s']:.1f} runs/s over every framework",
                    "met": sw["reproduction_estimate_min"] < 10.0})
    if doc.get("quick"):  # too small to judge: pool start-up dominates, no large maps
        for t in out:
            t["met"] = None
    return out


# -- the report ---------------------------------------------------------------
def _ms(d: dict, key: str = "mean_ms") -> str:
    v = d.get(key)
    return "–" if v is None else f"{v:.2f}"


def to_markdown(doc: dict) -> str:
    m = doc["machine"]
    lines = [f"Measured with `flysend bench{' --quick' if doc['quick'] else ''}` on {m['cores']} cores "
             f"({m['machine']}, {m['system']}), Python {m['python']}, numpy {m['numpy']}, scipy {m['scipy']}, "
             f"highspy {m['highspy']}; compiled planners: "
             f"{'yes' if m['compiled_astar'] and m.get('compiled_dstar') else 'NO'}.", "",
             "**Wall time per run** (s: one trial of one framework, mean over trials; config budget, no wire log)", "",
             "| map | " + " | ".join(FRAMEWORKS) + " |", "|---|" + "---:|" * len(FRAMEWORKS)]
    for config, row in doc["frameworks"].items():
        lines.append(f"| {config} | " + " | ".join(f"{row[fw]['mean_s']:.3f}" for fw in FRAMEWORKS) + " |")
    lines += ["", "**Per step** (ms, mean; MILP₁ runs above): supporter parts and all seekers' planning "
              "(Seeker.plan: the incremental planner and eqs. 5-6)", "",
              "| map | VoI maps | allocation | selection | exploration | supporter step | seekers' planning "
              "| one plan call |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for config, row in doc["step_parts"].items():
        p = row.get("milp1", {})
        if p:
            lines.append(f"| {config} | " + " | ".join(_ms(p[k]) for k in PARTS) + " | "
                         + _ms(p["seeker_planning_per_call"]) + " |")
    lines += ["", f"**Scaling** (CPU ms per step, mean over steps 2..{doc['plan']['scale_steps']}; generated "
              f"terrains, MILP₁, in-process through the real frames; the first step, with every seeker's "
              f"initial search, apart; CPU time because other jobs share the cores, wall times are in "
              f"bench.json)", "",
              "| side | seekers | planning | VoI | allocation | bookkeeping | whole step | first step |",
              "|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in doc["scaling"]:
        sp = r["split_ms"]
        lines.append(f"| {r['size']} | {r['seekers']} | " + " | ".join(
            "–" if sp[k] is None else f"{sp[k]:.2f}" for k in SCALE_PARTS) +
            f" | {'–' if sp['first_step_ms'] is None else format(sp['first_step_ms'], '.0f')} |")
    s = doc["sweep"]
    lines += ["", f"**Sweep**: {s['runs']} runs ({', '.join(s['configs'])}; {s['runs_per_trial']} runs per trial) "
              f"plus the config team's, in {s['wall_s']:.1f} s on {s['jobs']} workers: {s['runs_per_s']:.2f} runs/s, "
              f"{s['trials_per_s']:.3f} trials/s ({s['how']}). "
              f"The full reproduction ({s['reproduction_runs']} runs) at this rate: "
              f"~{s['reproduction_estimate_min']} min."]
    if s.get("milp1_terrain32"):
        m = s["milp1_terrain32"]
        lines[-1] += (f" MILP₁ alone on terrain32: {m['runs']} runs in {m['wall_s']:.1f} s = "
                      f"{m['runs_per_s']:.2f} runs/s ({m['cpu_s']:.1f} s CPU in all processes).")
    if doc.get("targets"):
        lines += ["", "**Targets** (issue 12; the machine is shared, so wall times are upper bounds)", "",
                  "| target | measured | met |", "|---|---|---|"]
        for t in doc["targets"]:
            met = {True: "yes", False: "**no**", None: "not measured"}[t["met"]]
            lines.append(f"| {t['target']} | {t['measured'] or '–'} | {met} |")
    lines.append("")
    return "\n".join(lines)


def write_report(doc: dict, out: Path) -> tuple[Path, Path]:
    out.mkdir(parents=True, exist_ok=True)
    j, md = out / "bench.json", out / "bench.md"
    j.write_text(json.dumps(doc, indent=2) + "\n")
    md.write_text(to_markdown(doc))
    return j, md
