"""[[collider]] tables -> the signed distance field of the static colliders (``ColliderField``).

A collider is a "mesh" (file, scale, rotate, translate, placed as a mesh body is) or a "box"
(lower, upper). The step reads their union, φ = min over the colliders, from one grid
(``jaxsand.boundary.colliders``), built here once:

- nodes every CELL spacings over the colliders' bounding box grown by PAD spacings (and cut to the
  domain grown by as much): beyond the grid a particle is farther than the contact distance from
  every collider;
- the distance is exact, as below, within PAD spacings of a surface and clamped to ±PAD beyond
  (a narrow band: only the contact needs it, and a nearest-sample search farther out is slow);
- a box's signed distance is exact (the distance to the box outside, minus the distance to its
  nearest face inside);
- a mesh's distance is that to the nearest of dense samples of its surface: the vertices of the
  mesh subdivided until no edge is longer than SAMPLE cells (trimesh.remesh.subdivide_to_size)
  looked up with scipy's cKDTree. At the contact distance (one cell) and beyond this overestimates
  the distance by at most 4 % of a cell (2 % of a spacing; nearer the surface by up to 0.15
  cell); it is much faster than exact
  point-triangle distances (trimesh.proximity) and, unlike a distance transform of a
  voxelisation, not off by up to half a voxel;
- the sign, inside where the generalised winding number exceeds 1/2 (``mesh.winding_number``, the
  test mesh bodies use, so open meshes such as the bunny work), is computed at the nodes within
  BAND cells of the surface and on a grid COARSE times coarser; another node takes the value of
  its coarse block where the block's corners agree, and gets its own where they do not (a
  surface or a hole between them). Regions of the grid cut off by the surface cannot be used
  instead: through the holes of an open mesh the inside and the outside are one region.

2D scenes: a mesh collider is the cross-section of the placed mesh by the plane z = 0, so a 2D
obstacle is modelled as a prism along z (or any solid whose section is the outline wanted): the
distance is the in-plane distance to the section's segments, the sign the winding number of the
3D mesh at z = 0.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..core.params import ColliderField
from . import mesh as meshes
from .bodies import place_mesh
from .table import SceneError, check_box, shaped_tables

SHAPES = {"mesh": ("file", "scale", "rotate", "translate"), "box": ("lower", "upper")}
CELL = 0.5  # grid node spacing [spacings]
CONTACT = 0.5  # δ [spacings]: particles keep this distance from a collider, as from a wall
PAD = 3.0  # grid margin beyond the colliders [spacings], > CONTACT + a cell
SAMPLE = 0.5  # longest edge of the subdivided mesh whose vertices sample its surface [cells]
BAND = 1.5  # nodes nearer than this to a surface [cells] get their own winding number
COARSE = 4  # the other nodes take it from a grid this many times coarser where that agrees
MAX_NODES = 1 << 23  # grid nodes (8.4 M: 34 MB of distance, 100 MB of normals in 3D)


class ColliderInfo(NamedTuple):
    """A collider as loaded: label (naming its table and file), shape, and for a mesh its
    MeshInfo (faces, watertight, holes, hole-filled volume), else None."""

    label: str
    shape: str
    mesh: meshes.MeshInfo | None


def parse_colliders(
    raw, dim: int, lower: np.ndarray, upper: np.ndarray, spacing: float, base: Path | None
) -> tuple[ColliderField | None, tuple[ColliderInfo, ...]]:
    """Validate the [[collider]] tables and sample their signed distance (module docstring).
    Relative mesh files are resolved against ``base`` (default: the current directory).
    Returns (None, ()) without colliders."""
    if raw is None or raw == []:
        return None, ()
    cell, pad = CELL * spacing, PAD * spacing
    shapes, infos = [], []
    for _, shape, table in shaped_tables(raw, "collider", SHAPES):
        if shape == "box":
            lo, hi = table.vector("lower", dim), table.vector("upper", dim)
            check_box(table.label, lo, hi)
            geometry = ("box", (lo, hi))
            infos.append(ColliderInfo(table.label, shape, None))
        else:
            mesh = place_mesh(table, base)
            if dim == 2:
                segments = section(mesh)
                if segments.shape[0] == 0:
                    raise SceneError(
                        f"{table.label} does not cross the plane z = 0 that a 2D scene "
                        "simulates (a 2D collider is the mesh's section by it): translate it "
                        f"so that it spans z = 0 (it spans z in [{mesh.vertices[:, 2].min():g}, "
                        f"{mesh.vertices[:, 2].max():g}])"
                    )
                lo, hi = segments.min(axis=(0, 1)), segments.max(axis=(0, 1))
                geometry = ("section", (mesh, segments))
            else:
                lo, hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
                geometry = ("mesh", (mesh,))
            infos.append(ColliderInfo(table.label, shape, mesh.info))
        if np.any(hi < lower) or np.any(lo > upper):
            raise SceneError(
                f"{table.label} lies outside the domain: it spans "
                f"{_span(lo, hi)}, the domain {_span(lower, upper)}"
            )
        shapes.append((*geometry, lo, hi))
    g_lo = np.maximum(np.min([s[2] for s in shapes], axis=0) - pad, lower - pad)
    g_hi = np.minimum(np.max([s[3] for s in shapes], axis=0) + pad, upper + pad)
    counts = np.ceil((g_hi - g_lo) / cell).astype(np.int64) + 1
    if int(np.prod(counts)) > MAX_NODES:
        raise SceneError(
            f"the colliders need a distance grid of {' x '.join(map(str, counts))} nodes (one "
            f"every {cell:g} m, half the spacing), more than {MAX_NODES}: make them smaller or "
            "raise [domain] spacing"
        )
    axes = [g_lo[a] + cell * np.arange(counts[a]) for a in range(dim)]
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, dim)
    phi = np.full(nodes.shape[0], np.inf)
    for kind, geometry, _, _ in shapes:
        phi = np.minimum(phi, _distance(kind, geometry, nodes, tuple(counts), cell, pad))
    phi = phi.reshape(tuple(counts))
    grad = np.stack(np.gradient(phi, cell), axis=-1)
    grad /= np.maximum(np.linalg.norm(grad, axis=-1, keepdims=True), 1e-12)
    field = ColliderField(
        origin=tuple(float(a) for a in g_lo),
        cell=float(cell),
        phi=phi.astype(np.float32),
        normal=grad.astype(np.float32),
        contact=float(CONTACT * spacing),
    )
    return field, tuple(infos)


def _span(lo, hi) -> str:
    return " x ".join(f"[{a:g}, {b:g}]" for a, b in zip(lo, hi, strict=True))


def section(mesh: meshes.Mesh) -> np.ndarray:
    """[S, 2, 2] the segments of the placed mesh's cross-section by the plane z = 0."""
    import trimesh

    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    lines = trimesh.intersections.mesh_plane(tm, plane_normal=[0, 0, 1], plane_origin=[0, 0, 0])
    return np.asarray(lines, dtype=np.float64).reshape(-1, 2, 3)[:, :, :2]


