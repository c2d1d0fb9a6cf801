"""Outputs on disk: frames as npz for Python and VTK XML (.vtu + .pvd) for ParaView, surface
meshes as PLY and VTK XML PolyData (.vtp), checkpoints, and summary.json.

A frame is a dict of numpy arrays with one row per alive particle:
    x [n, d], v [n, d], kind [n] (1 water, 2 sand), mass [n], absorbed [n], saturation [n],
    and t, the simulated time of the frame (a scalar).
Layout under an output folder OUT:
    OUT/frames/frame_NNNNN.npz
    OUT/vtk/frame_NNNNN.vtu          vertices (2D points get z = 0) with point data
    OUT/vtk/frames.pvd               the collection of the .vtu files with their times
    OUT/surfaces/MATERIAL_NNNNN.ply  the surface of each material of a 3D frame (for Blender)
    OUT/surfaces/MATERIAL_NNNNN.vtp  the same surface for ParaView
    OUT/surfaces/surfaces.pvd        the collection of the .vtp files, one part per material
    OUT/checkpoint.npz               the last checkpoint (``Checkpoint``)
    OUT/summary.json
Every file is written whole to a temporary name and then renamed, so a run that stops leaves
only complete files behind.
"""

from __future__ import annotations

import base64
import io
import json
import os
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np
import trimesh

from .core.diagnostics import Diagnostics
from .core.state import FREE, State
from .sph.neighbors import NeighborList

FIELDS = ("x", "v", "kind", "mass", "absorbed", "saturation")
MATERIALS = ("water", "sand")  # the parts of surfaces.pvd, in this order
CHECKPOINT = "checkpoint.npz"
_VTK_TYPES = {
    np.dtype("<f4"): "Float32",
    np.dtype("<f8"): "Float64",
    np.dtype("<i4"): "Int32",
    np.dtype("u1"): "UInt8",
}
_VTK_VERTEX = 1


class OutputError(ValueError):
    """An output folder lacks what a command needs of it (frames, a summary, a checkpoint)."""


def frame_from_state(state: State, t: float) -> dict:
    """The alive rows of ``state`` as a frame dict of numpy arrays (see the module docstring)."""
    host = jax.device_get(state)
    alive = np.asarray(host.kind) != FREE
    frame = {k: np.asarray(getattr(host, k))[alive] for k in FIELDS}
    frame["t"] = np.float64(t)
    return frame


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def write_npz(path: str | Path, frame: dict) -> None:
    """Write a frame dict to ``path`` (.npz, uncompressed)."""
    buf = io.BytesIO()
    np.savez(buf, **frame)
    _atomic_write(Path(path), buf.getvalue())


def _b64(array: np.ndarray) -> str:
    """VTK XML 'binary' encoding: base64 of a UInt32 byte count followed by the raw data."""
    raw = np.ascontiguousarray(array).tobytes()
    return base64.b64encode(np.uint32(len(raw)).tobytes() + raw).decode("ascii")


def _pad3(a) -> np.ndarray:
    """[n, d] -> [n, 3] float32, padded with zeros (VTK points and vectors are 3D)."""
    a = np.asarray(a, np.float32)
    return np.concatenate([a, np.zeros((a.shape[0], 3 - a.shape[1]), np.float32)], axis=1)


def _data_array(parent: ET.Element, name: str | None, array: np.ndarray, components: int = 1):
    array = np.asarray(array).astype(array.dtype.newbyteorder("<"), copy=False)
    attrs = {"type": _VTK_TYPES[array.dtype], "format": "binary"}
    if name is not None:
        attrs["Name"] = name
    if components > 1:
        attrs["NumberOfComponents"] = str(components)
    ET.SubElement(parent, "DataArray", attrs).text = _b64(array)


