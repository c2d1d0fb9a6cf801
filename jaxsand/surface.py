"""Surface meshes of the materials of a 3D frame: marching cubes on a smoothed colour field.

The colour field of a material is its particles splatted onto a grid of NODES_PER_SPACING nodes
per particle spacing s: each particle is spread over its 2^3 nearest nodes (cloud in cell), then
smoothed with a Gaussian of σ = 2s/3 cut at 3σ = 2 spacings. It is scaled so that the interior
of the initial lattice (one particle per s³) has the value 1, and a flat face of the material
has 1/2 at the face itself: the surface is the level LEVEL = 1/2. The solid walls of the domain
mirror the field (as the wall images mirror the particles), and a layer of zeros beyond them
closes the surface there, on the wall. Every surface is therefore closed; it encloses about
the volume of the particles (n·s³), a little less where the smoothing rounds edges and corners.
3D only: a 2D frame has no surfaces.
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import numpy as np
from scipy import ndimage
from skimage import measure

from .core.state import SAND, WATER

MATERIALS = {WATER: "water", SAND: "sand"}
NODES_PER_SPACING = 2  # grid nodes per particle spacing along each axis
SIGMA = 2.0 / 3.0  # Gaussian width of the smoothing [spacings]
TRUNCATE = 3.0  # the Gaussian is cut at TRUNCATE·σ = 2 spacings
LEVEL = 0.5  # iso-level of the surface, a share of the interior value


class Surface(NamedTuple):
    """A closed triangle mesh.

    vertices  [V, 3] float32 positions [m]
    faces     [F, 3] int32 vertex indices, counter-clockwise seen from outside
    """

    vertices: np.ndarray
    faces: np.ndarray


class ColourField(NamedTuple):
    """A colour field on the grid nodes of a window of the domain.

    values  [n0, n1, n2] float64, 1 inside the material, 1/2 on its surface, 0 away from it
    origin  [3] position of node (0, 0, 0) [m]
    cell    [3] node spacing along each axis [m]
    """

    values: np.ndarray
    origin: np.ndarray
    cell: np.ndarray


def colour_field(x: np.ndarray, spacing: float, lower, upper) -> ColourField:
    """The colour field of particles x [n, 3] of spacing s in the domain box [lower, upper].

    The nodes are the centres of a grid of cells that tiles the domain (about s/2 wide); the
    field is computed on the window of them within 2 spacings of a particle, plus one node.
    """
    x = np.asarray(x, np.float64)
    lower, upper = np.asarray(lower, np.float64), np.asarray(upper, np.float64)
    nodes = np.ceil((upper - lower) / spacing * NODES_PER_SPACING - 1e-9).astype(int)
    cell = (upper - lower) / nodes
    reach = SIGMA * TRUNCATE * spacing + cell
    first = np.clip(np.floor((x.min(axis=0) - reach - lower) / cell).astype(int), 0, nodes)
    last = np.clip(np.ceil((x.max(axis=0) + reach - lower) / cell).astype(int), 0, nodes)
    shape = tuple(last - first)
    origin = lower + (first + 0.5) * cell

    u = (x - origin) / cell  # node coordinates in the window
    base = np.floor(u).astype(int)
    frac = u - base
    deposit = np.zeros(shape)
    for corner in itertools.product((0, 1), repeat=3):
        c = np.array(corner)
        weight = np.prod(np.where(c == 1, frac, 1.0 - frac), axis=1)
        idx = np.clip(base + c, 0, np.array(shape) - 1)
        np.add.at(deposit, tuple(idx.T), weight)
    deposit *= spacing**3 / np.prod(cell)  # particles per s³
    smooth = ndimage.gaussian_filter(
        deposit, sigma=SIGMA * spacing / cell, truncate=TRUNCATE, mode="reflect"
    )
    return ColourField(smooth, origin, cell)


def surface(x: np.ndarray, spacing: float, lower, upper) -> Surface | None:
    """The closed surface of the particles x [n, 3] of spacing s in the domain [lower, upper],
    or None when there are no particles or too few to reach the level anywhere."""
    if len(x) == 0:
        return None
    field = colour_field(x, spacing, lower, upper)
    if field.values.max() <= LEVEL:
        return None
    padded = np.pad(field.values, 1)  # zeros beyond the window close the surface at the walls
    verts, faces, _, _ = measure.marching_cubes(
        padded, level=LEVEL, spacing=tuple(field.cell), allow_degenerate=False
    )
    verts += field.origin - field.cell
    return Surface(verts.astype(np.float32), faces[:, ::-1].astype(np.int32))


def material_surfaces(frame: dict, spacing: float, lower, upper) -> dict[str, Surface]:
    """{material name: Surface} of the materials of a 3D frame (x [n, 3], kind [n]) that have
    one."""
    x, kind = np.asarray(frame["x"]), np.asarray(frame["kind"])
    out = {}
    for material, name in MATERIALS.items():
        mesh = surface(x[kind == material], spacing, lower, upper)
        if mesh is not None:
            out[name] = mesh
    return out
