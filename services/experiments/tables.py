"""Plain-text tables shaped like the paper's Tables 1-2."""
from __future__ import annotations

from collections.abc import Sequence


def table1(rows: Sequence[tuple[str, object]]) -> str:
    """Framework | Seeker k Cost ... | Total Cost | Supporter Data (cells) — one row per run."""
    n = max(len(r.seekers) for _, r in rows)
    head = ["Framework"] + [f"Seeker {k} Cost" for k in range(1, n + 1)] + ["Total Cost", "Supporter Data"]
    body = []
    for label, r in rows:
        costs = [f"{s.cost:.1f}" + ("" if s.reached else "*") for s in r.seekers]
        costs += [""] * (n - len(costs))
        body.append([label] + costs + [f"{r.total_cost:.1f}", str(r.cells_sent)])
    widths = [max(len(head[i]), *(len(b[i]) for b in body)) for i in range(len(head))]
    line = lambda cells: "| " + " | ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths))) + " |"  # noqa: E731
    sep = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    out = [line(head), sep] + [line(b) for b in body]
    if any(not s.reached for _, r in rows for s in r.seekers):
        out.append("* not reached within the step limit")
    return "\n".join(out)
