"""Sweep outputs: summary.csv, table.md (Tables 1-2), tradeoff.png (Figures 6-7) and report.md.

Everything here works on *rows*: one dict per run as written to summary.csv
(``framework``, ``budget_cells`` (None for UI/FI), ``trial``, ``status`` (ok,
unreached, failed), ``total_cost``, ``cells_sent``, ``seeker_costs`` ...).
Means are over the runs that finished (ok and unreached; a failed run has no
numbers); unreached runs are counted beside every mean, since a seeker that gave
up stops adding cost. "Data" is the supporter's cells sent (the paper's
Supporter Data); bits are cells x b0, so every ratio is the same in bits.
"""
from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from services.experiments.paper_tables import PAPER  # noqa: E402  (the paper's Tables 1-2)

LABELS = {"ui": "UI", "fi0": "FI₀", "fi1": "FI₁", "milp0": "MILP₀", "milp1": "MILP₁"}
BASE_FIELDS = ["map", "framework", "budget_cells", "trial", "seed", "status", "error", "total_cost",
               "cells_sent", "bits_sent", "wire_bytes", "all_reached", "steps", "wall_s", "cells_sent_paper"]
INT_FIELDS = {"budget_cells", "trial", "seed", "cells_sent", "bits_sent", "wire_bytes", "steps", "cells_sent_paper"}
FLOAT_FIELDS = {"total_cost", "wall_s"}



# --- rows ----------------------------------------------------------------------


def record_row(rec: Mapping) -> dict:
    """A sweep record (services.experiments.sweep) as a summary row."""
    res = rec.get("result") or {}
    seekers = res.get("seekers") or []
    return {
        "map": rec.get("map"), "framework": rec["framework"], "budget_cells": rec.get("budget"),
        "trial": rec.get("trial"), "seed": rec.get("seed"), "status": rec["status"], "error": rec.get("error"),
        "total_cost": res.get("total_cost"), "cells_sent": res.get("cells_sent"),
        "bits_sent": res.get("bits_sent"), "wire_bytes": res.get("wire_bytes"),
        "all_reached": res.get("all_reached"), "steps": res.get("steps"), "wall_s": res.get("wall_s"),
        "cells_sent_paper": res.get("cells_sent_paper"),
        "seeker_costs": [s["cost"] for s in seekers], "seeker_reached": [s["reached"] for s in seekers],
        "key": rec.get("key"),
    }


def write_summary_csv(rows: Sequence[Mapping], path: str | Path) -> Path:
    """One line per run; per-seeker columns seeker<k>_cost and seeker<k>_reached (k from 1)."""
    n = max((len(r.get("seeker_costs") or []) for r in rows), default=0)
    seek = [f for k in range(1, n + 1) for f in (f"seeker{k}_cost", f"seeker{k}_reached")]
    fields = BASE_FIELDS + seek + ["key"]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            line = {k: ("" if r.get(k) is None else r.get(k)) for k in BASE_FIELDS + ["key"]}
            for k, (c, ok) in enumerate(zip(r.get("seeker_costs") or [], r.get("seeker_reached") or []), 1):
                line[f"seeker{k}_cost"] = c
                line[f"seeker{k}_reached"] = ok
            w.writerow(line)
    tmp.replace(path)
    return path


def read_summary_csv(path: str | Path) -> list[dict]:
    """summary.csv back into typed rows (empty cells are None)."""
    out = []
    with Path(path).open(newline="") as f:
        for line in csv.DictReader(f):
            row: dict = {}
            for k, v in line.items():
                if v == "" or v is None:
                    row[k] = None
                elif k in INT_FIELDS:
                    row[k] = int(v)
                elif k in FLOAT_FIELDS or k.endswith("_cost"):
                    row[k] = float(v)
                elif k == "all_reached" or k.endswith("_reached"):
                    row[k] = v == "True"
                else:
                    row[k] = v
            n = sum(1 for k in line if k.startswith("seeker") and k.endswith("_cost"))
            costs = [row.pop(f"seeker{k}_cost") for k in range(1, n + 1)]
            reached = [row.pop(f"seeker{k}_reached") for k in range(1, n + 1)]
            while costs and costs[-1] is None:  # a run with fewer seekers (or none: failed)
                costs.pop()
                reached.pop()
            row["seeker_costs"], row["seeker_reached"] = costs, reached
            out.append(row)
    return out


# --- statistics ----------------------------------------------------------------


def _mean_sd(xs: Sequence[float]) -> tuple[float, float]:
    if not xs:
        return math.nan, math.nan
    m = sum(xs) / len(xs)
    sd = math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1)) if len(xs) > 1 else 0.0
    return m, sd


@dataclass
class Stats:
    """Mean and sample standard deviation over the finished runs of one (framework, budget)."""

    runs: int
    failed: int
    unreached: int
    cost: tuple[float, float]
    data: tuple[float, float]
    seekers: list[tuple[float, float]] = field(default_factory=list)
    data_paper: tuple[float, float] = (math.nan, math.nan)
    """Mean data under the paper's count (FI: n_h²·|R|·(steps + 1); MILP: as sent)."""

    @property
    def n(self) -> int:
        return self.runs - self.failed


