"""``flysend sweep`` and ``flysend reproduce``: the paper's Section IV evaluation (Figures 6-7, Tables 1-2).

See :mod:`services.experiments.sweep` for the run list, the resumable store and the
executors, :mod:`services.experiments.report` for the files written.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from protocol.errors import UserError
from services.experiments.sweep import (DEFAULT_BUDGETS, DEFAULT_FRAMEWORKS, SweepResult, code_version, parse_budgets,
                                  parse_frameworks, run_sweep)

REPRODUCE_CONFIGS = ("configs/terrain32.yaml", "configs/terrain64.yaml", "configs/maze30.yaml")


def _int(minimum: int, what: str):
    def conv(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what} must be an integer, got {text!r}") from None
        if v < minimum:
            raise argparse.ArgumentTypeError(f"{what} must be >= {minimum}, got {v}")
        return v
    return conv


def write_outputs(res: SweepResult, sc, *, quiet: bool = False) -> dict[str, Path]:
    """summary.csv, team.csv, table.md and tradeoff.png for one sweep."""
    from services.experiments import report

    rows = [report.record_row(r) for r in res.records]
    team_rows = [report.record_row(r) for r in res.team_records]
    files = {
        "summary.csv": report.write_summary_csv(rows, res.out / "summary.csv"),
        "team.csv": report.write_summary_csv(team_rows, res.out / "team.csv"),
        "table.md": report.write_text(res.out / "table.md", report.table_markdown(
            rows, team_rows, res.table_budget, map_name=sc.name)),
        "tradeoff.png": report.draw_tradeoff(rows, res.out / "tradeoff.png",
                                             title=f"{sc.name}: communication–navigation trade-off "
                                                   f"({len({r['trial'] for r in rows})} trials)"),
    }
    res.files = files
    return files


def _sweep_one(config: str, out: Path, args: argparse.Namespace, frameworks, budgets, *,
               profile: str | None = None, outputs: bool = True) -> tuple[SweepResult, object]:
    from services.commands.scenario_args import apply_profile
    from services.runtime.config import load_config

    sc = apply_profile(load_config(config), profile if profile is not None else getattr(args, "profile", None))
    res = run_sweep(sc, out, frameworks=frameworks, budgets=budgets, trials=args.trials, seed=args.seed,
                    jobs=args.jobs, executor=args.executor, scheduler=args.scheduler,
                    table_budget=args.table_budget, progress=not args.no_progress)
    if outputs:
        write_outputs(res, sc)
    print(f"{sc.name}: {res.planned} runs, {res.ran} run now, {res.reused} reused, "
          f"{res.unreached} unreached, {res.failed} failed")
    return res, sc


def _print_files(files: dict[str, Path]) -> None:
    for name, path in files.items():
        print(f"  {name:13s} {path}")


def cmd_sweep(args: argparse.Namespace) -> int:
    frameworks = parse_frameworks(args.frameworks)
    budgets = parse_budgets(args.budget_cells)
    res, _ = _sweep_one(args.config, Path(args.out), args, frameworks, budgets)
    _print_files(res.files)
    if res.interrupted:
        raise KeyboardInterrupt
    return 1 if res.failed else 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from services.experiments import report

    frameworks = parse_frameworks(DEFAULT_FRAMEWORKS)
    budgets = parse_budgets(args.budget_cells)
    out = Path(args.out)
    t0 = time.perf_counter()
    maps, failed, reused, planned = [], 0, 0, 0
    for config in REPRODUCE_CONFIGS:
        if not Path(config).is_file():
            raise UserError(f"{config}: not found (run flysend reproduce from the flysend checkout)")
        sub = out / Path(config).stem
        res, sc = _sweep_one(config, sub, args, frameworks, budgets)
        failed += res.failed
        reused, planned = reused + res.reused, planned + res.planned
        maps.append(report.MapResult(
            sc.name, [report.record_row(r) for r in res.records], [report.record_row(r) for r in res.team_records],
            res.table_budget, sub, dict(res.files),
            sum((r.get("result") or {}).get("wall_s") or 0.0 for r in res.records + res.team_records)))
        if res.interrupted:
            raise KeyboardInterrupt
    beyond = []
    beyond_budgets = parse_budgets(args.beyond_budgets, option="--beyond-budgets") if args.beyond_budgets else budgets
    if not args.no_beyond:
        # The beyond profile changes only what MILP sends (UI and FI are the same under both): MILP₁ only.
        for config, mr in zip(REPRODUCE_CONFIGS, maps):
            sub = mr.dir / "beyond"
            res, sc = _sweep_one(config, sub, args, ["milp1"], beyond_budgets, profile="beyond", outputs=False)
            failed += res.failed
            reused, planned = reused + res.reused, planned + res.planned
            rows = [report.record_row(r) for r in res.records]
            report.write_summary_csv(rows, sub / "summary.csv")
            beyond.append(report.MapResult(sc.name, rows, [report.record_row(r) for r in res.team_records],
                                           res.table_budget, sub, {"summary.csv": sub / "summary.csv"}))
            if res.interrupted:
                raise KeyboardInterrupt
    elapsed = time.perf_counter() - t0
    text = report.report_markdown(maps, out, trials=args.trials, budgets=budgets, elapsed_s=elapsed,
                                  code=code_version(), beyond=beyond, reused=reused, planned=planned)
    path = report.write_text(out / "report.md", text)
    for mr in maps:
        print(f"{mr.name}:")
        _print_files(mr.files)
    print(f"report: {path}  ({elapsed / 60:.1f} min)")
    return 1 if failed else 0


def _common(p: argparse.ArgumentParser, trials_default: int) -> None:
    p.add_argument("--trials", type=_int(1, "--trials"), default=trials_default,
                   help="random trial teams per map (default: %(default)s, the paper's)")
    p.add_argument("--budget-cells", default=DEFAULT_BUDGETS,
                   help="MILP budgets in cells per period: 3,6,9 or ranges start:stop:step (stop inclusive), "
                        "mixed: 3:30:3,40,50 (default: %(default)s)")
    p.add_argument("--jobs", type=_int(1, "--jobs"), help="parallel runs (default: the number of cores)")
    p.add_argument("--seed", type=_int(0, "--seed"), help="base seed of the trial teams (default: the config's)")
    p.add_argument("--table-budget", type=_int(0, "--table-budget"),
                   help="the MILP budget of table.md (default: 27, or the swept budget closest to it)")
    p.add_argument("--executor", choices=("local", "dask"), default="local",
                   help="local processes (default) or a Dask distributed cluster")
    p.add_argument("--scheduler", help="with --executor dask: tcp://HOST:PORT of a running scheduler "
                                       "(default: a LocalCluster of --jobs workers on 127.0.0.1)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def register(sub) -> None:
    p = sub.add_parser("sweep", help="run a scenario over trials, frameworks and budgets (Figures 6-7, Tables 1-2)")
    p.add_argument("--config", default="configs/terrain32.yaml", help="scenario YAML (default: %(default)s)")
    p.add_argument("--frameworks", default=DEFAULT_FRAMEWORKS,
                   help="comma-separated: ui, fi0, fi1, milp0, milp1 (default: %(default)s)")
    p.add_argument("--out", required=True, help="output directory (finished runs are kept in OUT/runs)")
    from services.commands.scenario_args import add_profile_arg

    add_profile_arg(p)
    _common(p, 50)
    p.set_defaults(func=cmd_sweep)

    r = sub.add_parser("reproduce", help="sweep terrain32, terrain64 and maze30 and write report.md against the paper")
    r.add_argument("--out", required=True, help="output directory (one sub-directory per map)")
    r.add_argument("--no-beyond", action="store_true",
                   help="skip the MILP₁ sweeps under --profile beyond (report.md's profile section)")
    r.add_argument("--beyond-budgets", help="the MILP₁ budgets of the beyond sweeps (default: --budget-cells's)")
    _common(r, 50)
    r.set_defaults(func=cmd_reproduce)


if __name__ == "__main__":  # pragma: no cover
    from services.commands.cli import OneLineParser

    parser = OneLineParser(prog="flysend")
    register(parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser))
    a = parser.parse_args()
    try:
        sys.exit(a.func(a))
    except UserError as exc:
        print(f"flysend: error: {exc}", file=sys.stderr)
        sys.exit(2)