def box_distance(lo: np.ndarray, hi: np.ndarray, p: np.ndarray) -> np.ndarray:
    """[P] the exact signed distance of points p [P, d] to the box [lo, hi]: with
    q = |p − c| − half (c its centre), |max(q, 0)| + min(max_a q_a, 0) (Quilez's box SDF)."""
    q = np.abs(p - 0.5 * (lo + hi)) - 0.5 * (hi - lo)
    return np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(np.max(q, axis=-1), 0.0)


def surface_samples(mesh: meshes.Mesh, edge: float) -> np.ndarray:
    """[S, 3] points on the mesh's surface no farther than edge/√3 from any point of it: the
    vertices of the mesh subdivided until no edge is longer than ``edge``."""
    import trimesh

    longest = float(np.max(np.linalg.norm(np.diff(mesh.vertices[mesh.faces], axis=1), axis=-1)))
    rounds = max(1, math.ceil(math.log2(max(longest / edge, 1.0))) + 1)
    vertices, _ = trimesh.remesh.subdivide_to_size(
        mesh.vertices, mesh.faces, max_edge=edge, max_iter=rounds
    )
    return vertices


def segment_samples(segments: np.ndarray, step: float) -> np.ndarray:
    """[S', 2] points along the segments [S, 2, 2], no farther apart than ``step``."""
    length = np.linalg.norm(segments[:, 1] - segments[:, 0], axis=-1)
    count = np.maximum(np.ceil(length / step).astype(np.int64), 1) + 1
    which = np.repeat(np.arange(segments.shape[0]), count)
    t = np.concatenate([np.linspace(0.0, 1.0, c) for c in count])[:, None]
    return segments[which, 0] + t * (segments[which, 1] - segments[which, 0])


def _distance(kind, geometry, nodes: np.ndarray, counts: tuple, cell: float, reach: float):
    """[N] signed distance of one collider at the grid nodes [N, d] (grid order, counts),
    clamped to ±reach."""
    from scipy.spatial import cKDTree

    if kind == "box":
        return np.clip(box_distance(*geometry, nodes), -reach, reach)
    mesh = geometry[0]
    if kind == "section":
        samples = segment_samples(geometry[1], SAMPLE * cell)
        points = np.concatenate([nodes, np.zeros((nodes.shape[0], 1))], axis=-1)
    else:
        samples, points = surface_samples(mesh, SAMPLE * cell), nodes
    tree = cKDTree(samples, balanced_tree=False, compact_nodes=False)  # fast on flat sets
    unsigned, _ = tree.query(nodes, distance_upper_bound=reach)
    unsigned = np.minimum(unsigned, reach)
    return np.where(_inside(mesh, points, unsigned, counts, cell), -unsigned, unsigned)


def _inside(mesh, points: np.ndarray, unsigned: np.ndarray, counts: tuple, cell: float):
    """[N] bool: which grid nodes lie inside the mesh (winding number > 1/2): computed at the
    nodes near its surface, on a grid COARSE times coarser, and at the other nodes whose block
    of that grid has corners on both sides (module docstring)."""
    band = unsigned < BAND * cell
    inside = np.zeros(points.shape[0], dtype=bool)
    inside[band] = meshes.contains(mesh, points[band])
    axes = [np.unique(np.r_[np.arange(0, c, COARSE), c - 1]) for c in counts]
    nodes = np.arange(points.shape[0]).reshape(counts)
    coarse = meshes.contains(mesh, points[nodes[np.ix_(*axes)].ravel()])
    coarse = coarse.reshape(tuple(len(a) for a in axes))
    block = [
        np.clip(np.searchsorted(a, np.arange(c), "right") - 1, 0, max(len(a) - 2, 0))
        for a, c in zip(axes, counts, strict=True)
    ]
    every, some = np.ones(counts, bool), np.zeros(counts, bool)
    for corner in itertools.product((0, 1), repeat=len(counts)):
        index = [np.minimum(b + k, len(a) - 1) for b, k, a in zip(block, corner, axes, strict=True)]
        value = coarse[np.ix_(*index)]
        every &= value
        some |= value
    every, some = every.ravel(), some.ravel()
    far = ~band
    inside[far & every] = True
    mixed = far & some & ~every
    inside[mixed] = meshes.contains(mesh, points[mixed])
    return inside
