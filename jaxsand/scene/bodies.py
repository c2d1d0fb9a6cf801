"""Bodies of a scene and their sampling on the scene's lattice.

One global lattice of cell centres ``lower + (i + 0.5)·spacing`` covers the domain; each lattice
point goes to the first body that contains it (faces included), so bodies never overlap.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..core.state import SAND, WATER
from ..sph import kernels
from . import mesh as meshes
from .table import AXES, REQUIRED, SceneError, Table, check_box, shaped_tables

SHAPES = {
    "box": ("lower", "upper"),
    "sphere": ("center", "radius"),
    "cylinder": ("center", "radius", "height"),
    "mesh": ("file", "scale", "rotate", "translate"),
}
MATERIALS = {"water": WATER, "sand": SAND}


class Body(NamedTuple):
    """A validated body: which slots of the lattice it may claim and what they become."""

    label: str
    kind: int
    shape: str
    lower: np.ndarray  # bounding box [d]
    upper: np.ndarray
    geometry: dict  # shape parameters
    velocity: np.ndarray  # [d]
    saturation: float = 0.0  # initial pore saturation of a sand body, in [0, 1]


def lattice_density(spacing: float, support: float, dim: int) -> float:
    """Σ_k W(|k|·spacing, h) over the lattice offsets k (origin included) [1/m^d].

    A particle of mass m = ρ0 / Σ_k W in the interior of the initial lattice has summation
    density (eq. 6) ρ0.
    """
    r = math.ceil(support / spacing)
    k = np.arange(-r, r + 1)
    offsets = np.stack(np.meshgrid(*[k] * dim, indexing="ij"), axis=-1).reshape(-1, dim)
    dist = np.linalg.norm(offsets * spacing, axis=-1)
    return float(np.sum(np.asarray(kernels.w(dist, support, dim), dtype=np.float64)))


def parse_bodies(
    raw, dim: int, lower: np.ndarray, upper: np.ndarray, base: Path | None = None
) -> list[Body]:
    """Validate the [[body]] tables (shape, material, extents inside the domain). Relative mesh
    files are resolved against ``base`` (default: the current directory)."""
    if raw is None or raw == []:
        raise SceneError("no bodies: add at least one [[body]] table (material, shape, ...)")
    tol = 1e-9 * float(np.max(upper - lower))
    bodies = []
    common = ("material", "velocity", "saturation")
    for _, shape, table in shaped_tables(raw, "body", SHAPES, common):
        kind = MATERIALS[table.choice("material", tuple(MATERIALS))]
        velocity = table.vector("velocity", dim, [0.0] * dim)
        saturation = table.number("saturation", 0.0)
        if kind != SAND and "saturation" in table.data:
            raise table.fail("saturation", "is a key of sand bodies only (the pores' water)")
        if not 0.0 <= saturation <= 1.0:
            raise table.fail("saturation", f"must be in [0, 1], got {saturation:g}")
        if shape == "mesh":
            if dim != 3:
                raise SceneError(f"{table.label} needs a 3D domain ([domain] dim = 3), got {dim}")
            mesh = place_mesh(table, base)
            geometry = {"mesh": mesh}
            lo, hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
        elif shape == "box":
            lo, hi = table.vector("lower", dim), table.vector("upper", dim)
            check_box(table.label, lo, hi)
            geometry = {"lower": lo, "upper": hi}
        else:
            center = table.vector("center", dim)
            radius = table.number("radius", positive=True)
            geometry = {"center": center, "radius": radius}
            if shape == "sphere":
                lo, hi = center - radius, center + radius
            else:
                height = table.number("height", positive=True)
                geometry["height"] = height
                lo, hi = center - radius, center + radius
                lo[-1], hi[-1] = center[-1], center[-1] + height
        slack = tol if shape != "mesh" else 1e3 * tol  # mesh files often hold float32
        for a in range(dim):
            if lo[a] < lower[a] - slack or hi[a] > upper[a] + slack:
                raise SceneError(
                    f"{table.label} reaches outside the domain on axis {AXES[a]}: it spans "
                    f"[{lo[a]:g}, {hi[a]:g}], the domain [{lower[a]:g}, {upper[a]:g}]"
                )
        bodies.append(Body(table.label, kind, shape, lo, hi, geometry, velocity, saturation))
    return bodies


def place_mesh(table: Table, base: Path | None) -> meshes.Mesh:
    """The placed mesh of a mesh body's or collider's table (file, scale, rotate, translate);
    its label gains the file name."""
    name = table.raw("file", REQUIRED)
    if not isinstance(name, str) or not name:
        raise table.fail("file", f"must be the path of a mesh file, got {name!r}")
    path = Path(name).expanduser()
    if not path.is_absolute():
        path = (base if base is not None else Path.cwd()) / path
    scale = table.raw("scale", 1.0)
    if isinstance(scale, (int, float)) and not isinstance(scale, bool):
        scale = np.full(3, table.number("scale", 1.0, positive=True))
    else:
        scale = table.vector("scale", 3)
        if np.any(scale <= 0):
            raise table.fail("scale", f"must be > 0 on every axis, got {scale.tolist()}")
    rotate = table.vector("rotate", 3, [0.0, 0.0, 0.0])
    translate = table.vector("translate", 3, [0.0, 0.0, 0.0])
    table.label = f"{table.label[:-1]} {name!r})"
    return meshes.load_mesh(path, table.label, scale, rotate, translate)


def mesh_infos(bodies: list[Body]) -> tuple[meshes.MeshInfo, ...]:
    """What loading found for each mesh body, in the order of the bodies."""
    return tuple(b.geometry["mesh"].info for b in bodies if b.shape == "mesh")


def _contains(body: Body, p: np.ndarray, tol: float) -> np.ndarray:
    """[P] bool: which points p [P, d] lie in the body (closed, with tolerance tol; a mesh by its
    winding number)."""
    g = body.geometry
    if body.shape == "mesh":
        return meshes.contains(g["mesh"], p)
    if body.shape == "box":
        return np.all((p >= g["lower"] - tol) & (p <= g["upper"] + tol), axis=-1)
    if body.shape == "sphere":
        return np.linalg.norm(p - g["center"], axis=-1) <= g["radius"] + tol
    # cylinder: axis along gravity (the last axis); in 2D this is a box
    radial = np.linalg.norm(p[:, :-1] - g["center"][:-1], axis=-1)
    z = p[:, -1] - g["center"][-1]
    return (radial <= g["radius"] + tol) & (z >= -tol) & (z <= g["height"] + tol)


def sample(bodies: list[Body], lower: np.ndarray, upper: np.ndarray, spacing: float, clear=None):
    """Particles of the bodies on the global lattice of cell centres; first body wins.

    Returns x [n, d], v [n, d], kind [n], saturation [n]. Only the lattice points inside each
    body's bounding box are visited. ``clear(p [P, d]) -> [P] bool``, if given, keeps only the
    points it passes (those clear of the colliders).
    """
    dim = lower.shape[0]
    n_axis = np.floor((upper - lower) / spacing + 1e-6).astype(np.int64)
    taken = np.zeros(int(np.prod(n_axis)), dtype=bool)
    tol = 1e-6 * spacing
    xs, vs, kinds, sats = [], [], [], []
    for body in bodies:
        i_lo = np.maximum(np.ceil((body.lower - lower) / spacing - 0.5 - 1e-6), 0).astype(np.int64)
        i_hi = np.minimum(np.floor((body.upper - lower) / spacing - 0.5 + 1e-6), n_axis - 1)
        ranges = [np.arange(i_lo[a], i_hi[a] + 1, dtype=np.int64) for a in range(dim)]
        idx = np.stack(np.meshgrid(*ranges, indexing="ij"), axis=-1).reshape(-1, dim)
        p = lower + (idx + 0.5) * spacing
        inside = _contains(body, p, tol)
        if clear is not None:
            inside &= clear(p)
        flat = np.ravel_multi_index(tuple(idx[inside].T), tuple(n_axis))
        fresh = ~taken[flat]
        flat = flat[fresh]
        if flat.size == 0:
            raise SceneError(
                f"{body.label} holds no particles: it is smaller than the spacing ({spacing:g} m), "
                "covered by bodies listed before it, or inside a [[collider]]"
            )
        taken[flat] = True
        xs.append(p[inside][fresh])
        vs.append(np.broadcast_to(body.velocity, (flat.size, dim)))
        kinds.append(np.full(flat.size, body.kind, dtype=np.int32))
        sats.append(np.full(flat.size, body.saturation))
    return tuple(np.concatenate(a) for a in (xs, vs, kinds, sats))