def write_vtu(path: str | Path, frame: dict) -> None:
    """Write a frame as a VTK XML UnstructuredGrid of vertex cells (base64 binary, no compression).

    Points are x padded to 3 components; point data: velocity (3 components), kind, mass,
    absorbed, saturation. Field data: TimeValue (t) and dimension (d, for ``load_frame``).
    """
    x = np.asarray(frame["x"], np.float32)
    n, dim = x.shape
    root = ET.Element("VTKFile", type="UnstructuredGrid", version="0.1", byte_order="LittleEndian")
    grid = ET.SubElement(root, "UnstructuredGrid")
    field = ET.SubElement(grid, "FieldData")
    for name, value, vtk_type in (
        ("TimeValue", float(frame["t"]), "Float64"),
        ("dimension", dim, "Int32"),
    ):
        ET.SubElement(
            field, "DataArray", type=vtk_type, Name=name, NumberOfTuples="1", format="ascii"
        ).text = repr(value)
    piece = ET.SubElement(grid, "Piece", NumberOfPoints=str(n), NumberOfCells=str(n))
    point_data = ET.SubElement(piece, "PointData", Scalars="kind", Vectors="velocity")
    _data_array(point_data, "velocity", _pad3(frame["v"]), 3)
    _data_array(point_data, "kind", np.asarray(frame["kind"], np.int32))
    for name in ("mass", "absorbed", "saturation"):
        _data_array(point_data, name, np.asarray(frame[name], np.float32))
    _data_array(ET.SubElement(piece, "Points"), None, _pad3(x), 3)
    cells = ET.SubElement(piece, "Cells")
    _data_array(cells, "connectivity", np.arange(n, dtype=np.int32))
    _data_array(cells, "offsets", np.arange(1, n + 1, dtype=np.int32))
    _data_array(cells, "types", np.full(n, _VTK_VERTEX, np.uint8))
    _write_xml(Path(path), root)


def write_vtp(path: str | Path, vertices: np.ndarray, faces: np.ndarray, t: float) -> None:
    """Write a triangle mesh, vertices [V, 3] and faces [F, 3], as VTK XML PolyData (base64
    binary); field data TimeValue (t)."""
    root = ET.Element("VTKFile", type="PolyData", version="0.1", byte_order="LittleEndian")
    grid = ET.SubElement(root, "PolyData")
    ET.SubElement(
        ET.SubElement(grid, "FieldData"),
        "DataArray",
        type="Float64",
        Name="TimeValue",
        NumberOfTuples="1",
        format="ascii",
    ).text = repr(float(t))
    piece = ET.SubElement(
        grid, "Piece", NumberOfPoints=str(len(vertices)), NumberOfPolys=str(len(faces))
    )
    _data_array(ET.SubElement(piece, "Points"), None, np.asarray(vertices, np.float32), 3)
    polys = ET.SubElement(piece, "Polys")
    _data_array(polys, "connectivity", np.asarray(faces, np.int32).ravel())
    _data_array(polys, "offsets", np.arange(3, 3 * len(faces) + 1, 3, dtype=np.int32))
    _write_xml(Path(path), root)


