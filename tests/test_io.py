"""Outputs on disk: npz and vtu round trips, the pvd collections, the frame writer with its
surfaces, and checkpoints."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from typing import NamedTuple

import jax
import numpy as np
import pytest
import trimesh

from jaxsand.core.state import State, empty_state
from jaxsand.io import (
    FIELDS,
    Checkpoint,
    FrameWriter,
    OutputError,
    _decode,
    frame_from_state,
    load_checkpoint,
    load_frame,
    load_frames,
    write_checkpoint,
    write_npz,
    write_vtu,
)
from jaxsand.sph.neighbors import NeighborList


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


def _cube(size: float = 1.0):
    return trimesh.creation.box(extents=(size, size, size))


def test_frame_writer_writes_surfaces_and_their_collection(tmp_path):
    writer = FrameWriter(tmp_path, ["vtk", "surface"])
    writer.write(0, _frame(4, 3, t=0.0), {"water": _cube(), "sand": _cube(0.5)})
    writer.write(1, _frame(4, 3, t=0.1), {"sand": _cube(0.5)})
    writer.write(2, _frame(4, 3, t=0.2))  # no surfaces for this frame
    surfaces = tmp_path / "surfaces"
    assert sorted(p.name for p in surfaces.iterdir()) == [
        "sand_00000.ply",
        "sand_00000.vtp",
        "sand_00001.ply",
        "sand_00001.vtp",
        "surfaces.pvd",
        "water_00000.ply",
        "water_00000.vtp",
    ]
    sets = ET.parse(surfaces / "surfaces.pvd").getroot().findall("Collection/DataSet")
    assert [(d.get("file"), d.get("part"), float(d.get("timestep"))) for d in sets] == [
        ("water_00000.vtp", "0", 0.0),
        ("sand_00000.vtp", "1", 0.0),
        ("sand_00001.vtp", "1", 0.1),
    ]
    ply = trimesh.load(surfaces / "water_00000.ply")
    assert ply.is_watertight and ply.volume == pytest.approx(1.0)
    piece = ET.parse(surfaces / "sand_00001.vtp").getroot().find("PolyData/Piece")
    assert (piece.get("NumberOfPoints"), piece.get("NumberOfPolys")) == ("8", "12")
    faces = _decode(piece.find("Polys/DataArray[@Name='connectivity']")).reshape(-1, 3)
    np.testing.assert_array_equal(faces, _cube().faces)
    assert len(ET.parse(tmp_path / "vtk" / "frames.pvd").getroot().findall(".//DataSet")) == 3


def test_frame_writer_given_earlier_times_lists_those_frames_first(tmp_path):
    """A resumed run's writer: its collections start with the frames already on disk."""
    first = FrameWriter(tmp_path, ["vtk", "surface"])
    first.write(0, _frame(4, 3, t=0.0), {"sand": _cube()})
    first.write(1, _frame(4, 3, t=0.1), {"water": _cube()})
    first.write(2, _frame(4, 3, t=0.2), {"water": _cube()})  # after the checkpoint: rewritten
    resumed = FrameWriter(tmp_path, ["vtk", "surface"], times=[0.0, 0.1])
    resumed.write(2, _frame(4, 3, t=0.2), {"water": _cube()})
    vtk = ET.parse(tmp_path / "vtk" / "frames.pvd").getroot().findall(".//DataSet")
    assert [d.get("file") for d in vtk] == [f"frame_{k:05d}.vtu" for k in range(3)]
    sets = ET.parse(tmp_path / "surfaces" / "surfaces.pvd").getroot().findall(".//DataSet")
    assert [d.get("file") for d in sets] == ["sand_00000.vtp", "water_00001.vtp", "water_00002.vtp"]


class _Record(NamedTuple):
    flags: np.ndarray
    max_speed: np.ndarray

    REDUCE = {"flags": "or", "max_speed": "max"}


def test_checkpoint_round_trips_exactly(tmp_path):
    rng = np.random.default_rng(0)
    state = State(*[np.asarray(leaf) for leaf in empty_state(16, 3)])
    state = state._replace(
        x=rng.random((16, 3), dtype=np.float32), kind=rng.integers(0, 3, 16, dtype=np.int32)
    )
    nbrs = NeighborList(rng.integers(0, 17, (16, 5), dtype=np.int32), state.x + 1e-3)
    diag = {"boundaries": _Record(np.int32(4), np.float32(1.25))}
    ckpt = Checkpoint(
        state, nbrs, diag, 3, np.array([0.0, 0.1, 0.2, 0.3]), 40, "abc", {"steps": 30, "run_s": 1.5}
    )
    path = tmp_path / "checkpoint.npz"
    write_checkpoint(path, ckpt)
    back = load_checkpoint(path, diag)
    before, after = (jax.tree.leaves((c.state, c.nbrs)) for c in (ckpt, back))
    for a, b in zip(before, after, strict=True):
        np.testing.assert_array_equal(a, b)
        assert a.dtype == b.dtype
    assert type(back.diagnostics["boundaries"]) is _Record
    assert back.diagnostics["boundaries"] == diag["boundaries"]
    assert back.diagnostics["boundaries"].max_speed.dtype == np.float32
    np.testing.assert_array_equal(back.times, ckpt.times)
    assert (back.frame, back.wall_capacity, back.fingerprint) == (3, 40, "abc")
    assert back.counters == {"steps": 30, "run_s": 1.5}
    assert isinstance(back.counters["steps"], int)
    assert not list(tmp_path.glob("*.tmp"))


def test_missing_or_foreign_checkpoint_is_an_output_error(tmp_path):
    with pytest.raises(OutputError, match="no checkpoint"):
        load_checkpoint(tmp_path / "checkpoint.npz", {})
    write_npz(tmp_path / "checkpoint.npz", _frame(3, 2))
    with pytest.raises(OutputError, match="is not a readable checkpoint"):
        load_checkpoint(tmp_path / "checkpoint.npz", {})


def test_load_frames_reads_npz_or_else_vtu(tmp_path):
    assert load_frames(tmp_path) == []
    writer = FrameWriter(tmp_path, ["vtk"])
    for k in range(3):
        writer.write(k, _frame(5, 2, t=0.1 * k))
    assert [f["t"] for f in load_frames(tmp_path)] == pytest.approx([0.0, 0.1, 0.2])
    (tmp_path / "frames").mkdir()
    write_npz(tmp_path / "frames" / "frame_00000.npz", _frame(5, 2, t=7.0))
    assert [f["t"] for f in load_frames(tmp_path)] == [7.0]
