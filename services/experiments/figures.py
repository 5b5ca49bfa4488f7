"""Figures: simulation frames in the style of the paper's Figures 8-9.

Each panel is one image (``imshow``) plus one collection for the transmitted
cells' red edges, not one patch per cell: drawing cost no longer grows with the
number of cells sent. matplotlib is imported on first use (``flysend`` commands
that draw nothing never load it).
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

SEEKER_COLOURS = ["blue", "lightseagreen", "darkviolet", "darkorange", "crimson", "olive",
                  "teal", "goldenrod", "slateblue", "deeppink"]
UNKNOWN = (0.4392156862745098, 0.5019607843137255, 0.5647058823529412)  # matplotlib's "slategray"
OBSTACLE = (0.9568627450980393, 0.6431372549019608, 0.3764705882352941)  # "sandybrown"


def _figure(**kw):
    """A bare matplotlib Figure (no pyplot, no GUI backend): PNG output goes through Agg."""
    from matplotlib.figure import Figure

    return Figure(**kw)


def _cell_squares(mask: np.ndarray) -> np.ndarray:
    """The unit squares (corners, shape (n, 4, 2)) of the cells set in ``mask``, centred on (x, y)."""
    ys, xs = np.nonzero(mask)
    corners = np.array([(-0.5, -0.5), (0.5, -0.5), (0.5, 0.5), (-0.5, 0.5)])
    return np.stack([xs, ys], axis=1)[:, None, :].astype(float) + corners[None, :, :]


def _map_rgb(belief: np.ndarray, known: np.ndarray, phi_obs: int, phi_max: int) -> np.ndarray:
    grey = 1.0 - np.clip(belief.astype(float) / max(phi_max, 1), 0, 1) * 0.85
    rgb = np.repeat(grey[..., None], 3, axis=2)
    rgb[known & (belief > phi_obs)] = OBSTACLE
    rgb[~known] = UNKNOWN
    return rgb


def draw_frames(rows: Sequence[tuple[str, object]], out_path: str | Path, *, phi_obs: int = 50,
                phi_max: int = 100, title: str | None = None) -> Path:
    """One row per run, one column per seeker: the seeker's final map.

    Each panel shows the seeker's belief (unknown slate-grey, obstacles
    sandy-brown), the cells it sensed itself shaded in its colour, the cells
    the supporter transmitted edged in red, its start in magenta, its goal as a
    star and its path as a line. ``rows`` pairs a label with a RunResult.
    """
    from matplotlib.collections import PolyCollection
    from matplotlib.colors import to_rgb
    from matplotlib.patches import Rectangle

    n_rows = len(rows)
    n_cols = max(len(r.seekers) for _, r in rows)
    fig = _figure(figsize=(3.2 * n_cols, 3.2 * n_rows))
    axes = fig.subplots(n_rows, n_cols, squeeze=False)
    for i, (label, res) in enumerate(rows):
        for j in range(n_cols):
            ax = axes[i][j]
            ax.set_xticks([])
            ax.set_yticks([])
            if j >= len(res.seekers):
                ax.axis("off")
                continue
            s = res.seekers[j]
            colour = to_rgb(SEEKER_COLOURS[j % len(SEEKER_COLOURS)])
            rgb = _map_rgb(s.belief, s.known, phi_obs, phi_max)
            shade = s.sensed
            rgb[shade] = 0.65 * rgb[shade] + 0.35 * np.array(colour)
            h, w = s.belief.shape
            ax.imshow(rgb, origin="lower", extent=(-0.5, w - 0.5, -0.5, h - 0.5), interpolation="nearest")
            if s.received.any():
                ax.add_collection(PolyCollection(_cell_squares(s.received), facecolors="none", edgecolors="red",
                                                 linewidths=0.6), autolim=False)
            ax.add_patch(Rectangle((s.start[0] - 0.5, s.start[1] - 0.5), 1, 1, color="magenta"))
            tx = [c[0] for c in s.trajectory]
            ty = [c[1] for c in s.trajectory]
            ax.plot(tx, ty, color=colour, linewidth=1.6)
            ax.plot([s.goal[0]], [s.goal[1]], marker="*", color="gold", markeredgecolor="black", markersize=11)
            status = "" if s.reached else " (not reached)"
            ax.set_title(f"Seeker {s.id}: cost {s.cost:.1f}{status}", fontsize=8)
            if j == 0:
                ax.set_ylabel(f"{label}\n{res.cells_sent} cells sent", fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    return save_figure(fig, out_path)


def save_figure(fig, path: str | Path) -> Path:
    """Lay out, write as PNG (creating the directory) and close a figure; returns its path."""
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    if getattr(fig.canvas, "manager", None) is not None:  # made by pyplot: let pyplot forget it
        import matplotlib.pyplot as plt

        plt.close(fig)
    return path
