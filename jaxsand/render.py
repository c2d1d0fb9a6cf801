"""Preview images: a few frames of a run side by side, particles coloured by material.

Uses matplotlib's Agg canvas directly (no pyplot, no display needed).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from .core.params import Config
from .core.state import SAND, WATER

COLORS = {WATER: "#1f6fd1", SAND: "#d2b48c"}
LABELS = {WATER: "water", SAND: "sand"}
PANELS = 4


def pick_frames(n: int, panels: int = PANELS) -> list[int]:
    """Indices of up to ``panels`` frames spread evenly over n frames, first and last included."""
    return sorted({round(i * (n - 1) / max(panels - 1, 1)) for i in range(min(panels, n))})


def preview(frames: list[dict], path: str | Path, cfg: Config) -> None:
    """Write a PNG of up to four frames spread over the run.

    frames: frame dicts (x [n, d], kind [n], t); 2D frames are drawn in the x–y plane, 3D frames
    as a side projection onto x–z. Water is blue, sand tan.
    """
    picks = pick_frames(len(frames))
    lo, hi = np.asarray(cfg.lower), np.asarray(cfg.upper)
    vert = cfg.dim - 1
    width, height = hi[0] - lo[0], hi[vert] - lo[vert]
    panel_w = 4.0
    panel_h = panel_w * height / width
    fig = Figure(figsize=(panel_w * len(picks), panel_h + 0.8), dpi=100)
    FigureCanvasAgg(fig)
    # marker area [pt²] of one particle spacing on the panel
    points_per_m = panel_w * 72.0 / width
    size = max((cfg.spacing * points_per_m) ** 2, 0.5)
    for col, k in enumerate(picks):
        ax = fig.add_subplot(1, len(picks), col + 1)
        frame = frames[k]
        x, kind = np.asarray(frame["x"]), np.asarray(frame["kind"])
        for material, color in COLORS.items():
            sel = kind == material
            if np.any(sel):
                ax.scatter(
                    x[sel, 0], x[sel, vert], s=size, c=color, linewidths=0, label=LABELS[material]
                )
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[vert], hi[vert])
        ax.set_aspect("equal")
        ax.set_title(f"t = {float(frame['t']):.3f} s", fontsize=9)
        ax.tick_params(labelsize=7)
        ax.set_xlabel("x [m]", fontsize=8)
        if col == 0:
            ax.set_ylabel(("y" if cfg.dim == 2 else "z") + " [m]", fontsize=8)
            ax.legend(fontsize=7, loc="upper right", markerscale=max(1.0, 5.0 / np.sqrt(size)))
    fig.tight_layout()
    fig.savefig(path)
