"""Targets of a fit: height profiles h(x, t) of each material at chosen times, from the frames of
a ``jaxsand run`` output folder or from a CSV file of measured profiles.

The materials of a profile (``MATERIALS``): ``sand`` and ``water``, the thickness of each
material's deposit, and ``absorbed``, the thickness of the water held in the pores of porous sand
(its absorbed mass over the water's density: the height the held water would stand at if it were
squeezed out onto the floor there). The absorbed profile is how a fit sees the wetting front and
the water drawn in over time, and so the permeability.

CSV format (one row per point of a profile; a header line names the columns, in any order):

    t,material,x,h
    0.1,sand,0.0025,0.0991
    0.1,sand,0.0075,0.0987
    ...

t the time after release [s], material ``sand``, ``water`` or ``absorbed``, x the position along
the floor [m] from the domain's lower end, h the height of the deposit's surface above the floor
there [m] (0 where there is none; for ``absorbed``, the held water's volume per floor length).
The points of one (t, material) may be unevenly spaced; they should reach past the deposit's
toe, so that the profile ends at h = 0. Lines starting with
``#`` are comments (the source of the data belongs there).

A target is compared in the fit's own smoothing (``fitting.profiles.height_profile``, a
Gaussian of width w along the floor): a measured profile is smoothed by the same Gaussian
(``smooth_measured``), a run's frames are measured by the same function as the simulation.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import NamedTuple

import numpy as np
from scipy.integrate import trapezoid

from jaxsand.core.state import SAND, WATER
from jaxsand.io import load_frames

from .profiles import height_profile


class Material(NamedTuple):
    """What a profile of one material weighs: the particles of ``kind``, each with its Frame
    field ``field`` (``mass`` or ``absorbed``) over the rest density of ``density`` (a material
    name of ``densities_of``)."""

    kind: int
    field: str
    density: str


MATERIALS = {
    "water": Material(WATER, "mass", "water"),
    "sand": Material(SAND, "mass", "sand"),
    "absorbed": Material(SAND, "absorbed", "water"),
}


def material_profile(frame, material: str, densities: dict[str, float], bins, width):
    """The height profile [B] of ``material`` (a name of ``MATERIALS``) in ``frame`` (a Frame or
    a mapping with its fields x, kind, mass, absorbed) over ``bins`` smoothed over ``width``."""
    m = MATERIALS[material]
    f = frame if isinstance(frame, dict) else frame._asdict()
    return height_profile(f["x"], f["kind"], f[m.field], m.kind, densities[m.density], bins, width)


def materials_in(kind: np.ndarray, absorbed: np.ndarray) -> tuple[str, ...]:
    """The materials of ``MATERIALS`` present in frames of kinds ``kind`` [..., C] and absorbed
    masses ``absorbed`` [..., C] (``absorbed`` where any sand holds water)."""
    held = bool(np.any(np.where(kind == SAND, absorbed, 0.0) > 0.0))
    return tuple(
        name
        for name, m in MATERIALS.items()
        if np.any(kind == m.kind) and (m.field == "mass" or held)
    )


class Target(NamedTuple):
    """Height profiles to fit: ``profiles`` [M, F, B] of the ``materials`` (names, M) at the
    ``times`` [F] (s) over the floor points ``bins`` [B] (m), all smoothed over ``width`` (m);
    ``source`` says where they came from."""

    materials: tuple[str, ...]
    times: np.ndarray
    bins: np.ndarray
    profiles: np.ndarray
    width: float
    source: str


def floor_bins(lower: float, upper: float, width: float) -> np.ndarray:
    """The floor points of a profile: every half ``width`` from ``lower`` to ``upper`` [m]."""
    n = max(2, int(math.floor((upper - lower) / (0.5 * width))) + 1)
    return np.linspace(lower, upper, n)


def from_run(
    out_dir: str | Path, bins: np.ndarray, width: float, densities: dict[str, float], times=None
) -> Target:
    """The height profiles of every material present in the frames of the run in ``out_dir``
    (``materials_in``: absorbed water too, where the sand holds any) at ``times`` [s] (default
    every frame after the first), over ``bins`` smoothed over ``width``; a particle's volume is
    its mass over the material's density in ``densities``."""
    frames = load_frames(out_dir)
    if not frames:
        raise ValueError(f"{out_dir} holds no frames (frames/*.npz or vtk/*.vtu) of a run")
    t_all = np.array([f["t"] for f in frames])
    if times is None:
        picked = list(range(1, len(frames))) or [0]
    else:
        picked = []
        for t in times:
            k = int(np.argmin(np.abs(t_all - t)))
            if abs(t_all[k] - t) > 1e-6 * max(1.0, t):
                raise ValueError(f"{out_dir} has no frame at t = {t:g} s (frames at {t_all})")
            picked.append(k)
    materials = materials_in(
        np.concatenate([frames[k]["kind"] for k in picked]),
        np.concatenate([frames[k]["absorbed"] for k in picked]),
    )
    profiles = np.stack(
        [
            [np.asarray(material_profile(frames[k], m, densities, bins, width)) for k in picked]
            for m in materials
        ]
    )
    return Target(materials, t_all[picked], np.asarray(bins), profiles, width, str(out_dir))


