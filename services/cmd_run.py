"""``flysend run`` and ``flysend demo``: the in-process simulator from the command line."""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from protocol.errors import UserError
from services.argtypes import nonneg_int, probability
from services.config import FRAMEWORK_LABELS, FRAMEWORKS, Scenario, load_config, scenario_b0, trial_team
from services.simulator import RunResult, run_simulation

DEFAULT_CONFIG = "configs/terrain32.yaml"


LINK_FLAGS = ("link_loss", "link_delay", "link_dup", "link_reorder", "outage", "link_seed")


def link_plan(args: argparse.Namespace, sc: Scenario):
    """The config's links, with the command line's flags over its default model."""
    from dataclasses import replace

    from protocol.faults import LinkPlan, parse_outage

    plan = sc.links or LinkPlan()
    m = plan.default
    changes = {}
    for flag, field_ in (("link_loss", "loss"), ("link_delay", "delay"), ("link_dup", "dup"),
                         ("link_reorder", "reorder")):
        if getattr(args, flag, None) is not None:
            changes[field_] = getattr(args, flag)
    if getattr(args, "outage", None):
        changes["outages"] = tuple(parse_outage(o) for o in args.outage)
    if changes:
        plan = replace(plan, default=replace(m, **changes))
    if getattr(args, "link_seed", None) is not None:
        plan = replace(plan, seed=args.link_seed)
    return plan


def add_scenario_args(p: argparse.ArgumentParser, *, framework: bool = True) -> None:
    """Arguments shared by run, launch and the experiment commands."""
    p.add_argument("--config", default=DEFAULT_CONFIG, help="scenario YAML (default: %(default)s)")
    if framework:
        p.add_argument("--framework", required=True, choices=sorted(FRAMEWORKS),
                       help="ui, fi0, fi1, milp0 or milp1 (Section IV)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--budget-cells", type=nonneg_int, help="budget B in cells per period (default: the config's)")
    g.add_argument("--budget-bits", type=nonneg_int, help="budget B in bits per period; cells = floor(B / b0)")
    p.add_argument("--trial", type=nonneg_int, help="the K-th seeded random team instead of the config's team")
    p.add_argument("--seed", type=nonneg_int, help="base seed of the random teams (default: the config's)")
    p.add_argument("--map", help="a ROS map_server YAML to use instead of the config's map")
    f = p.add_argument_group("faulty links", "seeded radio faults on every link (default: the config's links:, "
                             "else perfect links as the paper assumes)")
    f.add_argument("--link-loss", type=probability, metavar="P", help="probability a frame is lost")
    f.add_argument("--link-delay", type=nonneg_int, metavar="N", help="steps a frame is delayed")
    f.add_argument("--link-dup", type=probability, metavar="P", help="probability a frame arrives twice")
    f.add_argument("--link-reorder", type=probability, metavar="P", help="probability a frame is held back a step")
    f.add_argument("--outage", action="append", metavar="FROM:TO", help="steps FROM..TO lose every frame (repeatable)")
    f.add_argument("--link-seed", type=nonneg_int, metavar="S", help="seed of the link faults")


def resolve_scenario(args: argparse.Namespace) -> tuple[Scenario, object, int]:
    """(scenario, team, budget_cells) from the shared arguments."""
    sc = load_config(args.config, args.map, validate_team=args.trial is None)
    b0 = scenario_b0(sc)
    if args.budget_bits is not None:
        budget = args.budget_bits // b0
    elif args.budget_cells is not None:
        budget = args.budget_cells
    else:
        budget = sc.sim.budget_cells
    team = trial_team(sc, args.trial, args.seed) if args.trial is not None else sc.team
    sc.links = link_plan(args, sc)
    return sc, team, budget


def write_result(res: RunResult, out: Path) -> Path:
    from services.results import save_run

    return save_run(res, out)


def make_transport(sc: Scenario, framework: str, budget: int | None, team, run_id: str = "run", *, on_reject=None,
                   counting: bool = False):
    """The in-process bus transport: real MAVLink 2 frames through a budget gate.

    ``counting``: the sweep's fast path on perfect links — map cells encoded and
    metered by the same codec and gate, values handed over without decoding.
    """
    from protocol.cells import CellCodec, cell_bits
    from protocol.transport import BusTransport, CountingTransport

    occ_bits, coord_bits, _ = cell_bits(sc.width, sc.height, sc.params.phi_max)
    codec = CellCodec(occ_bits, coord_bits, scenario_b0(sc))
    policy = FRAMEWORKS[framework][0]
    budget_bits = budget * codec.b0 if policy == "milp" else None
    if counting and (sc.links is None or sc.links.perfect):
        return CountingTransport(run_id, list(range(1, len(team.seekers) + 1)), codec, (sc.width, sc.height),
                                 budget_bits=budget_bits, period_steps=sc.params.T)
    return BusTransport(run_id, list(range(1, len(team.seekers) + 1)), codec, (sc.width, sc.height),
                        budget_bits=budget_bits, period_steps=sc.params.T, on_reject=on_reject,
                        signing=signing_config(), links=sc.links)


def signing_config(key_file: str | None = None):
    """MAVLink 2 signing for every bus link when a key is configured ($FLYSEND_SIGNING_KEY or a key file).

    The signing timestamp follows a counter, not the wall clock: runs stay
    reproducible, and each link's timestamps still only grow.
    """
    import itertools
    import os

    from protocol.signing import SigningConfig, load_signing_key

    key = load_signing_key(os.environ, key_file)
    if key is None:
        return None
    ticks = itertools.count(1)
    return SigningConfig(key, 0, lambda: next(ticks))


