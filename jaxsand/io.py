"""Frames on disk: npz for Python, VTK XML (.vtu + .pvd) for ParaView, and summary.json.

A frame is a dict of numpy arrays with one row per alive particle:
    x [n, d], v [n, d], kind [n] (1 water, 2 sand), mass [n], absorbed [n], saturation [n],
    and t, the simulated time of the frame (a scalar).
Layout under an output folder OUT:
    OUT/frames/frame_NNNNN.npz
    OUT/vtk/frame_NNNNN.vtu     vertices (2D points get z = 0) with point data
    OUT/vtk/frames.pvd          the collection of the .vtu files with their times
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

import jax
import numpy as np

from .core.state import FREE, State

FIELDS = ("x", "v", "kind", "mass", "absorbed", "saturation")
_VTK_TYPES = {
    np.dtype("<f4"): "Float32",
    np.dtype("<f8"): "Float64",
    np.dtype("<i4"): "Int32",
    np.dtype("u1"): "UInt8",
}
_VTK_VERTEX = 1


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


def write_pvd(path: str | Path, entries: list[tuple[float, str]]) -> None:
    """Write a ParaView collection of (time, file relative to the .pvd) entries."""
    root = ET.Element("VTKFile", type="Collection", version="0.1", byte_order="LittleEndian")
    coll = ET.SubElement(root, "Collection")
    for t, file in entries:
        ET.SubElement(coll, "DataSet", timestep=repr(float(t)), group="", part="0", file=file)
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


class FrameWriter:
    """Writes each frame as soon as it is finished, in the formats asked for ("npz", "vtk").

    ``write(index, frame)`` writes OUT/frames/frame_NNNNN.npz and/or OUT/vtk/frame_NNNNN.vtu and
    rewrites OUT/vtk/frames.pvd so that it always lists the frames written so far.
    """

    def __init__(self, out_dir: str | Path, formats: list[str]):
        self.out_dir = Path(out_dir)
        self.formats = list(formats)
        self._pvd: list[tuple[float, str]] = []
        self.out_dir.mkdir(parents=True, exist_ok=True)
        for fmt, sub in (("npz", "frames"), ("vtk", "vtk")):
            if fmt in self.formats:
                (self.out_dir / sub).mkdir(exist_ok=True)

    def write(self, index: int, frame: dict) -> None:
        name = f"frame_{index:05d}"
        if "npz" in self.formats:
            write_npz(self.out_dir / "frames" / f"{name}.npz", frame)
        if "vtk" in self.formats:
            write_vtu(self.out_dir / "vtk" / f"{name}.vtu", frame)
            self._pvd.append((float(frame["t"]), f"{name}.vtu"))
            write_pvd(self.out_dir / "vtk" / "frames.pvd", self._pvd)
