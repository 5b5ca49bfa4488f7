"""``flysend loss-sweep``: the cost of loss — total cost and data as the radio loses more frames.

The paper assumes every cell arrives. This sweep runs the same seeded trials
with a growing frame-loss probability on every radio link (seeded, so the
same trial loses the same frames under every framework) and plots mean total
cost and mean data sent against the loss rate, beside UI (which does not care)
and FI (which resends everything every step anyway).
"""
from __future__ import annotations

import argparse
import csv
from dataclasses import replace
from pathlib import Path

import numpy as np

from protocol.errors import UserError


def parse_rates(text: str) -> list[float]:
    try:
        rates = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise UserError(f"--loss: expected comma-separated probabilities, got {text!r}") from None
    if not rates or any(not 0.0 <= r < 1.0 for r in rates):
        raise UserError(f"--loss: every rate must be in [0, 1), got {text!r}")
    return sorted(set(rates))


def cmd_loss_sweep(args: argparse.Namespace) -> int:
    from protocol.faults import LinkModel, LinkPlan
    from services.core.scenario import FRAMEWORK_LABELS
    from services.runtime.config import load_config
    from services.experiments.sweep import parse_frameworks, run_sweep

    rates = parse_rates(args.loss)
    frameworks = parse_frameworks(args.frameworks)
    base = load_config(args.config)
    out = Path(args.out)
    rows = []
    for rate in rates:
        sc = replace(base, links=LinkPlan(LinkModel(loss=rate), seed=args.link_seed))
        res = run_sweep(sc, out / f"loss_{rate:g}", frameworks=frameworks, budgets=[args.budget_cells],
                        trials=args.trials, seed=args.seed, jobs=args.jobs, progress=not args.no_progress)
        for rec in res.records:
            r = rec.get("result") or {}
            link = r.get("link") or {}
            rows.append({"loss": rate, "framework": rec["framework"], "trial": rec["trial"],
                         "status": rec["status"], "total_cost": r.get("total_cost"),
                         # a perfect link's fast path counts no radio frames: none were lost
                         "cells_sent": r.get("cells_sent"), "cells_resent": link.get("cells_resent", 0),
                         "cells_delivered": link.get("cells_delivered"), "frames_lost": link.get("frames_lost", 0),
                         "all_reached": r.get("all_reached")})
        print(f"loss {rate:g}: {res.planned} runs ({res.ran} run now, {res.reused} reused, "
              f"{res.failed} failed, {res.unreached} unreached)")
    csv_path = out / "loss.csv"
    with csv_path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    png = draw_loss(rows, out / "loss.png", frameworks, FRAMEWORK_LABELS,
                    title=f"{base.name}: cost of loss (B = {args.budget_cells} cells, {args.trials} trials)")
    print(f"table: {csv_path}\nfigure: {png}")
    return 0


def draw_loss(rows: list[dict], path: Path, frameworks, labels, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_c, ax_d) = plt.subplots(1, 2, figsize=(10, 4))
    for fw in frameworks:
        pts = sorted({r["loss"] for r in rows if r["framework"] == fw})
        costs = [[r["total_cost"] for r in rows if r["framework"] == fw and r["loss"] == p
                  and r["total_cost"] is not None] for p in pts]
        data = [[r["cells_sent"] for r in rows if r["framework"] == fw and r["loss"] == p
                 and r["cells_sent"] is not None] for p in pts]
        x = [100 * p for p in pts]
        ax_c.errorbar(x, [np.mean(c) for c in costs], yerr=[np.std(c) for c in costs], marker="o", capsize=3,
                      label=labels.get(fw, fw))
        ax_d.errorbar(x, [np.mean(d) for d in data], yerr=[np.std(d) for d in data], marker="o", capsize=3,
                      label=labels.get(fw, fw))
    ax_c.set_xlabel("frame loss (%)")
    ax_c.set_ylabel("mean total navigation cost")
    ax_d.set_xlabel("frame loss (%)")
    ax_d.set_ylabel("mean cells sent (incl. resends)")
    ax_d.set_yscale("log")
    for ax in (ax_c, ax_d):
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle(title)
    from services.experiments.figures import save_figure

    return save_figure(fig, path)


def register(sub) -> None:
    p = sub.add_parser("loss-sweep", help="total cost and data against the radio's frame-loss rate")
    p.add_argument("--config", default="configs/terrain32.yaml", help="scenario YAML (default: %(default)s)")
    p.add_argument("--frameworks", default="ui,fi1,milp1", help="comma-separated (default: %(default)s)")
    p.add_argument("--budget-cells", type=int, default=27, help="MILP budget in cells (default: %(default)s)")
    p.add_argument("--loss", default="0,0.1,0.2,0.3,0.4,0.5", help="loss rates (default: %(default)s)")
    p.add_argument("--trials", type=int, default=10, help="seeded trials per rate (default: %(default)s)")
    p.add_argument("--seed", type=int, default=None, help="base seed of the trial teams")
    p.add_argument("--link-seed", type=int, default=0, help="seed of the link faults (default: %(default)s)")
    p.add_argument("--jobs", type=int, default=None, help="parallel runs (default: the cores)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--out", required=True, help="output directory")
    p.set_defaults(func=cmd_loss_sweep)
