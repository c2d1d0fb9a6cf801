"""Previews of a run: its frames drawn with matplotlib's Agg canvas (no pyplot, no display).

    preview    a PNG of up to four frames spread over the run
    animation  a GIF of the frames in order
2D frames are drawn in the x–y plane; 3D frames as a side projection onto x–z and in a
perspective view. Static colliders are grey on the plane panels (a 2D collider's section, a 3D
one's side projection). Water is blue; sand is tan when dry and darkens with its saturation, and a
colour bar of the saturation is added when some sand is wet.
"""

from __future__ import annotations

import io
import math
import os
from pathlib import Path
from typing import NamedTuple

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.colors import LinearSegmentedColormap, Normalize, to_rgba
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator
from PIL import Image

from .core.state import SAND, WATER

COLORS = {WATER: "#1f6fd1", SAND: "#d2b48c"}
LABELS = {WATER: "water", SAND: "sand"}
WET_SAND = "#5c4025"  # sand of saturation 1
SOLID = "#9a9a9a"  # the colliders
SATURATION = LinearSegmentedColormap.from_list("saturation", [COLORS[SAND], WET_SAND])
PANELS = 4  # frames in a preview
PANEL_W = 4.0  # width of one panel [in]
MAX_ANIMATION_FRAMES = 200  # a longer run is animated with frames spread evenly over it
FPS = 20  # frames per second of the animation
ANIMATION_DPI = 80
MAX_3D_POINTS = 20_000  # the perspective view draws every k-th particle beyond this many


class Solid(NamedTuple):
    """The static colliders as the plane panels draw them (grey): inside [n0, n1] bool on a grid
    of nodes origin [2] + cell · (i, j) in the x–y plane (2D) or the x–z side projection (3D)."""

    origin: np.ndarray
    cell: float
    inside: np.ndarray


def collider_solid(field) -> Solid:
    """The Solid of a ``core.params.ColliderField``: its section (2D), or where any node along
    y is inside a collider (3D)."""
    inside = np.asarray(field.phi) < 0.0
    origin = np.asarray(field.origin, dtype=np.float64)
    if inside.ndim == 3:
        inside, origin = np.any(inside, axis=1), origin[[0, 2]]
    return Solid(origin, float(field.cell), inside)


class View(NamedTuple):
    """Where frames are drawn.

    lower, upper  [d] the domain box [m]
    spacing       the initial particle spacing [m] (sets the marker size)
    solid         the colliders to draw on the plane panels (``collider_solid``), or None
    """

    lower: tuple[float, ...]
    upper: tuple[float, ...]
    spacing: float
    solid: Solid | None = None

    @property
    def dim(self) -> int:
        return len(self.lower)


def pick_frames(n: int, panels: int = PANELS) -> list[int]:
    """Indices of up to ``panels`` frames spread evenly over n frames, first and last included."""
    m = min(panels, n)
    return sorted({round(i * (n - 1) / max(m - 1, 1)) for i in range(m)})


def particle_colours(kind: np.ndarray, saturation: np.ndarray) -> np.ndarray:
    """[n, 4] RGBA of particles of ``kind`` [n]: water blue, sand by its ``saturation`` [n]
    from tan (dry) to dark brown (saturated)."""
    rgba = np.tile(to_rgba(COLORS[WATER]), (len(kind), 1))
    sand = kind == SAND
    rgba[sand] = SATURATION(np.clip(saturation[sand], 0.0, 1.0))
    return rgba


def _wet(frames: list[dict]) -> bool:
    return any(np.any(f["saturation"][f["kind"] == SAND] > 0) for f in frames)


def _marker_area(view: View, axis_w: float, panel_w: float) -> float:
    """Marker area [pt²] of one particle spacing on a panel ``panel_w`` inches wide that shows
    ``axis_w`` metres."""
    return max((view.spacing * panel_w * 72.0 / axis_w) ** 2, 0.5)


def _plane_axes(ax, view: View) -> None:
    """Set up ``ax`` for the x–y plane (2D) or the x–z side projection (3D) of the domain."""
    lo, hi, vert = view.lower, view.upper, view.dim - 1
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[vert], hi[vert])
    ax.set_aspect("equal")
    ax.tick_params(labelsize=7)
    ax.set_xlabel("x [m]", fontsize=8)
    ax.set_ylabel(("y" if view.dim == 2 else "z") + " [m]", fontsize=8)
    if view.solid is not None:
        o, c, inside = view.solid
        n0, n1 = inside.shape
        rgba = np.zeros((n1, n0, 4))
        rgba[inside.T] = to_rgba(SOLID)
        extent = (o[0] - c / 2, o[0] + c * (n0 - 0.5), o[1] - c / 2, o[1] + c * (n1 - 0.5))
        ax.imshow(rgba, origin="lower", extent=extent, interpolation="nearest", zorder=0)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[vert], hi[vert])


def _plane_scatter(ax, frame: dict, view: View) -> list:
    """Draw the particles of ``frame`` on a plane panel, one scatter per material (labelled
    for a legend); returns them."""
    lo, hi, vert = view.lower, view.upper, view.dim - 1
    size = _marker_area(view, hi[0] - lo[0], PANEL_W)
    x, kind = np.asarray(frame["x"]), np.asarray(frame["kind"])
    rgba = particle_colours(kind, np.asarray(frame["saturation"]))
    drawn = []
    for material, label in LABELS.items():
        sel = kind == material
        if np.any(sel):
            drawn.append(
                ax.scatter(x[sel, 0], x[sel, vert], s=size, c=rgba[sel], linewidths=0, label=label)
            )
    ax.set_title(f"t = {float(frame['t']):.3f} s", fontsize=9)
    return drawn