def run_metadata(sc: Scenario, framework: str, budget: int | None, trial, run_id: str) -> dict:
    policy = FRAMEWORKS[framework][0]
    b0 = scenario_b0(sc)
    return {"b0_bits": b0, "budget_bits": budget * b0 if policy == "milp" else None,
            "budget_cells": budget if policy == "milp" else None, "period_steps": sc.params.T,
            "map": sc.name, "framework": framework, "run_id": run_id, "trial": trial,
            "width": sc.width, "height": sc.height, "version": flysend_version()}


def flysend_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("flysend")
    except PackageNotFoundError:
        return "unknown"


def run_one(sc: Scenario, framework: str, budget: int, team, trial, out: Path | None, *,
            wire_log: bool = True, fast: bool = False) -> RunResult:
    """One in-process run through the real frames; writes result.json (and wire.mcap) to ``out``."""
    from services.recording import WireRecorder

    t0 = time.perf_counter()  # wall time is measured here, at the adapter, never in the algorithms
    run_id = "run"
    recorder = None
    if out is not None and wire_log:
        out.mkdir(parents=True, exist_ok=True)
        holder: list = []
        transport = make_transport(sc, framework, budget, team, run_id,
                                   on_reject=lambda *a: holder[0].on_reject(*a) if holder else None)
        recorder = WireRecorder(out / "wire.mcap", run_metadata(sc, framework, budget, trial, run_id), transport)
        holder.append(recorder)
    else:
        transport = make_transport(sc, framework, budget, team, run_id, counting=fast)
    try:
        res = run_simulation(sc, framework, budget, team=team, trial=trial, transport=transport, recorder=recorder)
    finally:
        if recorder is not None:
            recorder.close()
    st = transport.stats()
    res.wire_bytes = sum(v for k, v in st["wire_bytes_by_key"].items() if k.endswith("/cells"))
    counted_only = type(transport).__name__ == "CountingTransport"
    # The fast path meters only the map-cell frames: say so rather than under-count.
    res.extra["wire_bytes_total"] = None if counted_only else st["wire_bytes"]
    res.extra["frames"] = None if counted_only else st["frames"]
    res.extra["max_bits_per_period"] = st["max_bits_per_period"]
    res.extra["budget_refused"] = st["refused"]
    res.extra["rejections"] = st["rejections"]
    if sc.links is not None and not sc.links.perfect:
        res.extra["link"]["models"] = sc.links.to_json()
    if st["cells_sent"] != res.cells_sent:
        raise RuntimeError(f"bus counted {st['cells_sent']} cells, supporter {res.cells_sent}")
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
    """UI, FI₁ and MILP₁ on the default scenario: Table 1 and the Figure 8 frames.

    By default each framework runs as separate processes (``flysend launch``:
    a clock, the agent services and their simulated vehicles on a Zenoh bus);
    ``--in-process`` runs the same algorithms in this process. The numbers are
    the same either way.
    """
    from services.figures import draw_frames
    from services.results import load_run
    from services.tables import table1

    sc, team, budget = resolve_scenario(args)
    out = Path(args.out)
    rows = []
    for fw in ("ui", "fi1", "milp1"):
        if args.in_process:
            res = run_one(sc, fw, budget, team, args.trial, out / fw)
        else:
            rc = _launch(args, fw, budget, out / fw)
            if rc != 0:
                raise UserError(f"the {fw} launch failed (exit {rc}); see {out / fw / 'logs'}")
            res = load_run(out / fw)
        label = FRAMEWORK_LABELS[fw] + (f" (B={budget})" if fw.startswith("milp") else "")
        rows.append((label, res))
    fig = draw_frames(rows, out / "frames.png", phi_obs=sc.params.phi_obs, phi_max=sc.params.phi_max,
                      title=f"{sc.name}: UI, FI₁ and MILP₁ at B = {budget} cells")
    mode = "in one process" if args.in_process else "as separate processes (flysend launch)"
    print(f"{sc.name} ({sc.width}x{sc.height}), budget {budget} cells = {budget * scenario_b0(sc)} bits per period, "
          f"{mode}")
    print(table1(rows))
    print(f"figure: {fig}")
    print(f"results: {', '.join(str(out / fw / 'result.json') for fw in ('ui', 'fi1', 'milp1'))}")
    return 0 if all(r.all_reached for _, r in rows) else 1


def _launch(args: argparse.Namespace, framework: str, budget: int, out: Path) -> int:
    """One multi-process run (quietly: its output goes to out/logs/)."""
    from dataclasses import replace

    from services.launch_plan import DEFAULT_RUN_ID, _local_argv, plan
    from services.supervisor import Supervisor

    ns = argparse.Namespace(**vars(args))
    ns.framework, ns.budget_cells, ns.budget_bits, ns.out, ns.run_id = framework, budget, None, str(out), DEFAULT_RUN_ID
    specs = [replace(s, argv=_local_argv(s.argv)) for s in plan(ns, topology="local")]
    import io

    sink = io.StringIO()
    print(f"launching {framework}: {len(specs)} processes ...", flush=True)
    with Supervisor(specs, out, main="clock", stdout=sink, stderr=sink) as sup:
        return sup.wait()


def register(sub) -> None:
    p = sub.add_parser("run", help="run one scenario in-process and write result.json")
    add_scenario_args(p)
    p.add_argument("--out", required=True, help="output directory")
    p.set_defaults(func=cmd_run)

    d = sub.add_parser("demo", help="the default scenario under UI, FI1 and MILP1, as the paper's Table 1")
    add_scenario_args(d, framework=False)
    d.add_argument("--out", default="out/demo", help="output directory (default: %(default)s)")
    d.add_argument("--in-process", action="store_true",
                   help="run every agent in this process instead of launching separate processes")
    d.set_defaults(func=cmd_demo)
