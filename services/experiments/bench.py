"""``flysend bench``: how fast the simulator runs on this machine (benchmarks, not tests).

One invocation measures, on one machine in one process (plus a small worker pool):

* ``frameworks`` — wall time per trial of every framework on each shipped map
  (``run_one`` through the real frames, no wire log, the config's budget);
* ``step_parts`` — per step, the supporter's parts (VoI maps of eqs. 12-14,
  the MILP allocation of eq. 15, cell selection, exploration of eqs. 7-11) and
  its whole ``step``, and a seeker's planning (eq. 1 costs + the A* of eq. 4);
* ``scaling`` — the same per-step times on generated terrains of 32..256 cells
  a side and teams of 1..20 seekers (MILP1, a fixed number of steps each);
* ``sweep`` — runs and trials per second of a sweep on a process pool
  (``services.experiments.sweep.run_sweep`` when it is there, else a plain pool).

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
SIZES = (32, 64, 128, 256)
TEAMS = (1, 5, 10, 20)
SWEEP_BUDGETS = (3, 6, 9, 12, 15, 18, 21, 24, 27, 30, 40, 50, 60)  # services.experiments.sweep.DEFAULT_BUDGETS
REPRODUCTION_RUNS = 50 * 3 * (3 + 2 * len(SWEEP_BUDGETS))
PARTS = ("voi", "allocation", "selection", "exploration", "supporter_step", "seeker_planning")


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


def bench_plan(quick: bool, jobs: int | None = None) -> Plan:
    jobs = jobs or min(2, os.cpu_count() or 1)
    if quick:
        return Plan(("terrain32",), 1, (32, 64), (1, 5), 4, ("terrain32",), 1, (9, 27), jobs)
    return Plan(CONFIGS, 3, SIZES, TEAMS, 20, CONFIGS, 1, SWEEP_BUDGETS, jobs)


# -- timing the parts ---------------------------------------------------------
class PartTimer:
    """Wall time of the supporter's and seekers' parts, summed per simulation step.

    A step starts when the supporter's ``step`` is entered; seeker planning
    between two supporter steps (sensing check, request, move) belongs to the
    later one. Without a supporter (UI) every planning call is its own sample.
    """

    def __init__(self) -> None:
        self.steps: list[dict[str, float]] = []
        self.calls: dict[str, list[float]] = defaultdict(list)
        self._cur: dict[str, float] = defaultdict(float)

    def add(self, part: str, dt: float) -> None:
        self._cur[part] += dt
        self.calls[part].append(dt)

    def end_step(self) -> None:
        if self._cur:
            self.steps.append(dict(self._cur))
        self._cur = defaultdict(float)

    def finish(self) -> None:
        """What came after the last supporter step (the final sensing check) belongs to that step."""
        if self._cur and self.steps:
            for k, v in self._cur.items():
                self.steps[-1][k] = self.steps[-1].get(k, 0.0) + v
            self._cur = defaultdict(float)
        else:
            self.end_step()

    def per_step(self, part: str) -> list[float]:
        return [s.get(part, 0.0) for s in self.steps]


def _timed(fn: Callable, timer: PartTimer, part: str, *, step_boundary: bool = False) -> Callable:
    clock = time.perf_counter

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
    patches += [(sup_mod, "allocate_bandwidth", "allocation"), (sup_mod, "select_cells", "selection"),
                (seeker_mod, "plan_seeker", "seeker_planning"), (seeker_mod, "seeker_step_costs", "seeker_planning")]
    saved = []
    for mod, name, part in patches:
        if hasattr(mod, name):
            saved.append((mod, name, getattr(mod, name)))
            setattr(mod, name, _timed(getattr(mod, name), timer, part))
    cls = sup_mod.Supporter
    for name, part, boundary in (("step", "supporter_step", True), ("_decide_motion", "exploration", False)):
        saved.append((cls, name, getattr(cls, name)))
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


def bench_scaling(plan: Plan, log: Callable[[str], None]) -> list[dict]:
    """Per-step times on generated maps of each size with each team size (MILP1, the config budget)."""
    from services.runtime.runs import run_one

    rows = []
    for size in plan.sizes:
        for r in plan.teams:
            sc = scaled_scenario(size, r, plan.scale_steps)
            timer = PartTimer()
            with instrumented(timer):
                t0 = time.perf_counter()
                res = run_one(sc, "milp1", sc.sim.budget_cells, sc.team, None, None, wire_log=False)
                wall = time.perf_counter() - t0
            summary = _parts_summary(timer)
            rows.append({"size": size, "seekers": r, "steps": res.steps,
                         "wall_ms_per_step": round(1e3 * wall / max(res.steps, 1), 3), **summary})
            log(f"  {size}x{size}, {r} seekers: supporter {summary['supporter_step']['mean_ms']} ms/step, "
                f"planning {summary['seeker_planning']['mean_ms']} ms/step")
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
    return doc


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
            "compiled_astar": planning._astar is not None}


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
    doc["total_s"] = round(time.perf_counter() - t0, 2)
    return doc


# -- the report ---------------------------------------------------------------
def _ms(d: dict, key: str = "mean_ms") -> str:
    v = d.get(key)
    return "–" if v is None else f"{v:.2f}"


def to_markdown(doc: dict) -> str:
    m = doc["machine"]
    lines = [f"Measured with `flysend bench{' --quick' if doc['quick'] else ''}` on {m['cores']} cores "
             f"({m['machine']}, {m['system']}), Python {m['python']}, numpy {m['numpy']}, scipy {m['scipy']}, "
             f"highspy {m['highspy']}; compiled A*: {'yes' if m['compiled_astar'] else 'NO'}.", "",
             "**Wall time per run** (s: one trial of one framework, mean over trials; config budget, no wire log)", "",
             "| map | " + " | ".join(FRAMEWORKS) + " |", "|---|" + "---:|" * len(FRAMEWORKS)]
    for config, row in doc["frameworks"].items():
        lines.append(f"| {config} | " + " | ".join(f"{row[fw]['mean_s']:.3f}" for fw in FRAMEWORKS) + " |")
    lines += ["", "**Per step** (ms, mean; MILP₁ runs above): supporter parts and all seekers' planning", "",
              "| map | VoI maps | allocation | selection | exploration | supporter step | seekers' planning "
              "| one A* call |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for config, row in doc["step_parts"].items():
        p = row.get("milp1", {})
        if p:
            lines.append(f"| {config} | " + " | ".join(_ms(p[k]) for k in PARTS) + " | "
                         + _ms(p["seeker_planning_per_call"]) + " |")
    lines += ["", f"**Scaling** (ms per step, mean; generated terrains, MILP₁, "
              f"{doc['plan']['scale_steps']} steps each)", "",
              "| size | seekers | VoI maps | allocation | supporter step (p95) | seekers' planning | whole step |",
              "|---:|---:|---:|---:|---:|---:|---:|"]
    for r in doc["scaling"]:
        lines.append(f"| {r['size']} | {r['seekers']} | {_ms(r['voi'])} | {_ms(r['allocation'])} | "
                     f"{_ms(r['supporter_step'])} ({_ms(r['supporter_step'], 'p95_ms')}) | "
                     f"{_ms(r['seeker_planning'])} | {r['wall_ms_per_step']:.2f} |")
    s = doc["sweep"]
    lines += ["", f"**Sweep**: {s['runs']} runs ({', '.join(s['configs'])}; {s['runs_per_trial']} runs per trial) "
              f"plus the config team's, in {s['wall_s']:.1f} s on {s['jobs']} workers: {s['runs_per_s']:.2f} runs/s, "
              f"{s['trials_per_s']:.3f} trials/s ({s['how']}). "
              f"The full reproduction ({s['reproduction_runs']} runs) at this rate: "
              f"~{s['reproduction_estimate_min']} min.", ""]
    return "\n".join(lines)


def write_report(doc: dict, out: Path) -> tuple[Path, Path]:
    out.mkdir(parents=True, exist_ok=True)
    j, md = out / "bench.json", out / "bench.md"
    j.write_text(json.dumps(doc, indent=2) + "\n")
    md.write_text(to_markdown(doc))
    return j, md