def _legend(ax) -> None:
    if ax.collections:
        for handle in ax.legend(fontsize=7, loc="upper right").legend_handles:
            handle.set_sizes([20.0])


def _perspective_axes(ax, view: View) -> None:
    """Set up the 3D axes ``ax`` for a perspective view of the domain box."""
    lo, hi = np.asarray(view.lower), np.asarray(view.upper)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(hi - lo)
    ax.set_proj_type("persp")
    ax.view_init(elev=25.0, azim=-60.0)
    ax.tick_params(labelsize=6)
    for axis, name in zip((ax.xaxis, ax.yaxis, ax.zaxis), "xyz", strict=True):
        axis.set_label_text(f"{name} [m]", fontsize=7)
        axis.set_major_locator(MaxNLocator(4))


def _perspective_scatter(ax, frame: dict, view: View) -> list:
    """Draw the particles of a 3D ``frame`` (every k-th beyond MAX_3D_POINTS) on a perspective
    panel; returns the scatter."""
    lo, hi = np.asarray(view.lower), np.asarray(view.upper)
    x, kind = np.asarray(frame["x"]), np.asarray(frame["kind"])
    rgba = particle_colours(kind, np.asarray(frame["saturation"]))
    every = max(1, math.ceil(len(x) / MAX_3D_POINTS))
    size = _marker_area(view, float(np.max(hi - lo)), 0.7 * PANEL_W)
    x, rgba = x[::every], rgba[::every]
    ax.set_title(f"t = {float(frame['t']):.3f} s", fontsize=9)
    return [ax.scatter(x[:, 0], x[:, 1], x[:, 2], s=size, c=rgba, linewidths=0)]


def _saturation_bar(fig: Figure, axes) -> None:
    mappable = ScalarMappable(Normalize(0.0, 1.0), SATURATION)
    fig.colorbar(mappable, ax=axes, label="sand saturation", shrink=0.8)


def _panel_h(view: View) -> float:
    lo, hi = np.asarray(view.lower), np.asarray(view.upper)
    return PANEL_W * (hi[-1] - lo[-1]) / (hi[0] - lo[0])


def preview_figure(frames: list[dict], view: View) -> Figure:
    """A figure of up to four frames spread over the run: one row of x–y panels (2D), or a row
    of x–z side projections above a row of perspective views (3D)."""
    picks = pick_frames(len(frames))
    rows = 1 if view.dim == 2 else 2
    fig = Figure(
        figsize=(PANEL_W * len(picks), rows * (_panel_h(view) + 0.8)), dpi=100, layout="constrained"
    )
    FigureCanvasAgg(fig)
    axes = []
    for col, k in enumerate(picks):
        ax = fig.add_subplot(rows, len(picks), col + 1)
        _plane_axes(ax, view)
        _plane_scatter(ax, frames[k], view)
        axes.append(ax)
        if view.dim == 3:
            ax3 = fig.add_subplot(rows, len(picks), len(picks) + col + 1, projection="3d")
            _perspective_axes(ax3, view)
            _perspective_scatter(ax3, frames[k], view)
            axes.append(ax3)
    _legend(axes[0])
    if _wet([frames[k] for k in picks]):
        _saturation_bar(fig, axes)
    return fig


def _write_replacing(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def preview(frames: list[dict], path: str | Path, view: View) -> None:
    """Write the PNG of ``preview_figure`` to ``path``."""
    buf = io.BytesIO()
    preview_figure(frames, view).savefig(buf, format="png")
    _write_replacing(Path(path), buf.getvalue())


def animation(frames: list[dict], path: str | Path, view: View) -> None:
    """Write a GIF of the frames in order (at most MAX_ANIMATION_FRAMES, spread evenly over the
    run; FPS a second) to ``path``: one x–y panel (2D), or the x–z side projection beside the
    perspective view (3D)."""
    picks = pick_frames(len(frames), MAX_ANIMATION_FRAMES)
    cols = 1 if view.dim == 2 else 2
    fig = Figure(figsize=(cols * PANEL_W + 1.0, _panel_h(view) + 0.9), dpi=ANIMATION_DPI)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, cols, 1)
    _plane_axes(ax, view)
    ax3 = fig.add_subplot(1, cols, 2, projection="3d") if view.dim == 3 else None
    if ax3 is not None:
        _perspective_axes(ax3, view)
    if _wet(frames):
        _saturation_bar(fig, [a for a in (ax, ax3) if a is not None])
    images, drawn = [], []
    for i, k in enumerate(picks):
        for artist in drawn:
            artist.remove()
        drawn = _plane_scatter(ax, frames[k], view)
        if i == 0:
            _legend(ax)
        if ax3 is not None:
            drawn += _perspective_scatter(ax3, frames[k], view)
        canvas.draw()
        images.append(Image.fromarray(np.asarray(canvas.buffer_rgba())).convert("RGB"))
    buf = io.BytesIO()
    images[0].save(
        buf, format="GIF", save_all=True, append_images=images[1:], duration=1000 // FPS, loop=0
    )
    _write_replacing(Path(path), buf.getvalue())
