"""``flysend run`` and ``flysend demo``: the in-process simulator from the command line."""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from protocol.errors import UserError
from services.config import FRAMEWORK_LABELS, FRAMEWORKS, Scenario, load_config, scenario_b0, trial_team
from services.simulator import RunResult, run_simulation

DEFAULT_CONFIG = "configs/terrain32.yaml"


def _nonneg_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {v}")
    return v


def add_scenario_args(p: argparse.ArgumentParser, *, framework: bool = True) -> None:
    """Arguments shared by run, launch and the experiment commands."""
    p.add_argument("--config", default=DEFAULT_CONFIG, help="scenario YAML (default: %(default)s)")
    if framework:
        p.add_argument("--framework", required=True, choices=sorted(FRAMEWORKS),
                       help="ui, fi0, fi1, milp0 or milp1 (Section IV)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--budget-cells", type=_nonneg_int, help="budget B in cells per period (default: the config's)")
    g.add_argument("--budget-bits", type=_nonneg_int, help="budget B in bits per period; cells = floor(B / b0)")
    p.add_argument("--trial", type=_nonneg_int, help="the K-th seeded random team instead of the config's team")
    p.add_argument("--seed", type=_nonneg_int, help="base seed of the random teams (default: the config's)")
    p.add_argument("--map", help="a ROS map_server YAML to use instead of the config's map")


def resolve_scenario(args: argparse.Namespace) -> tuple[Scenario, object, int]:
    """(scenario, team, budget_cells) from the shared arguments."""
    sc = load_config(args.config, args.map)
    b0 = scenario_b0(sc)
    if args.budget_bits is not None:
        budget = args.budget_bits // b0
    elif args.budget_cells is not None:
        budget = args.budget_cells
    else:
        budget = sc.sim.budget_cells
    team = trial_team(sc, args.trial, args.seed) if args.trial is not None else sc.team
    return sc, team, budget


def write_result(res: RunResult, out: Path) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    path = out / "result.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(res.to_json(), indent=2) + "\n")
    tmp.replace(path)
    return path


def run_one(sc: Scenario, framework: str, budget: int, team, trial, out: Path | None) -> RunResult:
    t0 = time.perf_counter()  # wall time is measured here, at the adapter, never in the algorithms
    res = run_simulation(sc, framework, budget, team=team, trial=trial)
    res.wall_s = round(time.perf_counter() - t0, 4)
    if out is not None:
        write_result(res, out)
    return res


def cmd_run(args: argparse.Namespace) -> int:
    from services.figures import draw_frames
    from services.tables import table1

    sc, team, budget = resolve_scenario(args)
    out = Path(args.out)
    res = run_one(sc, args.framework, budget, team, args.trial, out)
    label = FRAMEWORK_LABELS[args.framework]
    fig = draw_frames([(label, res)], out / "frames.png", phi_obs=sc.params.phi_obs, phi_max=sc.params.phi_max)
    print(table1([(label, res)]))
    print(f"result: {out / 'result.json'}  frames: {fig}")
    return 0 if res.all_reached else 1


def cmd_demo(args: argparse.Namespace) -> int:
    from services.figures import draw_frames
    from services.tables import table1

    sc, team, budget = resolve_scenario(args)
    out = Path(args.out)
    rows = []
    for fw in ("ui", "fi1", "milp1"):
        res = run_one(sc, fw, budget, team, args.trial, out / fw)
        label = FRAMEWORK_LABELS[fw] + (f" (B={budget})" if fw.startswith("milp") else "")
        rows.append((label, res))
    fig = draw_frames(rows, out / "frames.png", phi_obs=sc.params.phi_obs, phi_max=sc.params.phi_max,
                      title=f"{sc.name}: UI, FI₁ and MILP₁ at B = {budget} cells")
    print(f"{sc.name} ({sc.width}x{sc.height}), budget {budget} cells = {budget * scenario_b0(sc)} bits per period")
    print(table1(rows))
    print(f"figure: {fig}")
    print(f"results: {', '.join(str(out / fw / 'result.json') for fw in ('ui', 'fi1', 'milp1'))}")
    return 0 if all(r.all_reached for _, r in rows) else 1


def register(sub) -> None:
    p = sub.add_parser("run", help="run one scenario in-process and write result.json")
    add_scenario_args(p)
    p.add_argument("--out", required=True, help="output directory")
    p.set_defaults(func=cmd_run)

    d = sub.add_parser("demo", help="the default scenario under UI, FI1 and MILP1, as the paper's Table 1")
    add_scenario_args(d, framework=False)
    d.add_argument("--out", default="out/demo", help="output directory (default: %(default)s)")
    d.set_defaults(func=cmd_demo)