def write_ply(path: str | Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Write a triangle mesh, vertices [V, 3] and faces [F, 3], as binary PLY."""
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    _atomic_write(Path(path), mesh.export(file_type="ply"))


def write_pvd(path: str | Path, entries: list[tuple[float, str, int]]) -> None:
    """Write a ParaView collection of (time, file relative to the .pvd, part) entries; the parts
    of one time are the blocks of one multiblock dataset."""
    root = ET.Element("VTKFile", type="Collection", version="0.1", byte_order="LittleEndian")
    coll = ET.SubElement(root, "Collection")
    for t, file, part in entries:
        attrs = {"timestep": repr(float(t)), "group": "", "part": str(part), "file": file}
        ET.SubElement(coll, "DataSet", attrs)
    _write_xml(Path(path), root)


def _write_xml(path: Path, root: ET.Element) -> None:
    ET.indent(root)
    _atomic_write(path, b'<?xml version="1.0"?>\n' + ET.tostring(root) + b"\n")


def _decode(element: ET.Element) -> np.ndarray:
    types = {v: k for k, v in _VTK_TYPES.items()}
    raw = base64.b64decode(element.text.strip())
    size = int(np.frombuffer(raw[:4], np.uint32)[0])
    values = np.frombuffer(raw[4 : 4 + size], types[element.get("type")])
    components = int(element.get("NumberOfComponents", "1"))
    return values.reshape(-1, components) if components > 1 else values


def load_frame(path: str | Path) -> dict:
    """Read a frame written by ``write_npz`` (.npz) or ``write_vtu`` (.vtu) back into a dict."""
    path = Path(path)
    if path.suffix == ".npz":
        with np.load(path) as data:
            frame = {k: data[k] for k in data.files}
        frame["t"] = float(frame["t"])
        return frame
    root = ET.parse(path).getroot()
    field = {e.get("Name"): e.text for e in root.iter("DataArray") if e.get("format") == "ascii"}
    dim = int(field["dimension"])
    point_data = {e.get("Name"): _decode(e) for e in root.find(".//PointData")}
    return {
        "x": _decode(root.find(".//Points/DataArray"))[:, :dim],
        "v": point_data["velocity"][:, :dim],
        "kind": point_data["kind"],
        "mass": point_data["mass"],
        "absorbed": point_data["absorbed"],
        "saturation": point_data["saturation"],
        "t": float(field["TimeValue"]),
    }


def write_json(path: str | Path, data: dict) -> None:
    """Write ``data`` as indented JSON."""
    _atomic_write(Path(path), (json.dumps(data, indent=2) + "\n").encode("utf-8"))


def load_frames(out_dir: str | Path) -> list[dict]:
    """The frames of a run in OUT, in order: from OUT/frames/*.npz, or else OUT/vtk/*.vtu
    (an empty list when there are neither)."""
    out = Path(out_dir)
    paths = sorted((out / "frames").glob("frame_*.npz")) or sorted(
        (out / "vtk").glob("frame_*.vtu")
    )
    return [load_frame(p) for p in paths]


class FrameWriter:
    """Writes each frame as soon as it is finished, in the formats asked for ("npz", "vtk",
    "surface").

    ``write(index, frame, surfaces)`` writes OUT/frames/frame_NNNNN.npz ("npz"),
    OUT/vtk/frame_NNNNN.vtu ("vtk") and OUT/surfaces/MATERIAL_NNNNN.ply and .vtp ("surface";
    ``surfaces`` maps a material name to a mesh with ``vertices`` [V, 3] and ``faces`` [F, 3]),
    and rewrites the collections OUT/vtk/frames.pvd and OUT/surfaces/surfaces.pvd so that they
    always list the frames written so far. ``times`` are those of the frames 0, 1, ... already
    on disk (a resumed run): the collections start with them.
    """

    def __init__(self, out_dir: str | Path, formats: list[str], times=()):
        self.out_dir = Path(out_dir)
        self.formats = list(formats)
        self._pvd: list[tuple[float, str, int]] = []
        self._surfaces: list[tuple[float, str, int]] = []
        self.out_dir.mkdir(parents=True, exist_ok=True)
        for fmt, sub in (("npz", "frames"), ("vtk", "vtk")):
            if fmt in self.formats:
                (self.out_dir / sub).mkdir(exist_ok=True)
        for index, t in enumerate(times):
            on_disk = [m for m in MATERIALS if self._surface(m, index, ".vtp").exists()]
            self._collect(index, float(t), on_disk)

    def _surface(self, material: str, index: int, suffix: str) -> Path:
        return self.out_dir / "surfaces" / f"{material}_{index:05d}{suffix}"

    def _collect(self, index: int, t: float, materials) -> None:
        """Add frame ``index`` at time t, and the surfaces of ``materials``, to the collections."""
        if "vtk" in self.formats:
            self._pvd.append((t, f"frame_{index:05d}.vtu", 0))
        if "surface" in self.formats:
            for part, material in enumerate(MATERIALS):
                if material in materials:
                    self._surfaces.append((t, self._surface(material, index, ".vtp").name, part))

    def write(self, index: int, frame: dict, surfaces: dict | None = None) -> None:
        name = f"frame_{index:05d}"
        t = float(frame["t"])
        surfaces = surfaces if "surface" in self.formats and surfaces else {}
        if "npz" in self.formats:
            write_npz(self.out_dir / "frames" / f"{name}.npz", frame)
        if "vtk" in self.formats:
            write_vtu(self.out_dir / "vtk" / f"{name}.vtu", frame)
        for material, mesh in surfaces.items():
            (self.out_dir / "surfaces").mkdir(exist_ok=True)
            write_ply(self._surface(material, index, ".ply"), mesh.vertices, mesh.faces)
            write_vtp(self._surface(material, index, ".vtp"), mesh.vertices, mesh.faces, t)
        self._collect(index, t, surfaces)
        if "vtk" in self.formats:
            write_pvd(self.out_dir / "vtk" / "frames.pvd", self._pvd)
        if self._surfaces:
            write_pvd(self.out_dir / "surfaces" / "surfaces.pvd", self._surfaces)


class Checkpoint(NamedTuple):
    """Everything a run needs to go on exactly as if it had not stopped after frame ``frame``.

    state          State, all C slots
    nbrs           NeighborList carried into the next chunk
    diagnostics    Diagnostics accumulated from the initial state to frame ``frame``
    frame          index of the last finished frame (0: the initial state)
    times          [frame + 1] simulated times of the frames 0..frame [s]
    wall_capacity  rows of wall images the run had grown to
    fingerprint    identifies the scene: its Config, Params, initial State and frame schedule
    counters       host counters by name (Python ints and floats)
    """

    state: State
    nbrs: NeighborList
    diagnostics: Diagnostics
    frame: int
    times: np.ndarray
    wall_capacity: int
    fingerprint: str
    counters: dict


def write_checkpoint(path: str | Path, ckpt: Checkpoint) -> None:
    """Write ``ckpt`` to ``path`` (.npz of named arrays, no pickles), atomically."""
    host = jax.device_get((ckpt.state, ckpt.nbrs, ckpt.diagnostics))
    arrays = {f"state.{k}": np.asarray(v) for k, v in host[0]._asdict().items()}
    arrays.update({f"nbrs.{k}": np.asarray(v) for k, v in host[1]._asdict().items()})
    for stage, record in host[2].items():
        arrays.update({f"diag.{stage}.{k}": np.asarray(v) for k, v in record._asdict().items()})
    arrays.update({f"counter.{k}": np.asarray(v) for k, v in ckpt.counters.items()})
    arrays.update(
        frame=np.int64(ckpt.frame),
        times=np.asarray(ckpt.times, np.float64),
        wall_capacity=np.int64(ckpt.wall_capacity),
        fingerprint=np.str_(ckpt.fingerprint),
    )
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    _atomic_write(Path(path), buf.getvalue())


def load_checkpoint(path: str | Path, diagnostics_like: Diagnostics) -> Checkpoint:
    """Read a checkpoint written by ``write_checkpoint``; ``diagnostics_like`` gives the stages
    and record types of the diagnostics (e.g. ``jax.eval_shape`` of a step's). Raises
    OutputError when the file is missing or is not such a checkpoint."""
    path = Path(path)
    try:
        with np.load(path) as data:
            arrays = {k: data[k] for k in data.files}
        return Checkpoint(
            state=State(*[arrays[f"state.{k}"] for k in State._fields]),
            nbrs=NeighborList(*[arrays[f"nbrs.{k}"] for k in NeighborList._fields]),
            diagnostics={
                stage: type(record)(*[arrays[f"diag.{stage}.{k}"] for k in record._fields])
                for stage, record in diagnostics_like.items()
            },
            frame=int(arrays["frame"]),
            times=arrays["times"],
            wall_capacity=int(arrays["wall_capacity"]),
            fingerprint=str(arrays["fingerprint"]),
            counters={
                k.removeprefix("counter."): v.item()
                for k, v in arrays.items()
                if k.startswith("counter.")
            },
        )
    except FileNotFoundError:
        raise OutputError(f"no checkpoint {str(path)!r} to resume from") from None
    except (OSError, ValueError, KeyError) as e:
        raise OutputError(f"{str(path)!r} is not a readable checkpoint: {e}") from None
