"""Pictures of a fit and a sweep: the loss over the steps, fitted against target profiles, and a
heatmap (or curve) of a sweep's measure over its grid (matplotlib figures written as PNG, without
pyplot, so that importing this module leaves a notebook's backend alone)."""

from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.figure import Figure


def plot_loss(result, path: str | Path) -> None:
    """The loss at each step of a Calibration (log scale), and each parameter's path."""
    names = list(result.values)
    fig = Figure(figsize=(4 * (1 + len(names)), 3.2))
    axes = fig.subplots(1, 1 + len(names))
    axes[0].semilogy(np.arange(len(result.loss)), result.loss, "o-", ms=3)
    axes[0].set(xlabel="step", ylabel="loss", title="loss")
    for ax, n in zip(axes[1:], names, strict=True):
        ax.plot([p[n] for p in result.path], "o-", ms=3)
        ax.axhline(result.values[n], color="k", lw=0.8, ls="--")
        ax.set(xlabel="step", title=f"{n} = {result.values[n]:.4g} ± {result.std[n]:.2g}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def plot_profiles(target, fitted: np.ndarray, path: str | Path, values: dict | None = None):
    """Target (dashed) and fitted (solid) height profiles [M, F, B] at every target time."""
    m_count = len(target.materials)
    fig = Figure(figsize=(7, 3 * m_count))
    axes = fig.subplots(m_count, 1, squeeze=False)
    colors = matplotlib.colormaps["viridis"](np.linspace(0.0, 0.9, len(target.times)))
    for a, material in enumerate(target.materials):
        ax = axes[a, 0]
        for f, t in enumerate(target.times):
            ax.plot(target.bins, target.profiles[a, f], "--", color=colors[f], lw=1)
            ax.plot(target.bins, fitted[a, f], "-", color=colors[f], lw=1.2, label=f"{t:.3g} s")
        title = f"{material}: target (dashed) and fit (solid)"
        if values:
            title += " — " + ", ".join(f"{k} {v:.4g}" for k, v in values.items())
        ax.set(xlabel="x [m]", ylabel="h [m]", title=title)
        ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def plot_sweep(axes: dict, measure: np.ndarray, path: str | Path, label: str) -> None:
    """A sweep's ``measure`` [B] over its grid ``axes`` {name: values} (the last axis fastest):
    a heatmap over two parameters, a curve over one."""
    names = list(axes)
    fig = Figure(figsize=(5.5, 4.2))
    ax = fig.subplots()
    if len(names) == 1:
        ax.plot(axes[names[0]], measure, "o-")
        ax.set(xlabel=names[0], ylabel=label)
    else:
        a, b = (np.asarray(axes[n]) for n in names[:2])
        grid = np.asarray(measure).reshape(len(a), len(b), -1)[..., 0]
        mesh = ax.pcolormesh(b, a, grid, shading="nearest", cmap="viridis")
        fig.colorbar(mesh, ax=ax, label=label)
        for i in range(len(a)):
            for j in range(len(b)):
                ax.text(b[j], a[i], f"{grid[i, j]:.3g}", ha="center", va="center", fontsize=7,
                        color="w")  # fmt: skip
        ax.set(xlabel=names[1], ylabel=names[0])
    ax.set_title(label)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
