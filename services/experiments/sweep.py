"""Experiment sweeps: the run list, parallel execution and a resumable store of finished runs.

A sweep runs one scenario config over random trial teams, frameworks and budgets
(the paper's Section IV evaluation)::

    flysend sweep --config configs/terrain32.yaml --trials 50 \\
        --frameworks ui,fi0,fi1,milp0,milp1 --budget-cells 3:30:3,40,50,60 --jobs 2 --out out/t32

Run list. Trial ``t`` (0..N-1) uses ``trial_team(sc, t, seed)``, the same team for
every framework and budget. UI and FI do not depend on the budget and run once per
trial; MILP runs once per (trial, budget). The config's own team (the paper's
Figure 8 team on terrain32) also runs once per framework, MILP at the table budget;
those runs feed the single-team rows of table.md, never the trial means.

Store. Every finished run is written atomically to ``OUT/runs/<key>.json``. The key
hashes the config file's bytes, the map's YAML and image bytes, the code version (a
hash of the source files of ``services``, ``protocol`` and ``sim_vehicles``, except
the presentation-only ``services/report.py`` and ``services/cmd_sweep.py``) and
(framework, budget, trial, seed). A rerun skips every run whose key is stored, so an
interrupted sweep resumes where it stopped and ``flysend reproduce`` reruns cheaply;
a changed config, map or code gets new keys and never reuses stale results. A worker
that raises is recorded as a failed run with a one-line reason and the sweep goes on;
failed runs are reported and counted but not stored, so a rerun retries them.

Execution. ``--jobs N`` (default: the number of cores) runs N worker processes
(``concurrent.futures.ProcessPoolExecutor`` on fresh "spawn" interpreters with
``OPENBLAS_NUM_THREADS=OMP_NUM_THREADS=MKL_NUM_THREADS=1``, so BLAS threads do not
over-subscribe the cores); ``--jobs 1`` runs in this process. Progress and ETA go to
stderr (tqdm). Ctrl-C cancels the runs not started, waits for the running ones
(Ctrl-C again abandons them) and keeps every finished run.

Beyond one machine (optional). ``--executor dask`` runs the same run list on a Dask
distributed cluster: ``--scheduler tcp://HOST:8786`` connects to a running scheduler
(``dask scheduler`` on one host, ``dask worker tcp://HOST:8786 --nthreads 1`` on each
worker host, every worker with this same flysend checkout installed); without
``--scheduler`` it starts a ``LocalCluster`` of ``--jobs`` single-threaded worker
processes on 127.0.0.1. Install with ``pip install "dask[distributed]>=2024.1"`` (the
``[cluster]`` extra). The scenario is shipped to the workers, so they need no
config or map files; results come back to this process, which alone writes the
store. A worker whose code version differs from this process's is refused (its run
is recorded as failed), so a cluster with a stale checkout cannot pollute the store.
Dask's nanny already sets the BLAS thread variables to 1 in its workers.
"""
from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
import sys
import traceback
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from protocol.errors import UserError

DEFAULT_BUDGETS = "3,6,9,12,15,18,21,24,27,30,40,50,60"
DEFAULT_FRAMEWORKS = "ui,fi0,fi1,milp0,milp1"
DEFAULT_TABLE_BUDGET = 27
CODE_PACKAGES = ("services", "protocol", "sim_vehicles")
# Presentation only: changing how results are drawn must not rerun the simulations.
PRESENTATION_FILES = frozenset({"services/experiments/report.py", "services/commands/cmd_sweep.py"})
CODE_SUFFIXES = (".py", ".xml", ".c", ".h", ".pyx")  # sources, not build products
BLAS_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
STORE_FORMAT = 1

Runner = Callable[[Any, "RunSpec"], dict]


# --- parsing -------------------------------------------------------------------


