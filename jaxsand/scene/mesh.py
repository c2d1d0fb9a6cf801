"""Triangle-mesh bodies: load a mesh file, place it, and decide which points lie inside.

Inside/outside uses the generalised winding number (Jacobson, Kavan & Sorkine-Hornung 2013,
"Robust inside-outside segmentation using generalized winding numbers"): the sum over the
triangles of the solid angle they subtend at the point, divided by 4π. It is 1 inside and 0
outside a closed, consistently oriented surface and degrades gracefully on open ones (holes,
seams): a point counts as inside where |w| > 0.5. The solid angle of a triangle (a, b, c seen from
the point) is the formula of Van Oosterom & Strackee (1983):
tan(Ω/2) = a·(b×c) / (|a||b||c| + (a·b)|c| + (b·c)|a| + (c·a)|b|).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .table import SceneError

FORMATS = (".obj", ".stl", ".ply", ".glb", ".gltf", ".off")
CHUNK = 1 << 18  # point-triangle pairs per vectorised block of the winding number (1 MB arrays)
NO_VOLUME = 1e-6  # a hole-filled volume below this share of the bounding box counts as none


class MeshInfo(NamedTuple):
    """What loading a mesh body found (after placement).

    file        the mesh file as resolved
    faces       number of triangles
    watertight  every edge shared by exactly two triangles (trimesh's is_watertight)
    holes       boundary loops closed to compute ``volume`` (0 for a watertight mesh)
    volume      enclosed volume [m³] with each hole closed by a fan from its centroid
    """

    file: str
    faces: int
    watertight: bool
    holes: int
    volume: float


class Mesh(NamedTuple):
    """A placed triangle mesh: vertices [V, 3] (float64), faces [F, 3] (int64), and its info."""

    vertices: np.ndarray
    faces: np.ndarray
    info: MeshInfo


def rotation(degrees) -> np.ndarray:
    """[3, 3] rotation by degrees (rx, ry, rz) about the fixed x, y and z axes, in that order."""
    rx, ry, rz = (math.radians(float(a)) for a in degrees)
    cx, sx, cy, sy, cz, sz = (
        math.cos(rx),
        math.sin(rx),
        math.cos(ry),
        math.sin(ry),
        math.cos(rz),
        math.sin(rz),
    )
    mx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    my = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    mz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return mz @ my @ mx


def load_mesh(path: Path, label: str, scale, rotate, translate) -> Mesh:
    """Read the mesh file ``path`` (scenes flattened into one mesh) and place it: scale (a number
    or one per axis) about the file's origin, then rotate (degrees about x, y, z, in that
    order), then translate. Raises SceneError, naming ``label`` and the file, for a missing, empty,
    unreadable or unsupported file and for a mesh that encloses no volume."""
    import trimesh  # imported here: only scenes with mesh bodies pay for it

    where = f"{label} file {str(path)!r}"
    if path.suffix.lower() not in FORMATS:
        raise SceneError(
            f"{where}: format {path.suffix or '(no suffix)'!r} is not supported; "
            f"use one of {', '.join(FORMATS)}"
        )
    if not path.is_file():
        raise SceneError(f"{where} not found (looked for {str(path.resolve())!r})")
    if path.stat().st_size == 0:
        raise SceneError(f"{where} is empty")
    try:
        mesh = trimesh.load(str(path), force="mesh", process=True)
    except Exception as e:  # trimesh raises many kinds for a malformed file
        raise SceneError(f"{where} cannot be read as a mesh: {e}") from None
    faces = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), dtype=np.int64).reshape(-1, 3)
    if faces.shape[0] == 0:
        raise SceneError(f"{where} holds no triangles")
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    vertices = (vertices * np.asarray(scale, dtype=np.float64)) @ rotation(rotate).T
    vertices = vertices + np.asarray(translate, dtype=np.float64)
    volume, holes = closed_volume(vertices, faces)
    extent = np.ptp(vertices, axis=0)
    if not volume > NO_VOLUME * float(np.prod(extent)):
        raise SceneError(
            f"{where} encloses no volume ({faces.shape[0]} triangles, {holes} open boundary "
            f"loops, hole-filled volume {volume:.3g} m³): a triangle soup or an open sheet "
            "cannot be filled with particles"
        )
    info = MeshInfo(str(path), int(faces.shape[0]), bool(mesh.is_watertight), holes, volume)
    return Mesh(vertices, faces, info)


def closed_volume(vertices: np.ndarray, faces: np.ndarray) -> tuple[float, int]:
    """(|volume| [m³], number of holes) of the mesh with each hole closed by a fan of triangles
    from its centroid (divergence theorem: Σ det(a, b, c) / 6 over the triangles). A hole is a
    connected set of boundary edges (those whose reverse no triangle holds). A watertight mesh
    has no holes; a triangle soup closed this way has volume 0."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    tri = vertices[faces]
    total = float(np.sum(np.einsum("fi,fi->f", tri[:, 0], np.cross(tri[:, 1], tri[:, 2]))))
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    n = vertices.shape[0]
    key = edges[:, 0] * n + edges[:, 1]
    boundary = edges[~np.isin(key, edges[:, 1] * n + edges[:, 0])]  # [B, 2] directed a -> b
    if boundary.shape[0] == 0:
        return abs(total) / 6.0, 0
    graph = coo_matrix((np.ones(len(boundary)), (boundary[:, 0], boundary[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    hole = np.unique(label[boundary[:, 0]], return_inverse=True)[1].ravel()  # [B]
    holes = int(hole.max()) + 1
    ends = np.concatenate([boundary[:, 0], boundary[:, 1]])
    centroid = np.zeros((holes, 3))
    np.add.at(centroid, np.concatenate([hole, hole]), vertices[ends])
    centroid /= np.bincount(hole, minlength=holes)[:, None] * 2.0
    a, b, c = vertices[boundary[:, 0]], vertices[boundary[:, 1]], centroid[hole]
    total += float(np.sum(np.einsum("fi,fi->f", b, np.cross(a, c))))  # the fans (b, a, c)
    return abs(total) / 6.0, holes


def winding_number(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """[P] generalised winding number of the mesh at points [P, 3], in blocks of about CHUNK
    point-triangle pairs (float32 after centring on the mesh: the threshold is 0.5)."""
    centre = np.mean(vertices, axis=0)
    corners = (np.asarray(vertices, np.float64)[faces] - centre).astype(np.float32)  # [F, 3, 3]
    t = [[np.ascontiguousarray(corners[:, k, i]) for i in range(3)] for k in range(3)]
    points = (np.asarray(points, dtype=np.float64) - centre).astype(np.float32)
    out = np.zeros(points.shape[0])
    step = max(1, CHUNK // faces.shape[0])
    for s in range(0, points.shape[0], step):
        p = [points[s : s + step, i, None] for i in range(3)]  # [p, 1] per axis
        (ax, ay, az), (bx, by, bz), (cx, cy, cz) = (
            [t[k][i] - p[i] for i in range(3)] for k in range(3)
        )
        la = np.sqrt(ax * ax + ay * ay + az * az)
        lb = np.sqrt(bx * bx + by * by + bz * bz)
        lc = np.sqrt(cx * cx + cy * cy + cz * cz)
        det = ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx)
        den = la * lb * lc
        den += (ax * bx + ay * by + az * bz) * lc
        den += (bx * cx + by * cy + bz * cz) * la
        den += (cx * ax + cy * ay + cz * az) * lb
        out[s : s + step] = np.sum(np.arctan2(det, den), axis=1, dtype=np.float64)
    return out / (2.0 * math.pi)


def contains(mesh: Mesh, points: np.ndarray) -> np.ndarray:
    """[P] bool: which points lie inside the mesh (|winding number| > 0.5)."""
    if points.shape[0] == 0:
        return np.zeros(0, dtype=bool)
    return np.abs(winding_number(mesh.vertices, mesh.faces, points)) > 0.5
