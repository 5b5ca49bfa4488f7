"""``flysend run`` and ``flysend demo``: the in-process simulator from the command line."""
from __future__ import annotations

import argparse
import os
from contextlib import contextmanager
from pathlib import Path

from protocol.errors import UserError
from services.commands.scenario_args import add_foxglove_arg, add_scenario_args, resolve_scenario
from services.core.scenario import FRAMEWORK_LABELS, scenario_b0
from services.runtime.runs import run_one


def cmd_run(args: argparse.Namespace) -> int:
    from services.experiments.figures import draw_frames
    from services.experiments.tables import table1

    sc, team, budget = resolve_scenario(args)  # every check before anything is written
    out = Path(args.out)
    label = FRAMEWORK_LABELS[args.framework]
    with staged_out(out, getattr(args, "force", False)) as tmp:
        live = None
        if getattr(args, "foxglove", None) is not None:
            from services.runtime.live import FoxgloveLive, parse_address

            live = FoxgloveLive(*parse_address(args.foxglove))
            print(f"foxglove: live view at {live.url}", flush=True)
        try:
            res = run_one(sc, args.framework, budget, team, args.trial, tmp, live=live)
        finally:
            if live is not None:
                live.close()
        draw_frames([(label, res)], tmp / "frames.png", phi_obs=sc.params.phi_obs, phi_max=sc.params.phi_max)
    print(table1([(label, res)]))
    print(f"result: {out / 'result.json'}  frames: {out / 'frames.png'}")
    return 0 if res.all_reached else 1


def check_out(out: Path, force: bool) -> None:
    """``--out`` must be a directory that is absent or empty, or ``force`` (UserError otherwise)."""
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: is a file, not a directory")
    if out.is_dir() and not force and any(out.iterdir()):
        raise UserError(f"--out {out}: is not empty (an earlier run?); pass --force to replace it")


@contextmanager
def staged_out(out: Path, force: bool):
    """A temporary sibling folder of ``out`` to write a run into, renamed to ``out`` once complete.

    A run that fails or is killed never leaves ``out`` half old, half new: the earlier
    run stays whole until the new one replaces it (a killed run leaves only a hidden
    ``.NAME.*.partial`` sibling, removed here on a Python exception).
    """
    import shutil
    import tempfile

    check_out(out, force)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    if out.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".old", dir=out.parent))
        os.replace(out, old / "run")
    os.replace(tmp, out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def cmd_demo(args: argparse.Namespace) -> int:
    """UI, FI₁ and MILP₁ on the default scenario: Table 1 and the Figure 8 frames.

    By default each framework runs as separate processes (``flysend launch``:
    a clock, the agent services and their simulated vehicles on a Zenoh bus);
    ``--in-process`` runs the same algorithms in this process. The numbers are
    the same either way.
    """
    from services.experiments.figures import draw_frames
    from services.runtime.results import load_run
    from services.experiments.tables import table1

    sc, team, budget = resolve_scenario(args)
    out = Path(args.out)
    rows = []
    fork_server = None
    if not args.in_process:
        from services.processes import zygote

        from services.commands.cli import FORK_SERVER_PRELOAD

        fork_server = zygote.take(FORK_SERVER_PRELOAD)  # one for the three launches (services/processes/zygote.py)
    try:
        for fw in ("ui", "fi1", "milp1"):
            if args.in_process:
                res = run_one(sc, fw, budget, team, args.trial, out / fw)
            else:
                rc = _launch(args, fw, budget, out / fw, fork_server)
                if rc != 0:
                    raise UserError(f"the {fw} launch failed (exit {rc}); see {out / fw / 'logs'}")
                res = load_run(out / fw)
            label = FRAMEWORK_LABELS[fw] + (f" (B={budget})" if fw.startswith("milp") else "")
            rows.append((label, res))
    finally:
        if fork_server is not None:
            fork_server.close()
    fig = draw_frames(rows, out / "frames.png", phi_obs=sc.params.phi_obs, phi_max=sc.params.phi_max,
                      title=f"{sc.name}: UI, FI₁ and MILP₁ at B = {budget} cells")
    mode = "in one process" if args.in_process else "as separate processes (flysend launch)"
    print(f"{sc.name} ({sc.width}x{sc.height}), budget {budget} cells = {budget * scenario_b0(sc)} bits per period, "
          f"{mode}")
    print(table1(rows))
    print(f"figure: {fig}")
    print(f"results: {', '.join(str(out / fw / 'result.json') for fw in ('ui', 'fi1', 'milp1'))}")
    return 0 if all(r.all_reached for _, r in rows) else 1


def _launch(args: argparse.Namespace, framework: str, budget: int, out: Path, fork_server=None) -> int:
    """One multi-process run (quietly: its output goes to out/logs/)."""
    from dataclasses import replace

    from services.processes.launch_plan import DEFAULT_RUN_ID, _local_argv, plan
    from services.processes.supervisor import Supervisor

    ns = argparse.Namespace(**vars(args))
    ns.framework, ns.budget_cells, ns.budget_bits, ns.out, ns.run_id = framework, budget, None, str(out), DEFAULT_RUN_ID
    specs = [replace(s, argv=_local_argv(s.argv)) for s in plan(ns, topology="local")]
    import io

    sink = io.StringIO()
    print(f"launching {framework}: {len(specs)} processes ...", flush=True)
    from services.commands.cmd_launch import run_environ

    with Supervisor(specs, out, main="clock", stdout=sink, stderr=sink, environ=run_environ(ns), parallel=True,
                    fork_server=fork_server) as sup:
        return sup.wait()


def register(sub) -> None:
    p = sub.add_parser("run", help="run one scenario in-process and write result.json")
    add_scenario_args(p)
    p.add_argument("--out", required=True, help="output directory (absent or empty, unless --force)")
    p.add_argument("--force", action="store_true", help="replace a non-empty --out (only once the new run is complete)")
    add_foxglove_arg(p)
    p.set_defaults(func=cmd_run)

    d = sub.add_parser("demo", help="the default scenario under UI, FI1 and MILP1, as the paper's Table 1")
    add_scenario_args(d, framework=False)
    d.add_argument("--out", default="out/demo", help="output directory (default: %(default)s)")
    d.add_argument("--in-process", action="store_true",
                   help="run every agent in this process instead of launching separate processes")
    d.set_defaults(func=cmd_demo)