def parse_budgets(text: str, *, option: str = "--budget-cells") -> list[int]:
    """Budgets in cells from ``3,6,9``, ranges ``3:60:3`` (stop inclusive) or mixes; sorted, unique."""
    if not isinstance(text, str) or not text.strip():
        raise UserError(f"{option}: give budgets in cells, e.g. 3,6,9 or 3:60:3")
    out: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        if not part:
            raise UserError(f"{option}: empty item in {text!r}")
        fields = part.split(":")
        try:
            nums = [int(f) for f in fields]
        except ValueError:
            raise UserError(f"{option}: {part!r} is not an integer or a range start:stop:step") from None
        if len(nums) == 1:
            values = nums
        elif len(nums) in (2, 3):
            start, stop = nums[0], nums[1]
            step = nums[2] if len(nums) == 3 else 1
            if step < 1:
                raise UserError(f"{option}: range {part!r} needs a step >= 1")
            if stop < start:
                raise UserError(f"{option}: range {part!r} has stop < start")
            values = list(range(start, stop + 1, step))
        else:
            raise UserError(f"{option}: {part!r} is not a range start:stop:step")
        if any(v < 0 for v in values):
            raise UserError(f"{option}: budgets must be >= 0 cells (got {part!r})")
        out.update(values)
    return sorted(out)


def parse_frameworks(text: str) -> list[str]:
    """Framework names from ``ui,fi0,milp1`` in the order given (duplicates dropped)."""
    from services.core.scenario import FRAMEWORKS

    names = [t.strip().lower() for t in (text or "").split(",") if t.strip()]
    if not names:
        raise UserError(f"--frameworks: give one or more of {','.join(FRAMEWORKS)}")
    for n in names:
        if n not in FRAMEWORKS:
            raise UserError(f"--frameworks: unknown framework {n!r} (known: {', '.join(FRAMEWORKS)})")
    return list(dict.fromkeys(names))


def is_milp(framework: str) -> bool:
    from services.core.scenario import FRAMEWORKS

    return FRAMEWORKS[framework][0] == "milp"


# --- the run list --------------------------------------------------------------


@dataclass(frozen=True)
class RunSpec:
    """One run: ``budget`` is None for UI/FI, ``trial`` None for the config's own team."""

    framework: str
    budget: int | None
    trial: int | None
    seed: int

    @property
    def label(self) -> str:
        b = f" B={self.budget}" if self.budget is not None else ""
        t = "config team" if self.trial is None else f"trial {self.trial}"
        return f"{self.framework}{b} {t}"


def plan_runs(frameworks: Sequence[str], budgets: Sequence[int], trials: int, seed: int, *,
              config_team_budget: int | None = None) -> list[RunSpec]:
    """Trial runs in trial order, then (if ``config_team_budget`` is given) the config team's runs."""
    runs: list[RunSpec] = []
    for t in range(trials):
        for fw in frameworks:
            if is_milp(fw):
                runs.extend(RunSpec(fw, b, t, seed) for b in budgets)
            else:
                runs.append(RunSpec(fw, None, t, seed))
    if config_team_budget is not None:
        for fw in frameworks:
            runs.append(RunSpec(fw, config_team_budget if is_milp(fw) else None, None, seed))
    return runs


# --- keys ----------------------------------------------------------------------


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


@functools.cache
def code_version() -> str:
    """Hash of the source of the packages that produce results, computed once: the code this process runs."""
    return source_version()