def smooth_measured(x: np.ndarray, h: np.ndarray, bins: np.ndarray, width: float) -> np.ndarray:
    """A measured profile h(x) [N] at points x [N] smoothed by the Gaussian of standard deviation
    ``width`` at ``bins`` [B]: ∫ h(x') G_w(b − x') dx' by the trapezoid rule, h = 0 outside the
    measured points (as ``height_profile`` spreads particles)."""
    order = np.argsort(x)
    x, h = np.asarray(x, float)[order], np.asarray(h, float)[order]
    z = (bins[:, None] - x[None, :]) / width
    g = np.exp(-0.5 * z * z) / (math.sqrt(2.0 * math.pi) * width)
    return trapezoid(g * h[None, :], x, axis=1)


def read_csv(path: str | Path) -> dict[tuple[float, str], tuple[np.ndarray, np.ndarray]]:
    """The profiles of a CSV file (the format above): {(t, material): (x [N], h [N])}."""
    path = Path(path)
    try:
        lines = [ln for ln in path.read_text().splitlines() if ln.strip() and ln[0] != "#"]
    except OSError as e:
        raise ValueError(f"cannot read target file {str(path)!r}: {e}") from None
    rows = list(csv.DictReader(lines))
    need = {"t", "material", "x", "h"}
    if not rows or not need <= set(rows[0]):
        raise ValueError(f"{path}: a target CSV needs the columns {sorted(need)} in a header line")
    out: dict[tuple[float, str], list] = {}
    for n, row in enumerate(rows, start=2):
        if row["material"] not in MATERIALS:
            raise ValueError(f"{path}, row {n}: material must be one of {list(MATERIALS)}")
        try:
            t, x, h = float(row["t"]), float(row["x"]), float(row["h"])
        except ValueError:
            raise ValueError(f"{path}, row {n}: t, x and h must be numbers") from None
        out.setdefault((t, row["material"]), []).append((x, h))
    return {k: (np.array(v)[:, 0], np.array(v)[:, 1]) for k, v in out.items()}


def from_csv(path: str | Path, bins: np.ndarray, width: float) -> Target:
    """The measured profiles of the CSV file ``path``, smoothed over ``width`` at ``bins`` (the
    floor points of the scene: a measured point beyond them is a ValueError)."""
    data = read_csv(path)
    xs = np.concatenate([x for x, _ in data.values()])
    if xs.min() < bins[0] - 1e-9 or xs.max() > bins[-1] + 1e-9:
        raise ValueError(
            f"{path}: profile points span x in [{xs.min():g}, {xs.max():g}] m, outside the "
            f"scene's domain [{bins[0]:g}, {bins[-1]:g}] m"
        )
    times = np.array(sorted({t for t, _ in data}))
    materials = tuple(m for m in MATERIALS if any(mm == m for _, mm in data))
    missing = [(t, m) for t in times for m in materials if (t, m) not in data]
    if missing:
        raise ValueError(f"{path}: no profile for (t, material) {missing}")
    profiles = np.stack(
        [[smooth_measured(*data[(t, m)], bins, width) for t in times] for m in materials]
    )
    return Target(materials, times, np.asarray(bins), profiles, width, str(path))


def write_csv(path: str | Path, materials, times, x: np.ndarray, heights: np.ndarray, source=""):
    """Write profiles heights [M, F, N] at the points x [N] in the CSV format above, with
    ``source`` as a comment line."""
    with open(path, "w", newline="") as f:
        if source:
            f.write(f"# {source}\n")
        w = csv.writer(f)
        w.writerow(["t", "material", "x", "h"])
        for a, m in enumerate(materials):
            for b, t in enumerate(times):
                for xi, hi in zip(x, heights[a, b], strict=True):
                    w.writerow([f"{t:.6g}", m, f"{xi:.6g}", f"{hi:.6g}"])