def group_stats(rows: Iterable[Mapping]) -> dict[tuple[str, int | None], Stats]:
    groups: dict[tuple[str, int | None], list[Mapping]] = {}
    for r in rows:
        groups.setdefault((r["framework"], r.get("budget_cells")), []).append(r)
    out = {}
    for key, rs in groups.items():
        fin = [r for r in rs if _finished(r)]
        n_seek = max((len(r.get("seeker_costs") or []) for r in fin), default=0)
        seekers = [_mean_sd([r["seeker_costs"][k] for r in fin if len(r.get("seeker_costs") or []) > k])
                   for k in range(n_seek)]
        out[key] = Stats(len(rs), sum(r["status"] == "failed" for r in rs),
                         sum(r["status"] == "unreached" for r in rs),
                         _mean_sd([float(r["total_cost"]) for r in fin]),
                         _mean_sd([float(r["cells_sent"]) for r in fin]), seekers,
                         _mean_sd([float(paper_data(r)) for r in fin]))
    return out


def _finished(row: Mapping) -> bool:
    """A run with numbers (not failed); unreached runs count, as the tables say."""
    return row["status"] != "failed" and row.get("total_cost") is not None


def paper_data(row: Mapping) -> float:
    """A row's data under the paper's count (rows written before it existed: as sent)."""
    v = row.get("cells_sent_paper")
    return float(row["cells_sent"] if v is None else v)


def _budgets(stats: Mapping, fw: str) -> list[int]:
    return sorted(b for f, b in stats if f == fw and b is not None and not math.isnan(stats[(f, b)].cost[0]))


def _get(stats: Mapping, fw: str, budget: int | None = None) -> Stats | None:
    s = stats.get((fw, budget))
    return s if s is not None and s.n > 0 else None


# --- trade-off figure (Figures 6-7) --------------------------------------------


def tradeoff_points(stats: Mapping, index: int) -> dict:
    """The points of one panel: x = mean total cost / UI's mean, y = mean data / FI_index's mean.

    Returns ``{"milp": [(B, x, y), ...], "fi": (x, y) | None, "ui": (x, y) | None,
    "x_normalised": bool, "y_normalised": bool}``; without UI (or FI) that axis is the raw mean.
    """
    ui, fi = _get(stats, "ui"), _get(stats, f"fi{index}")
    xnorm = ui.cost[0] if ui and ui.cost[0] > 0 else None
    ynorm = fi.data[0] if fi and fi.data[0] > 0 else None

    def pt(s: Stats) -> tuple[float, float]:
        return (s.cost[0] / xnorm if xnorm else s.cost[0], s.data[0] / ynorm if ynorm else s.data[0])

    milp = [(b, *pt(stats[(f"milp{index}", b)])) for b in _budgets(stats, f"milp{index}")]
    return {"milp": milp, "fi": pt(fi) if fi else None, "ui": pt(ui) if ui else None,
            "x_normalised": xnorm is not None, "y_normalised": ynorm is not None}