def source_version() -> str:
    """Hash of those source files as they are on disk now: the code a freshly started worker runs."""
    root = Path(__file__).resolve().parents[2]
    h = hashlib.sha256()
    for pkg in CODE_PACKAGES:
        for path in sorted((root / pkg).rglob("*")):
            rel = path.relative_to(root).as_posix()
            if (not path.is_file() or path.suffix not in CODE_SUFFIXES or "__pycache__" in rel
                    or rel in PRESENTATION_FILES):
                continue
            h.update(rel.encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def map_digest(map_yaml: Path) -> str:
    """Hash of a map_server YAML and the image it names."""
    import yaml

    data = map_yaml.read_bytes()
    parts = [data]
    try:
        meta = yaml.safe_load(data)
        image = (map_yaml.parent / meta["image"]) if isinstance(meta, dict) and "image" in meta else None
    except yaml.YAMLError:
        image = None
    if image is not None and image.is_file():
        parts.append(image.read_bytes())
    return _sha(b"\0".join(parts))


def scenario_fingerprint(sc, code: str | None = None) -> dict:
    """What, besides the run spec, decides a run's result (``code`` defaults to this process's)."""
    cfg = Path(sc.config_path) if sc.config_path is not None else None
    return {"format": STORE_FORMAT,
            "config": _sha(cfg.read_bytes()) if cfg is not None and cfg.is_file() else "none",
            "map": map_digest(Path(sc.map_path)),
            "code": code or code_version(),
            # a --profile changes results without changing the config file
            "params": sc.params.to_dict(),
            # faulty links change results without changing the config file
            "links": sc.links.to_json() if getattr(sc, "links", None) is not None and not sc.links.perfect
            else None}


def run_key(fingerprint: dict, spec: RunSpec) -> str:
    blob = json.dumps({**fingerprint, **asdict(spec)}, sort_keys=True).encode()
    return _sha(blob)[:24]


# --- the store -----------------------------------------------------------------


class RunStore:
    """``DIR/runs/<key>.json``, one finished run each, written atomically."""

    def __init__(self, out: str | Path):
        self.dir = Path(out) / "runs"

    def path(self, key: str) -> Path:
        return self.dir / f"{key}.json"

    def has(self, key: str) -> bool:
        return self.path(key).is_file()

    def load(self, key: str) -> dict | None:
        try:
            return json.loads(self.path(key).read_text())
        except (OSError, json.JSONDecodeError):
            return None  # missing or torn by an earlier crash: run it again

    def save(self, key: str, record: dict) -> Path:
        self.dir.mkdir(parents=True, exist_ok=True)
        path = self.path(key)
        tmp = path.with_name(f".{key}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(record) + "\n")
        tmp.replace(path)
        return path

    def count(self) -> int:
        return sum(1 for _ in self.dir.glob("*.json")) if self.dir.is_dir() else 0


# --- one run (in a worker) -----------------------------------------------------


def simulate(sc, spec: RunSpec) -> dict:
    """The default runner: one in-process run through the real frames, no wire log."""
    from services.runtime.runs import run_one
    from services.runtime.config import trial_team

    team = sc.team if spec.trial is None else trial_team(sc, spec.trial, spec.seed)
    budget = spec.budget if spec.budget is not None else sc.sim.budget_cells
    # The fast path (no decoding) on perfect links; tests check it equals the full one.
    res = run_one(sc, spec.framework, budget, team, spec.trial, None, wire_log=False, fast=True)
    return res.to_json()


def _one_line(exc: BaseException) -> str:
    msg = " ".join(str(exc).split()) or "(no message)"
    tb = traceback.extract_tb(exc.__traceback__)
    where = f" [{Path(tb[-1].filename).name}:{tb[-1].lineno}]" if tb else ""
    return f"{type(exc).__name__}: {msg}{where}"[:300]


def execute_run(sc, spec: RunSpec, runner: Runner | None = None) -> dict:
    """Run one spec and return its record; an exception becomes a failed record, never escapes."""
    record: dict[str, Any] = {"map": sc.name, **asdict(spec), "code": code_version(),
                              "status": "failed", "error": None, "result": None}
    try:
        result = (runner or simulate)(sc, spec)
        record["result"] = result
        record["status"] = "ok" if result.get("all_reached") else "unreached"
    except Exception as exc:  # noqa: BLE001 - one bad run must not stop a sweep
        record["error"] = _one_line(exc)
    return record


def _worker_init() -> None:
    import signal

    os.environ.update(BLAS_ENV)
    # The parent decides what Ctrl-C means; a worker killed mid-run would break the pool.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # Import the code that makes results, then hash the files: the version then names the code this worker runs.
    import services.runtime.runs  # noqa: F401
    code_version()


# --- executors -----------------------------------------------------------------


@contextlib.contextmanager
def _blas_env() -> Iterator[None]:
    """Spawned workers inherit os.environ: set the BLAS thread counts before they start."""
    saved = {k: os.environ.get(k) for k in BLAS_ENV}
    os.environ.update(BLAS_ENV)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class Interrupted(Exception):
    pass


def _run_local(sc, specs: list[RunSpec], jobs: int, runner: Runner | None,
               on_done: Callable[[RunSpec, dict], None]) -> None:
    if jobs == 1:
        for spec in specs:
            on_done(spec, execute_run(sc, spec, runner))
        return
    import concurrent.futures as cf
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    with _blas_env():
        pool = cf.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_worker_init)
    futures: dict = {}
    try:
        futures = {pool.submit(execute_run, sc, spec, runner): spec for spec in specs}
        for fut in cf.as_completed(futures):
            on_done(futures[fut], _future_record(sc, futures[fut], fut))
    except KeyboardInterrupt:
        running = [f for f in futures if not f.cancel() and not f.done()]
        print(f"\ninterrupted: waiting for {len(running)} running run(s) (Ctrl-C again to abandon them)",
              file=sys.stderr)
        try:
            for fut in cf.as_completed(running):
                on_done(futures[fut], _future_record(sc, futures[fut], fut))
        except KeyboardInterrupt:
            for p in list(getattr(pool, "_processes", {}).values()):
                p.terminate()  # our own workers, by handle
        pool.shutdown(wait=False, cancel_futures=True)
        raise Interrupted() from None
    pool.shutdown(wait=True)


def _future_record(sc, spec: RunSpec, fut) -> dict:
    try:
        return fut.result()
    except Exception as exc:  # noqa: BLE001 - a worker that died (or could not unpickle) is a failed run
        return {"map": sc.name, **asdict(spec), "code": None, "status": "failed",
                "error": _one_line(exc), "result": None}


def _run_dask(sc, specs: list[RunSpec], jobs: int, scheduler: str | None, runner: Runner | None,
              on_done: Callable[[RunSpec, dict], None]) -> None:
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise UserError('--executor dask: dask is not installed (pip install "dask[distributed]")') from None
    cluster = None
    try:
        if scheduler:
            client = Client(scheduler, timeout="20s")
        else:
            cluster = LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True,
                                   host="127.0.0.1", dashboard_address=None)
            client = Client(cluster)
    except OSError as exc:
        raise UserError(f"--scheduler: cannot reach {scheduler or 'a local cluster'}: {exc}") from None
    futures: dict = {}
    try:
        sc_future = client.scatter(sc, broadcast=True)
        futures = {client.submit(execute_run, sc_future, spec, runner, pure=False): spec for spec in specs}
        for fut in as_completed(list(futures)):
            on_done(futures[fut], _future_record(sc, futures[fut], fut))
    except KeyboardInterrupt:
        client.cancel(list(futures))
        raise Interrupted() from None
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


