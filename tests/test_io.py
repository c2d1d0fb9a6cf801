"""Frames on disk: npz and vtu round trips, the pvd collection, and the frame writer."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pytest

from jaxsand.core.state import empty_state
from jaxsand.io import FIELDS, FrameWriter, frame_from_state, load_frame, write_npz, write_vtu


def _frame(n: int, dim: int, t: float = 0.125) -> dict:
    rng = np.random.default_rng(n + dim)
    return {
        "x": rng.random((n, dim)).astype(np.float32),
        "v": rng.standard_normal((n, dim)).astype(np.float32),
        "kind": rng.integers(1, 3, n).astype(np.int32),
        "mass": rng.random(n).astype(np.float32),
        "absorbed": rng.random(n).astype(np.float32),
        "saturation": rng.random(n).astype(np.float32),
        "t": np.float64(t),
    }


def _assert_same(a: dict, b: dict):
    assert set(a) == set(b) == set(FIELDS) | {"t"}
    for k in FIELDS:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        assert a[k].dtype == b[k].dtype, k
    assert float(a["t"]) == float(b["t"])


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("suffix, write", [(".npz", write_npz), (".vtu", write_vtu)])
def test_round_trip(tmp_path, dim, suffix, write):
    frame = _frame(37, dim)
    path = tmp_path / f"f{suffix}"
    write(path, frame)
    _assert_same(frame, load_frame(path))


def test_empty_frame_round_trips(tmp_path):
    frame = _frame(0, 2)
    write_vtu(tmp_path / "e.vtu", frame)
    _assert_same(frame, load_frame(tmp_path / "e.vtu"))


def test_vtu_is_a_vertex_grid_with_padded_points(tmp_path):
    frame = _frame(5, 2)
    write_vtu(tmp_path / "f.vtu", frame)
    root = ET.parse(tmp_path / "f.vtu").getroot()
    assert root.get("type") == "UnstructuredGrid"
    piece = root.find("UnstructuredGrid/Piece")
    assert piece.get("NumberOfPoints") == piece.get("NumberOfCells") == "5"
    assert root.find(".//Points/DataArray").get("NumberOfComponents") == "3"
    names = {e.get("Name") for e in root.iter("DataArray")}
    assert {"velocity", "kind", "mass", "connectivity", "offsets", "types", "TimeValue"} <= names


def test_frame_from_state_keeps_alive_rows():
    s = empty_state(8, 2)
    idx = np.array([1, 4, 6])
    s = s._replace(
        kind=s.kind.at[idx].set(np.array([1, 2, 1])),
        x=s.x.at[idx].set(np.arange(6, dtype=np.float32).reshape(3, 2)),
    )
    frame = frame_from_state(s, 0.5)
    assert frame["x"].shape == (3, 2) and frame["t"] == 0.5
    np.testing.assert_array_equal(frame["kind"], [1, 2, 1])
    np.testing.assert_array_equal(frame["x"], np.arange(6).reshape(3, 2))
    assert all(frame[k].shape[0] == 3 for k in FIELDS)


def test_frame_writer_writes_files_and_collection(tmp_path):
    writer = FrameWriter(tmp_path, ["npz", "vtk"])
    for k in range(3):
        writer.write(k, _frame(4, 3, t=0.1 * k))
    assert sorted(p.name for p in (tmp_path / "frames").iterdir()) == [
        f"frame_{k:05d}.npz" for k in range(3)
    ]
    pvd = ET.parse(tmp_path / "vtk" / "frames.pvd").getroot()
    sets = pvd.findall("Collection/DataSet")
    assert [d.get("file") for d in sets] == [f"frame_{k:05d}.vtu" for k in range(3)]
    assert [float(d.get("timestep")) for d in sets] == pytest.approx([0.0, 0.1, 0.2])
    assert all((tmp_path / "vtk" / d.get("file")).exists() for d in sets)
    assert not list(tmp_path.rglob("*.tmp"))


def test_frame_writer_only_writes_the_formats_asked_for(tmp_path):
    FrameWriter(tmp_path, ["npz"]).write(0, _frame(3, 2))
    assert (tmp_path / "frames" / "frame_00000.npz").exists()
    assert not (tmp_path / "vtk").exists()
