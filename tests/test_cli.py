"""`jaxsand run` end to end on a tiny 2D scene, and its exit status on bad input."""

from __future__ import annotations

import json
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from jaxsand import driver, load_scene
from jaxsand import rollout as ro
from jaxsand.core import errors
from jaxsand.io import FIELDS, load_frame

JAXSAND = str(Path(sys.executable).with_name("jaxsand"))


def _run(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [JAXSAND, "run", "-q", *args], cwd=cwd, capture_output=True, text=True, timeout=600
    )


def test_run_writes_frames_vtk_summary_previews_and_checkpoint(tiny_toml, tmp_path):
    out = tmp_path / "out"
    proc = _run(str(tiny_toml), "-o", str(out), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert str(out) in proc.stdout and "ms/step" in proc.stdout

    summary = json.loads((out / "summary.json").read_text())
    assert {
        "scene",
        "dim",
        "particles",
        "capacity",
        "steps",
        "dt",
        "frames",
        "wall_time_s",
        "ms_per_step",
        "diagnostics",
        "backend",
        "error",
    } <= set(summary)
    assert summary["backend"] == "numba"
    assert {
        "max_neighbors",
        "max_occupancy",
        "max_speed",
        "max_compression",
        "rebuilds",
        "kinetic_energy",
        "sand",
    } <= set(summary["diagnostics"])
    sand = summary["diagnostics"]["sand"]
    assert set(sand) == {"n_sand", "n_yielding"}  # the elastoplastic law's report
    assert sand["n_sand"] == 30 and 0 <= sand["n_yielding"] <= 30
    assert summary["scene"] == "tiny" and summary["error"] is None
    assert summary["particles"] == {"water": 100, "sand": 30, "total": 130}
    assert summary["frames"] == 4 and summary["ms_per_step"] > 0

    npz = sorted((out / "frames").glob("frame_*.npz"))
    assert len(npz) == 4
    frames = [load_frame(p) for p in npz]
    for f in frames:
        assert set(FIELDS) | {"t"} == set(f)
        assert f["x"].shape == (130, 2) and f["v"].shape == (130, 2)
        assert all(f[k].shape == (130,) for k in ("kind", "mass", "absorbed", "saturation"))
        assert set(np.unique(f["kind"])) == {1, 2}
    times = [f["t"] for f in frames]
    assert times[0] == 0.0 and np.all(np.diff(times) > 0)
    assert times[-1] == summary["t"] == 0.06
    assert np.abs(frames[-1]["x"] - frames[0]["x"]).max() > 0  # the water moved

    vtus = sorted((out / "vtk").glob("frame_*.vtu"))
    assert len(vtus) == 4
    for p in vtus:
        piece = ET.parse(p).getroot().find("UnstructuredGrid/Piece")
        assert int(piece.get("NumberOfPoints")) == 130
    pvd = ET.parse(out / "vtk" / "frames.pvd").getroot()
    assert len(pvd.findall("Collection/DataSet")) == 4
    assert (out / "preview.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "animation.gif").read_bytes()[:6] == b"GIF89a"
    assert not (out / "surfaces").exists()  # surfaces are 3D only
    checkpoint = driver.read_checkpoint(load_scene(tiny_toml), out)
    assert checkpoint.frame == 3 and list(checkpoint.times) == times


def test_summary_reports_rigid_sand_clusters(tmp_path):
    """Two separate blocks of cohesive sand at rest on the floor: two rigid clusters."""
    block = {"material": "sand", "shape": "box"}
    scene = load_scene(
        {
            "name": "two_blocks",
            "domain": {"dim": 2, "lower": [0.0, 0.0], "upper": [0.4, 0.2], "spacing": 0.02},
            "time": {"duration": 0.04, "frame_every": 0.02},
            "sand": {"cohesion": 2000.0, "model": "clusters"},
            "body": [
                {**block, "lower": [0.0, 0.0], "upper": [0.12, 0.1]},
                {**block, "lower": [0.28, 0.0], "upper": [0.4, 0.1]},
            ],
            "output": {"formats": ["npz"], "preview": False},
        }
    )
    driver.simulate(scene, tmp_path / "out", progress=False)
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["particles"]["sand"] == 60 and summary["error"] is None
    sand = summary["diagnostics"]["sand"]
    assert sand["n_rigid"] == 60
    assert sand["n_clusters"] == sand["max_n_clusters"] == 2
    assert sand["cluster_rounds"] >= 1


def test_summary_has_no_sand_diagnostics_without_sand(tiny_dict):
    tiny_dict["body"] = tiny_dict["body"][:1]  # the water column only
    scene = load_scene(tiny_dict)
    _, _, diag = ro.initialize_jit(scene.state, scene.params, scene.cfg)
    assert driver._diagnostics(diag, scene, scene.cfg, 0)["sand"] is None


def test_bad_scene_exits_1_with_the_message(tiny_toml, tmp_path):
    tiny_toml.write_text(tiny_toml.read_text().replace("spacing = 0.02", "spacing = -0.02"))
    proc = _run(str(tiny_toml), cwd=tmp_path)
    assert proc.returncode == 1
    assert proc.stderr.strip() == ("jaxsand: error: [domain] spacing must be > 0, got -0.02")
    assert not (tmp_path / "out").exists()


def test_failed_run_exits_1_and_keeps_the_summary(tiny_toml, tmp_path):
    tiny_toml.write_text(tiny_toml.read_text() + "\n[neighbors]\ncapacity = 4\n")
    out = tmp_path / "out"
    proc = _run(str(tiny_toml), "-o", str(out), cwd=tmp_path)
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr
    assert "raise [neighbors] capacity to at least" in lines[0]
    summary = json.loads((out / "summary.json").read_text())
    assert "neighbors" in summary["error"] and summary["frames"] == 0


def test_missing_scene_file_exits_1(tmp_path):
    proc = _run("nope.toml", cwd=tmp_path)
    assert proc.returncode == 1 and "cannot read scene file 'nope.toml'" in proc.stderr


def test_frames_finished_before_a_failure_stay_on_disk(tiny_toml, tmp_path, monkeypatch):
    def check(diag, cfg, where=""):
        if where.startswith("frame 2"):
            raise errors.SimulationError(f"simulation stopped ({where}): injected")

    monkeypatch.setattr(driver.errors, "check", check)
    out = tmp_path / "out"
    with pytest.raises(errors.SimulationError, match="injected"):
        driver.simulate(load_scene(tiny_toml), out, progress=False)
    assert sorted(p.name for p in (out / "frames").iterdir()) == [
        "frame_00000.npz",
        "frame_00001.npz",
    ]
    assert len(ET.parse(out / "vtk" / "frames.pvd").getroot().findall("Collection/DataSet")) == 2
    summary = json.loads((out / "summary.json").read_text())
    assert "frame 2" in summary["error"] and summary["frames"] == 2 and summary["t"] == 0.02