# --- the sweep -----------------------------------------------------------------


@dataclass
class SweepResult:
    out: Path
    records: list[dict]          # trial runs, plan order
    team_records: list[dict]     # the config team's runs
    planned: int = 0
    ran: int = 0
    reused: int = 0
    stored: int = 0             # new runs written to the store (ran minus failed)
    failed: int = 0
    unreached: int = 0
    interrupted: bool = False
    table_budget: int | None = None
    files: dict[str, Path] = field(default_factory=dict)


def default_jobs() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def choose_table_budget(budgets: Sequence[int], requested: int | None) -> int:
    """The requested budget, else 27 if swept, else the swept budget closest to 27 (lower on ties)."""
    if requested is not None:
        return requested
    if not budgets or DEFAULT_TABLE_BUDGET in budgets:
        return DEFAULT_TABLE_BUDGET
    return min(budgets, key=lambda b: (abs(b - DEFAULT_TABLE_BUDGET), b))


def run_sweep(sc, out: str | Path, *, frameworks: Sequence[str], budgets: Sequence[int], trials: int,
              seed: int | None = None, jobs: int | None = None, executor: str = "local",
              scheduler: str | None = None, table_budget: int | None = None,
              runner: Runner | None = None, progress: bool = True, log=None) -> SweepResult:
    """Run (or reuse from ``out/runs``) every run of the sweep; returns the records in plan order.

    A table budget that is not among ``budgets`` is added to the MILP runs, so the
    table's MILP rows always have their trials. Ctrl-C returns the finished runs with
    ``interrupted=True``.
    """
    log = log or sys.stderr
    if trials < 1:
        raise UserError(f"--trials: must be >= 1 (got {trials})")
    jobs = default_jobs() if jobs is None else jobs
    if jobs < 1:
        raise UserError(f"--jobs: must be >= 1 (got {jobs})")
    if executor not in ("local", "dask"):
        raise UserError(f"--executor: must be local or dask (got {executor!r})")
    if scheduler and executor != "dask":
        raise UserError("--scheduler: only with --executor dask")
    seed = sc.sim.seed if seed is None else seed
    if seed < 0:
        raise UserError(f"--seed: must be >= 0 (got {seed})")
    tb = choose_table_budget(budgets, table_budget)
    if tb < 0:
        raise UserError(f"--table-budget: must be >= 0 (got {tb})")
    run_budgets = sorted(set(budgets) | ({tb} if any(is_milp(f) for f in frameworks) else set()))
    specs = plan_runs(list(frameworks), run_budgets, trials, seed, config_team_budget=tb)
    out = Path(out)
    store = RunStore(out)
    # Worker processes start fresh and run the files as they are now; jobs=1 runs the code already imported here.
    code = code_version() if jobs == 1 and executor == "local" else source_version()
    fp = scenario_fingerprint(sc, code)
    keys = {spec: run_key(fp, spec) for spec in specs}
    done: dict[RunSpec, dict] = {}
    for spec in specs:
        rec = store.load(keys[spec]) if store.has(keys[spec]) else None
        if rec is not None:
            done[spec] = rec
    todo = [s for s in specs if s not in done]
    res = SweepResult(out, [], [], planned=len(specs), reused=len(done), table_budget=tb)
    print(f"{sc.name}: {len(specs)} runs ({trials} trials, {', '.join(frameworks)}; "
          f"budgets {','.join(map(str, run_budgets))}), {len(done)} already in {store.dir}, "
          f"{len(todo)} to run on {jobs} {'worker' if jobs == 1 else 'workers'} ({executor})", file=log)

    from tqdm import tqdm

    bar = tqdm(total=len(todo), desc=sc.name, unit="run", file=sys.stderr, disable=not progress or not todo,
               dynamic_ncols=True, smoothing=0.1)

    def on_done(spec: RunSpec, rec: dict) -> None:
        if rec.get("status") != "failed" and rec.get("code") != code:
            # Made by other code (edited during the sweep, or a stale cluster worker): keep it under its own
            # version's key, where a rerun with that code finds it, but it is not a result of this sweep's code.
            other = run_key({**fp, "code": rec["code"]}, spec)
            store.save(other, {**rec, "key": other})
            rec = {**rec, "status": "failed", "result": None,
                   "error": f"made by code version {rec['code']}, not {code} (the code changed during the sweep; "
                            "rerun to run it with one version)"}
        rec["key"] = keys[spec]
        if rec["status"] != "failed":
            store.save(keys[spec], rec)
            res.stored += 1
        done[spec] = rec
        res.ran += 1
        if rec["status"] != "ok":
            bar.write(f"{rec['status']}: {sc.name} {spec.label}"
                      + (f": {rec['error']}" if rec.get("error") else ""), file=sys.stderr)
        bar.update(1)

    try:
        if todo:
            if executor == "dask":
                _run_dask(sc, todo, jobs, scheduler, runner, on_done)
            else:
                _run_local(sc, todo, jobs, runner, on_done)
    except (KeyboardInterrupt, Interrupted):
        res.interrupted = True
    finally:
        bar.close()
    res.records = [done[s] for s in specs if s.trial is not None and s in done]
    res.team_records = [done[s] for s in specs if s.trial is None and s in done]
    allrec = res.records + res.team_records
    res.failed = sum(r["status"] == "failed" for r in allrec)
    res.unreached = sum(r["status"] == "unreached" for r in allrec)
    if res.interrupted:
        kept = res.reused + res.stored
        print(f"interrupted: kept {kept} finished runs in {store.dir} ({res.stored} new); "
              f"rerun the same command to run the other {len(specs) - kept}", file=log)
    return res
