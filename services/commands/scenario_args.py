"""The scenario arguments shared by run, launch, demo, the services, the SITLs and the experiment commands."""
from __future__ import annotations

import argparse

from services.commands.argtypes import nonneg_int, probability
from services.core.scenario import FRAMEWORKS, Scenario
from services.runtime.config import load_config, trial_team
from sim_vehicles.mapio import UNKNOWN_POLICIES
from services.core.scenario import scenario_b0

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
    add_profile_arg(p)
    p.add_argument("--unknown", choices=UNKNOWN_POLICIES, default=None,
                   help="the map's unknown cells (map_saver's grey 205) are occupied, free, or an error "
                        "(default: the config's unknown:, else occupied)")
    p.add_argument("--crop-known", action="store_true", default=None,
                   help="cut the map to the smallest box holding its known cells (default: the config's "
                        "crop_known:, else no); the config's team cells stay the map file's cells")
    f = p.add_argument_group("faulty links", "seeded radio faults on every link (default: the config's links:, "
                             "else perfect links as the paper assumes)")
    f.add_argument("--link-loss", type=probability, metavar="P", help="probability a frame is lost")
    f.add_argument("--link-delay", type=nonneg_int, metavar="N", help="steps a frame is delayed")
    f.add_argument("--link-dup", type=probability, metavar="P", help="probability a frame arrives twice")
    f.add_argument("--link-reorder", type=probability, metavar="P", help="probability a frame is held back a step")
    f.add_argument("--outage", action="append", metavar="FROM:TO", help="steps FROM..TO lose every frame (repeatable)")
    f.add_argument("--link-seed", type=nonneg_int, metavar="S", help="seed of the link faults")


def add_profile_arg(p: argparse.ArgumentParser) -> None:
    from services.core.params import PROFILES

    p.add_argument("--profile", choices=sorted(PROFILES), default="paper",
                   help="paper: the config's parameters (the paper's by default); beyond: plus every extension "
                        "beyond the paper that measured better (docs/decisions.md) (default: %(default)s)")


def apply_profile(sc: Scenario, profile: str | None) -> Scenario:
    """``sc`` with its params under ``profile`` (None or paper: unchanged)."""
    if profile and profile != "paper":
        sc.params = sc.params.with_profile(profile)
    return sc


def resolve_scenario(args: argparse.Namespace) -> tuple[Scenario, object, int]:
    """(scenario, team, budget_cells) from the shared arguments."""
    from protocol.errors import UserError

    if getattr(args, "seed", None) is not None and args.trial is None:
        raise UserError("--seed: seeds the random teams of --trial; give --trial K too (or drop --seed)")
    sc = apply_profile(load_config(args.config, args.map, validate_team=args.trial is None,
                                   unknown=getattr(args, "unknown", None),
                                   crop_known=getattr(args, "crop_known", None)),
                       getattr(args, "profile", None))
    b0 = scenario_b0(sc)
    if args.budget_bits is not None:
        budget = args.budget_bits // b0
        if args.budget_bits and not budget:
            raise UserError(f"--budget-bits {args.budget_bits}: less than one cell (b0 = {b0} bits on this map), "
                            f"so no map data could ever be sent; give at least {b0} (or 0 on purpose)")
    elif args.budget_cells is not None:
        budget = args.budget_cells
    else:
        budget = sc.sim.budget_cells
    team = trial_team(sc, args.trial, args.seed) if args.trial is not None else sc.team
    sc.links = link_plan(args, sc)
    return sc, team, budget


def add_foxglove_arg(p: argparse.ArgumentParser) -> None:
    """``--foxglove [HOST:PORT]`` of run and launch (services.runtime.live)."""
    p.add_argument("--foxglove", nargs="?", const="", default=None, metavar="HOST:PORT",
                   help="serve the wire log's channels live to the Foxglove app over its WebSocket protocol "
                        "(Foxglove's SDK; default 127.0.0.1:8765)")