def draw_tradeoff(rows: Sequence[Mapping], path: str | Path, *, title: str = "") -> Path:
    """Figures 6-7: one panel per supporter index (lawn-mower 0, utility-based 1), one green star per B."""
    stats = group_stats(rows)
    panels = [(i, name) for i, name in ((0, "lawn-mower (index 0)"), (1, "utility-based (index 1)"))
              if _get(stats, f"fi{i}") or _budgets(stats, f"milp{i}")]
    fig, axes = plt.subplots(1, max(1, len(panels)), figsize=(5.2 * max(1, len(panels)), 4.4), squeeze=False)
    if not panels:
        axes[0][0].text(0.5, 0.5, "no FI or MILP runs to plot", ha="center", va="center")
        axes[0][0].set_axis_off()
    for ax, (i, name) in zip(axes[0], panels):
        pts = tradeoff_points(stats, i)
        bs = [p[0] for p in pts["milp"]]
        xs = [p[1] for p in pts["milp"]]
        ys = [p[2] for p in pts["milp"]]
        ax.plot(xs, ys, color="green", linewidth=0.8, alpha=0.5)
        ax.scatter(xs, ys, marker="*", s=110, color="limegreen", edgecolor="darkgreen", zorder=3,
                   label=f"MILP{'₀₁'[i]} (B cells)")
        xr = (max(xs + [1.0]) - min(xs + [0.0])) or 1.0
        yr = (max(ys + [1.0]) - min(ys + [0.0])) or 1.0
        labelled: list[tuple[float, float]] = []
        for x, y, b in zip(xs, ys, bs):
            # crowded stars (large B saturates) keep the label of the first; the CSV has every value
            if all(abs(x - lx) > 0.04 * xr or abs(y - ly) > 0.04 * yr for lx, ly in labelled):
                ax.annotate(f"B={b}", (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7)
                labelled.append((x, y))
        if pts["fi"]:
            ax.scatter(*zip(pts["fi"]), marker="s", s=60, color="tab:blue", zorder=3, label=LABELS[f"fi{i}"])
        if pts["ui"]:
            ax.scatter(*zip(pts["ui"]), marker="o", s=60, color="tab:red", zorder=3, label="UI")
        ax.set_xlabel("mean total navigation cost / UI's" if pts["x_normalised"] else "mean total navigation cost")
        ax.set_ylabel(f"mean supporter data / {LABELS[f'fi{i}']}'s" if pts["y_normalised"]
                      else "mean supporter data (cells)")
        ax.set_title(name, fontsize=10)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    if title:
        fig.suptitle(title, fontsize=11)
    from services.experiments.figures import save_figure

    return save_figure(fig, path)


# --- tables (Tables 1-2) -------------------------------------------------------


def _md_table(head: Sequence[str], body: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(b) + " |" for b in body]
    return "\n".join(lines)


def _pm(ms: tuple[float, float], nd: int = 1) -> str:
    return "–" if math.isnan(ms[0]) else f"{ms[0]:.{nd}f} ± {ms[1]:.{nd}f}"


def table_markdown(rows: Sequence[Mapping], team_rows: Sequence[Mapping], budget: int, *,
                   map_name: str = "") -> str:
    """Tables 1 (utility-based) and 2 (lawn-mower) shaped: trial means ± sd, then the config team."""
    stats = group_stats(rows)
    team = {(r["framework"], r.get("budget_cells")): r for r in team_rows}
    n_seek = max([len(s.seekers) for s in stats.values()] + [len(r.get("seeker_costs") or []) for r in team_rows]
                 + [0])
    head = (["Framework (F)"] + [f"Seeker {k} Cost" for k in range(1, n_seek + 1)]
            + ["Total Cost", "Supporter Data (cells)", "runs", "unreached", "failed"])
    trials = sorted({r["trial"] for r in rows if r.get("trial") is not None})
    out = [f"# {map_name} — Tables 1–2 shaped, MILP at B = {budget} cells".strip(), "",
           f"Mean ± sample standard deviation over {len(trials)} random trial teams (the same teams for every "
           "framework). Means are over finished runs; unreached runs (a seeker gave up or hit the step limit) are "
           "included and counted; failed runs have no numbers and are counted.", ""]
    for index, title in ((1, "Table 1 shape: utility-based exploration (index 1)"),
                         (0, "Table 2 shape: lawn-mower exploration (index 0)")):
        order = [("ui", None), (f"fi{index}", None), (f"milp{index}", budget)]
        body = []
        for fw, b in order:
            s = stats.get((fw, b))
            if s is None:
                continue
            cells = [_pm(s.seekers[k]) if k < len(s.seekers) else "–" for k in range(n_seek)]
            body.append([LABELS[fw]] + cells + [_pm(s.cost), _pm(s.data, 0), str(s.runs), str(s.unreached),
                                               str(s.failed)])
        if body:
            out += [f"## {title}", "", _md_table(head, body), ""]
        tbody = []
        for fw, b in order:
            r = team.get((fw, b))
            if r is None:
                continue
            if r["status"] == "failed":
                tbody.append([LABELS[fw]] + ["–"] * n_seek + ["–", "–", "1", "0", "1"])
                continue
            cells = [f"{c:.1f}" + ("" if ok else "*") for c, ok in zip(r["seeker_costs"], r["seeker_reached"])]
            cells += ["–"] * (n_seek - len(cells))
            tbody.append([LABELS[fw]] + cells + [f"{r['total_cost']:.1f}", str(r["cells_sent"]), "1",
                                                str(int(r["status"] == "unreached")), "0"])
        if tbody:
            fig8 = " — the paper's Figure 8 team" if map_name == "terrain32" else ""
            out += [f"### The config's own team (`team:` of the config, one run{fig8}), index {index}", "",
                    _md_table(head, tbody), ""]
    if any(r["status"] == "unreached" for r in team_rows):
        out.append("\\* not reached (gave up or step limit)")
    failed = [r for r in list(rows) + list(team_rows) if r["status"] == "failed"]
    unreached = sum(r["status"] == "unreached" for r in list(rows) + list(team_rows))
    out.append(f"All runs of this sweep: {len(rows) + len(team_rows)}, unreached {unreached}, failed {len(failed)}.")
    for r in failed[:10]:
        t = "config team" if r.get("trial") is None else f"trial {r['trial']}"
        b = f" B={r['budget_cells']}" if r.get("budget_cells") is not None else ""
        out.append(f"- failed: {r['framework']}{b} {t}: {r.get('error')}")
    if len(failed) > 10:
        out.append(f"- … and {len(failed) - 10} more (see summary.csv)")
    return "\n".join(out) + "\n"


# --- ratios and observations (report.md) ---------------------------------------


def ratio_set(stats: Mapping, budget: int) -> dict[str, float | None]:
    """The paper's comparisons at one budget: cost and data of MILP vs FI per index, UI vs FI₁."""
    def r(a, b):
        return a / b if a is not None and b not in (None, 0) and not math.isnan(a) and not math.isnan(b) else None

    def c(fw, b=None):
        s = _get(stats, fw, b)
        return s.cost[0] if s else None

    def d(fw, b=None):
        s = _get(stats, fw, b)
        return s.data[0] if s else None

    def dp(fw, b=None):
        s = _get(stats, fw, b)
        return s.data_paper[0] if s else None

    return {"UI/FI₁ cost": r(c("ui"), c("fi1")), "MILP₁/FI₁ cost": r(c("milp1", budget), c("fi1")),
            paper_count_key(1): r(dp("milp1", budget), dp("fi1")),
            as_sent_key(1): r(d("milp1", budget), d("fi1")),
            "MILP₀/FI₀ cost": r(c("milp0", budget), c("fi0")),
            paper_count_key(0): r(dp("milp0", budget), dp("fi0")),
            as_sent_key(0): r(d("milp0", budget), d("fi0"))}


def paper_count_key(i: int) -> str:
    """The ratio of MILP_i's data over FI_i's, FI counted as the paper does: a full n_h x n_h window
    to every seeker, arrived ones included, every step (n_h²·|R|·(steps + 1))."""
    return f"MILP{'₀₁'[i]}/FI{'₀₁'[i]} data, paper's count"


def as_sent_key(i: int) -> str:
    """The ratio of MILP_i's data over FI_i's as really sent (windows clipped at the edge, none to arrived seekers)."""
    return f"MILP{'₀₁'[i]}/FI{'₀₁'[i]} data, as sent"


def paper_ratios() -> dict[str, float]:
    """The paper's Tables 1-2 ratios; its data are the paper's count, so "as sent" has no paper value."""
    p = {k: {"cost": v[0], "data": v[1]} for k, v in PAPER.items()}
    return {"UI/FI₁ cost": p["ui"]["cost"] / p["fi1"]["cost"],
            "MILP₁/FI₁ cost": p["milp1"]["cost"] / p["fi1"]["cost"],
            paper_count_key(1): p["milp1"]["data"] / p["fi1"]["data"],
            as_sent_key(1): None,
            "MILP₀/FI₀ cost": p["milp0"]["cost"] / p["fi0"]["cost"],
            paper_count_key(0): p["milp0"]["data"] / p["fi0"]["data"],
            as_sent_key(0): None}


@dataclass
class Observation:
    """One of the paper's summary observations tested on our data; ``holds`` None = not testable."""

    name: str
    holds: bool | None
    sentence: str


DATA_TOLERANCE = 0.01   # of FI's mean data: a step down smaller than this still counts as non-decreasing
COST_RHO_MAX = -0.5     # Spearman rank correlation of (B, mean cost) at most this = "broadly decreasing"


def _spearman(xs: Sequence[float], ys: Sequence[float]) -> float:
    from scipy.stats import spearmanr

    rho = spearmanr(xs, ys).statistic
    return float(rho) if rho == rho else 0.0


def _verdict(holds: bool | None) -> str:
    return {True: "Shown", False: "Not shown", None: "Not testable"}[holds]


def _milp_ratios(stats, base_of, field: str):
    """Every (map, index, B): MILP's mean ``field`` over its baseline's (``base_of(st, index)``).

    Returns (instances, [(map, index, B) with ratio >= 1], (worst ratio, map, index, B) or None).
    """
    inst, worse, worst = 0, [], None
    for m, st in stats.items():
        for i in (0, 1):
            base = base_of(st, i)
            if not base:
                continue
            ref = getattr(base, field)[0]
            for b in _budgets(st, f"milp{i}"):
                q = getattr(st[(f"milp{i}", b)], field)[0] / ref if ref > 0 else math.inf
                inst += 1
                if worst is None or q > worst[0]:
                    worst = (q, m, i, b)
                if q >= 1:
                    worse.append((m, i, b))
    return inst, worse, worst


def observations(per_map: Mapping[str, Sequence[Mapping]]) -> list[Observation]:
    """The paper's summary list, each decided from the trial rows of every map."""
    stats = {m: group_stats(rows) for m, rows in per_map.items()}
    obs = []

    # 1. less data than FI, every (map, index, B)
    inst, worse, worst = _milp_ratios(stats, lambda st, i: _get(st, f"fi{i}"), "data")
    if not inst:
        obs.append(Observation("less data than FI", None, "Less data than FI: not testable (no FI and MILP runs of "
                                                          "the same index)."))
    else:
        q, m, i, b = worst
        holds = not worse
        s = (f"{_verdict(holds)}: MILP sent less data than FI (same index) in {inst - len(worse)} of {inst} "
             f"(map, index, B) instances; the largest ratio is {q:.1%} of FI's data (MILP{'₀₁'[i]}, B={b}, {m}).")
        if worse:
            s += " At least FI's data: " + ", ".join(f"{m} MILP{'₀₁'[i]} B={b}" for m, i, b in worse[:6]) + "."
        obs.append(Observation("less data than FI", holds, s))

    # 2. lower cost than UI, every (map, index, B)
    inst, worse, worst = _milp_ratios(stats, lambda st, i: _get(st, "ui"), "cost")
    if not inst:
        obs.append(Observation("lower cost than UI", None, "Lower cost than UI: not testable (no UI and MILP runs)."))
    else:
        q, m, i, b = worst
        holds = not worse
        s = (f"{_verdict(holds)}: MILP's mean total cost was below UI's in {inst - len(worse)} of {inst} "
             f"(map, index, B) instances; the highest is {q:.2f}× UI's (MILP{'₀₁'[i]}, B={b}, {m}).")
        if worse:
            s += " Not below UI: " + ", ".join(f"{m} MILP{'₀₁'[i]} B={b}" for m, i, b in worse[:6]) + "."
        obs.append(Observation("lower cost than UI", holds, s))

    # 3. utility-based exploration lowers cost: FI₁ < FI₀ and MILP₁ < MILP₀ (mean over common budgets), per map
    parts, verdicts = [], []
    for m, st in stats.items():
        fi0, fi1 = _get(st, "fi0"), _get(st, "fi1")
        common = sorted(set(_budgets(st, "milp0")) & set(_budgets(st, "milp1")))
        checks = []
        if fi0 and fi1:
            checks.append(fi1.cost[0] < fi0.cost[0])
            fi_txt = f"FI₁/FI₀ {fi1.cost[0] / fi0.cost[0]:.2f}"
        else:
            fi_txt = "FI not run"
        if common:
            c0 = sum(st[("milp0", b)].cost[0] for b in common) / len(common)
            c1 = sum(st[("milp1", b)].cost[0] for b in common) / len(common)
            wins = sum(st[("milp1", b)].cost[0] < st[("milp0", b)].cost[0] for b in common)
            checks.append(c1 < c0)
            milp_txt = f"MILP₁/MILP₀ {c1 / c0:.2f} over {len(common)} budgets (MILP₁ lower at {wins})"
        else:
            milp_txt = "MILP₀/MILP₁ not both run"
        if checks:
            verdicts.append(all(checks))
            parts.append(f"{m}: {fi_txt}, {milp_txt}")
    holds = None if not verdicts else all(verdicts)
    obs.append(Observation("utility-based exploration lowers cost", holds,
                           f"{_verdict(holds)} (test: on each map FI₁'s mean cost < FI₀'s and MILP₁'s mean cost, "
                           f"averaged over the budgets, < MILP₀'s; shown on {sum(verdicts)} of {len(verdicts)} maps): "
                           + "; ".join(parts) + "." if parts else
                           "Utility-based exploration lowers cost: not testable (index 0 and 1 not both run)."))

    # 4. smooth trade-off as B grows
    parts, verdicts = [], []
    for m, st in stats.items():
        for i in (0, 1):
            bs = _budgets(st, f"milp{i}")
            if len(bs) < 3:
                continue
            data = [st[(f"milp{i}", b)].data[0] for b in bs]
            cost = [st[(f"milp{i}", b)].cost[0] for b in bs]
            fi = _get(st, f"fi{i}")
            tol = DATA_TOLERANCE * (fi.data[0] if fi else max(data))
            drops = [bs[k + 1] for k in range(len(bs) - 1) if data[k + 1] < data[k] - tol]
            rho = _spearman(bs, cost)
            ok = not drops and rho <= COST_RHO_MAX and cost[-1] < cost[0]
            verdicts.append(ok)
            parts.append(f"{m} MILP{'₀₁'[i]}: data {'non-decreasing' if not drops else 'drops at B=' + ','.join(map(str, drops))}, "
                         f"cost ρ={rho:+.2f}, cost B={bs[-1]}/B={bs[0]} {cost[-1] / cost[0]:.2f}"
                         + ("" if ok else " ✗"))
    holds = None if not verdicts else all(verdicts)
    obs.append(Observation(
        "smooth trade-off as B grows", holds,
        (f"{_verdict(holds)} (test: mean data non-decreasing in B, each step down at most "
         f"{DATA_TOLERANCE:.0%} of FI's mean data, and mean cost broadly decreasing: Spearman ρ(B, cost) ≤ "
         f"{COST_RHO_MAX} and lower at the largest B than at the smallest; {sum(verdicts)} of {len(verdicts)} "
         "curves pass): " + "; ".join(parts) + ".") if parts else
        "Smooth trade-off: not testable (fewer than 3 budgets)."))

    # 5. "more information is not always better": some MILP₀ B below the largest with lower mean cost than every
    # larger B and than FI₀ (the paper saw it on the maze)
    parts, found = [], {}
    for m, st in stats.items():
        bs = _budgets(st, "milp0")
        fi0 = _get(st, "fi0")
        if len(bs) < 2 or not fi0:
            continue
        cost = {b: st[("milp0", b)].cost[0] for b in bs}
        hits = [b for b in bs[:-1] if cost[b] < fi0.cost[0] and all(cost[b] < cost[c] for c in bs if c > b)]
        found[m] = hits
        parts.append(f"{m}: " + (f"B={','.join(map(str, hits))} (best {min(hits, key=cost.get)}: "
                                 f"{cost[min(hits, key=cost.get)] / fi0.cost[0]:.2f}× FI₀'s cost)" if hits else "none"))
    mazes = [m for m in found if "maze" in m.lower()]
    scope = mazes or list(found)
    holds = None if not scope else all(found[m] for m in scope)
    obs.append(Observation(
        "more information is not always better", holds,
        (f"{_verdict(holds)}{' on the maze' if mazes else ''} (test: some MILP₀ budget below the largest has a "
         "lower mean cost than every larger budget and than FI₀): " + "; ".join(parts) + ".") if parts else
        "More information is not always better: not testable (needs FI₀ and at least 2 MILP₀ budgets)."))
    return obs


def _fmt(x: float | None, pct: bool) -> str:
    if x is None:
        return "–"
    return f"{x:.1%}" if pct else f"{x:.2f}"


@dataclass
class MapResult:
    """One map's sweep, as report.md needs it."""

    name: str
    rows: list[dict]
    team_rows: list[dict]
    table_budget: int
    dir: Path
    files: dict[str, Path] = field(default_factory=dict)
    wall_s: float = 0.0


GOAL_COST = 1.02
"""The issue's goal for MILP₁ under --profile beyond: mean cost within 1.02× FI₁'s ..."""
GOAL_BITS = 0.05
"""... with at most 5 % of the bits the paper's FI₁ sends (the paper's count), at B = 27."""


def profile_points(paper_rows: Sequence[Mapping], beyond_rows: Sequence[Mapping]) -> dict:
    """MILP₁'s trade-off under both profiles against FI₁ (whose runs are the paper profile's: the
    profiles differ only in what MILP sends).

    Returns ``{"fi1": Stats | None, "paper": [(B, cost/FI₁, data/FI₁ as sent, data/FI₁ paper's count)],
    "beyond": [...]}``; bits are cells × b0 for both, so every data ratio is also a ratio of bits.
    """
    ps, bs = group_stats(paper_rows), group_stats(beyond_rows)
    fi = _get(ps, "fi1")

    def pts(st):
        if fi is None:
            return []
        return [(b, st[("milp1", b)].cost[0] / fi.cost[0], st[("milp1", b)].data[0] / fi.data[0],
                 st[("milp1", b)].data[0] / fi.data_paper[0]) for b in _budgets(st, "milp1")]

    return {"fi1": fi, "paper": pts(ps), "beyond": pts(bs)}


def paired_ratio_se(fi_rows: Sequence[Mapping], milp_rows: Sequence[Mapping], budget: int) -> float | None:
    """Standard error of mean(MILP₁ cost) / mean(FI₁ cost) at ``budget``, paired by trial team (delta method:
    the s.d. of m_i - R·f_i over the trials both finished, / sqrt(n) / mean(f)); None under two pairs."""
    fi = {r["trial"]: float(r["total_cost"]) for r in fi_rows
          if r["framework"] == "fi1" and r.get("trial") is not None and _finished(r)}
    ml = {r["trial"]: float(r["total_cost"]) for r in milp_rows
          if r["framework"] == "milp1" and r.get("budget_cells") == budget and r.get("trial") is not None
          and _finished(r)}
    trials = sorted(set(fi) & set(ml))
    if len(trials) < 2:
        return None
    mf = sum(fi[t] for t in trials) / len(trials)
    if mf <= 0:
        return None
    ratio = sum(ml[t] for t in trials) / len(trials) / mf
    _, sd = _mean_sd([ml[t] - ratio * fi[t] for t in trials])
    return sd / math.sqrt(len(trials)) / mf


def goal_reading(pts: Mapping, budget: int, se: float | None) -> str:
    """Why MILP₁ under beyond meets or misses the goal at ``budget``, from its own sweep over B: which budgets
    meet it, whether B still binds (bits at ``budget`` against the largest B's), and whether 50 trials
    resolve the cost side (two paired standard errors)."""
    bb = {q[0]: q for q in pts["beyond"]}
    if budget not in bb:
        return ""
    _, cost, _, bits = bb[budget]
    met = [b for b in sorted(bb) if bb[b][1] <= GOAL_COST and bb[b][3] <= GOAL_BITS]
    parts = ["the goal is met at " + (f"B = {', '.join(map(str, met))}" if met else "no swept budget")]
    top = max(bb)
    if top > budget and bb[top][3] > 0:
        share = bits / bb[top][3]
        if share >= 0.95:
            parts.append(f"B no longer binds at B = {budget}: its bits are {share:.0%} of those at B = {top} "
                         f"({bb[top][3]:.1%}), so the share is set by how many cells are informative "
                         "(D^s: near the reported path, not held by the seeker) times b0, not by B")
        else:
            parts.append(f"B still binds at B = {budget}: its bits are {share:.0%} of those at B = {top}")
    if bits > GOAL_BITS:
        under = [b for b in sorted(bb) if bb[b][3] <= GOAL_BITS]
        if under:
            b = under[-1]
            parts.append(f"the largest budget within 5 % of the bits, B = {b} ({bb[b][3]:.1%}), costs "
                         f"{bb[b][1]:.3f}× FI₁" + (": withholding informative cells raises the cost"
                                                  if bb[b][1] > GOAL_COST else
                                                  ", within the cost goal too: there the budget, not the "
                                                  "informative set, bounds the bits"))
        parts.append(f"reaching 5 % at B = {budget} needs {1 - GOAL_BITS / bits:.0%} fewer bits: fewer bits a cell "
                     "or fewer cells that count as informative")
    if cost > GOAL_COST:
        within = [b for b in sorted(bb) if bb[b][1] <= GOAL_COST]
        if within:
            b = within[0]
            parts.append(f"the smallest budget within 1.02× FI₁'s cost is B = {b} ({bb[b][1]:.3f}×, "
                         f"{bb[b][3]:.1%} of the bits)")
    if se is not None:
        if abs(cost - GOAL_COST) < 2 * se:
            parts.append(f"the cost side is not resolved: {cost:.3f} ± {se:.3f} (paired standard error over the "
                         "trial teams) is within two standard errors of 1.02")
        else:
            parts.append(f"the cost side is resolved: {cost:.3f} ± {se:.3f} (paired standard error) is more than "
                         "two standard errors from 1.02")
    return "; ".join(parts) + "."


def draw_profiles(points: Mapping[str, Mapping], path: str | Path) -> Path:
    """One panel per map (``points``: map name -> :func:`profile_points`): MILP₁'s mean cost / FI₁'s against
    its mean bits / FI₁'s (the paper's count), one star per B, under the paper profile and the beyond
    profile; the issue's goal box dashed."""
    fig, axes = plt.subplots(1, max(1, len(points)), figsize=(5.0 * max(1, len(points)), 4.4), squeeze=False)
    for ax, (name, pts) in zip(axes[0], points.items()):
        for key, colour, label in (("paper", "limegreen", "MILP₁, paper profile"),
                                   ("beyond", "tab:purple", "MILP₁, beyond profile")):
            ps = pts[key]
            if not ps:
                continue
            xs, ys = [p[1] for p in ps], [p[3] for p in ps]
            ax.plot(xs, ys, color=colour, linewidth=0.8, alpha=0.6)
            ax.scatter(xs, ys, marker="*", s=100, color=colour, edgecolor="black", linewidth=0.4, zorder=3,
                       label=label)
            for b, x, _, y in ps:
                if b in (3, 27, 60):
                    ax.annotate(f"B={b}", (x, y), textcoords="offset points", xytext=(4, 3), fontsize=7)
        ax.axvline(GOAL_COST, color="grey", linestyle="--", linewidth=0.8)
        ax.axhline(GOAL_BITS, color="grey", linestyle="--", linewidth=0.8, label="goal: 1.02× cost, 5 % bits")
        ax.scatter([1.0], [1.0], marker="s", s=50, color="tab:blue", zorder=3, label="FI₁")
        ax.set_yscale("log")
        ax.set_xlabel("mean total cost / FI₁'s")
        ax.set_ylabel("mean bits / FI₁'s bits (the paper's count)")
        ax.set_title(name, fontsize=10)
        ax.grid(True, alpha=0.3, which="both")
        ax.legend(fontsize=7, loc="best")
    fig.suptitle("MILP₁ under the paper and beyond profiles, against FI₁", fontsize=11)
    from services.experiments.figures import save_figure

    return save_figure(fig, path)


def profile_section(maps: Sequence[MapResult], beyond: Sequence[MapResult], out_dir: Path) -> list[str]:
    """report.md's "paper profile vs beyond profile" section (and profiles.png beside it)."""
    from services.core.params import PROFILES

    by_name = {mr.name: mr for mr in maps}
    pairs = [(b.name, by_name[b.name].rows, b.rows) for b in beyond if b.name in by_name]
    if not pairs:
        return []
    points = {name: profile_points(prows, brows) for name, prows, brows in pairs}
    png = draw_profiles(points, out_dir / "profiles.png")
    ext = ", ".join(f"`{k}: {v}`" for k, v in PROFILES["beyond"].items())
    lines = ["## Beyond the paper: the paper profile against the beyond profile", "",
             f"`--profile beyond` = {ext} on top of each config's parameters (docs/decisions.md, \"Beyond the "
             "paper\"). Only MILP's choice of cells changes, so UI and FI₁ are the paper profile's runs; MILP₁ ran "
             "under both profiles on the same trial teams and budgets. Bits are cells × b0 under both profiles "
             "(the run encoding of the issue's second waste is not built), so a ratio of cells is a ratio of bits.",
             "", f"![profiles]({png.relative_to(out_dir).as_posix()})", ""]
    head = ["map", "B", "FI₁ cost", "FI₁ bits (as sent / paper's count)", "profile", "MILP₁ cost / FI₁",
            "MILP₁ bits / FI₁ as sent", "MILP₁ bits / FI₁ paper's count", "goal (≤ 1.02×, ≤ 5 %)"]
    body, verdicts = [], []
    for name, prows, brows in pairs:
        pts = points[name]
        fi = pts["fi1"]
        b0 = next((r["bits_sent"] // r["cells_sent"] for r in prows if r.get("cells_sent")), None)
        tb = by_name[name].table_budget
        for key in ("paper", "beyond"):
            p = next((q for q in pts[key] if q[0] == tb), None)
            if fi is None or p is None:
                continue
            ok_cost, ok_bits = p[1] <= GOAL_COST, p[3] <= GOAL_BITS
            se = paired_ratio_se(prows, prows if key == "paper" else brows, tb)
            if key == "beyond":
                verdicts.append((name, ok_cost, ok_bits, p, se, pts))
            fib = (f"{fi.data[0] * b0:,.0f} / {fi.data_paper[0] * b0:,.0f}" if b0 else "–")
            cost_txt = f"{p[1]:.3f}" + (f" ± {se:.3f}" if se is not None else "")
            body.append([name, str(tb), f"{fi.cost[0]:.1f}", fib, key, cost_txt, f"{p[2]:.1%}", f"{p[3]:.1%}",
                         ("met" if ok_cost and ok_bits else
                          "cost " + ("met" if ok_cost else "missed") + ", bits " + ("met" if ok_bits else "missed"))])
    lines += [_md_table(head, body), ""]
    lines += ["The goal (the issue's): MILP₁ under `--profile beyond` within 1.02× FI₁'s mean cost with at most "
              "5 % of the bits the paper's FI₁ sends (the paper's count), at B = 27, on terrain32 and the maze. "
              "Cost ± is the paired standard error of the ratio over the trial teams.", ""]
    for name, ok_cost, ok_bits, p, se, pts in verdicts:
        s = (f"- **{name}**: MILP₁ beyond costs {p[1]:.3f}× FI₁ with {p[3]:.1%} of the paper's FI₁ bits "
             f"({p[2]:.1%} of what our FI₁ really sent).")
        if not (ok_cost and ok_bits):
            missed = [w for w, ok in (("cost", ok_cost), ("bits", ok_bits)) if not ok]
            s += " Short of the goal on " + " and ".join(missed) + "."
        else:
            s += " The goal is met."
        reading = goal_reading(pts, p[0], se)
        if reading:
            s += " Reading: " + reading
        lines.append(s)
    across = []
    for name, pts in points.items():
        pp, bb = {q[0]: q for q in pts["paper"]}, {q[0]: q for q in pts["beyond"]}
        common = sorted(set(pp) & set(bb))
        if common:
            less_bits = sum(bb[b][3] < pp[b][3] for b in common)
            less_cost = sum(bb[b][1] <= pp[b][1] for b in common)
            across.append(f"{name}: fewer bits at {less_bits} of {len(common)} budgets, a cost no higher at "
                          f"{less_cost}")
    lines += ["", "Across budgets (the figure), beyond against paper: " + "; ".join(across) + ". Fewer cells are "
              "informative under beyond (a seeker's own windows and the cells far from its reported path are "
              "not), so the MILP's bound b ≤ |D^s| binds and the budget is no longer spent on cells that change "
              "nothing. What is left: every cell still pays its two coordinates (b0 = 17 "
              "bits on 32×32, 10 of them coordinates); the encoding that would send a run of adjacent cells once "
              "with its origin (the issue's second waste) is not built. Re-encoding the cells beyond's MILP₁ sent "
              "as runs would save only 8–11 % of their bits (docs/decisions.md): VoI picks scattered cells, so an "
              "encoding pays only with a selection that prefers patches, a design of its own.", ""]
    return lines


def report_markdown(maps: Sequence[MapResult], out_dir: str | Path, *, trials: int, budgets: Sequence[int],
                    elapsed_s: float | None = None, code: str = "",
                    beyond: Sequence[MapResult] = (), reused: int = 0, planned: int = 0) -> str:
    out_dir = Path(out_dir)
    paper = paper_ratios()
    cols = []
    for mr in maps:
        cols.append((f"{mr.name} trials (mean, B={mr.table_budget})", ratio_set(group_stats(mr.rows), mr.table_budget)))
        if mr.team_rows:
            cols.append((f"{mr.name} config team (B={mr.table_budget})",
                         ratio_set(group_stats(mr.team_rows), mr.table_budget)))
    head = ["ratio", "paper (Tables 1–2)"] + [c for c, _ in cols]
    body = [[k, _fmt(v, "data" in k)] + [_fmt(r[k], "data" in k) for _, r in cols] for k, v in paper.items()]
    lines = [
        "# flysend: reproduction of Section IV of “Where to Fly, What to Send”", "",
        f"{trials} random trial teams per map, MILP budgets B = {', '.join(map(str, budgets))} cells per period; "
        f"code version {code}." + (f" Total wall time {elapsed_s / 60:.1f} min" + (
            f": {reused} of {planned} runs were reused from the stores (each map's runs/ directory), so that is "
            "the time to write this report, not to run them; their own time is each map's core-minutes below"
            if reused else "") + "."
            if elapsed_s is not None else ""), "",
        "Our maps are stand-ins built for flysend, not the paper's terrain and maze, and our random teams are not its "
        "trials, so absolute costs and cell counts differ from the paper's; compare the ratios. The paper's ratios "
        "come from its Tables 1–2 (one run of the Figure 8 team on its 32×32 terrain, B = 27): UI 6637.6, "
        "FI₁ 1979.0 (9996 cells), MILP₁ 1957.3 (1041 cells), FI₀ 2038.0 (9114 cells), MILP₀ 2155.5 (925 cells). "
        "Our closest counterpart is the terrain32 config team (the same start and goal cells)."
        + (f" With {trials} trials the means are noisy (the paper used 50): read the observations with that in mind."
           if trials < 20 else ""), "",
        "## Ratios against the paper", "", _md_table(head, body), "",
        "Two accountings of FI's data. *Paper's count*: the paper's Tables 1–2 figures for FI are exactly "
        "n_h² · |R| · (steps + 1) (9996 = 49·3·68 and 9114 = 49·3·62): a full n_h × n_h window to every seeker, "
        "arrived ones included, at every step; this is the accounting the paper used, and the one its ratios above "
        "are in. *As sent*: the cells our FI really sent (`cells_sent` in result.json; windows clipped at the map's "
        "edge, nothing to a seeker once it arrived), lower than the paper's count, so MILP's share of it is higher. "
        "MILP's data is the same in both (each cell sent once). result.json carries both (`cells_sent`, "
        "`cells_sent_paper`); the trade-off figures and the tables use cells as sent.", "",
        "## The paper's observations, tested on our data", "",
    ]
    for o in observations({mr.name: mr.rows for mr in maps}):
        lines.append(f"- **{o.name}** — {o.sentence}")
    lines.append("")
    lines += profile_section(maps, beyond, out_dir)
    for mr in maps:
        runs = len(mr.rows) + len(mr.team_rows)
        fails = sum(r["status"] == "failed" for r in mr.rows + mr.team_rows)
        unr = sum(r["status"] == "unreached" for r in mr.rows + mr.team_rows)
        lines += [f"## {mr.name}", "",
                  f"{runs} runs ({unr} unreached, {fails} failed); simulated wall time {mr.wall_s / 60:.1f} "
                  f"core-minutes. Files: "
                  + ", ".join(f"[{k}]({Path(v).relative_to(out_dir).as_posix()})" for k, v in mr.files.items()), ""]
        if "tradeoff.png" in mr.files:
            lines += [f"![{mr.name} trade-off]({mr.files['tradeoff.png'].relative_to(out_dir).as_posix()})", ""]
        table = mr.files.get("table.md")
        if table is not None and Path(table).is_file():
            body_md = Path(table).read_text().split("\n", 2)[-1]  # drop its own title
            lines += [body_md.replace("\n## ", "\n### ").replace("\n### The", "\n#### The"), ""]
    return "\n".join(lines)


def write_text(path: str | Path, text: str) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)
    return path
