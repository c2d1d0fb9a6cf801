"""Long runs: checkpoints, `jaxsand run --resume` after a kill, and Ctrl-C.

The scene is a small 2D water column (100 particles, 8 frames of 36 steps, a checkpoint every 2
frames): water only, so that each process compiles it in a few seconds.
"""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import threading
import time
import xml.etree.ElementTree as ET
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from jaxsand import cli, driver, load_scene
from jaxsand.io import CHECKPOINT, FrameWriter, load_frame, load_frames

JAXSAND = str(Path(sys.executable).with_name("jaxsand"))
FRAMES = 8
COLUMN = """\
name = "column"

[domain]
dim = 2
lower = [0.0, 0.0]
upper = [0.6, 0.4]
spacing = 0.02

[time]
duration = 0.08
frame_every = 0.01

[[body]]
material = "water"
shape = "box"
lower = [0.0, 0.0]
upper = [0.2, 0.2]

[output]
formats = ["npz", "vtk"]
preview = false
checkpoint_every = 2
"""
TIMINGS = {"wall_time_s", "compile_s", "ms_per_step"}  # the keys of a summary that may differ


@pytest.fixture
def column(tmp_path) -> Path:
    path = tmp_path / "column.toml"
    path.write_text(COLUMN)
    return path


def _npz(data: bytes) -> dict:
    with np.load(io.BytesIO(data)) as f:
        return {k: f[k] for k in f.files}


def _same_frames(a: dict, b: dict) -> bool:
    return all(np.array_equal(a[k], b[k]) for k in ("x", "v")) and float(a["t"]) == float(b["t"])


def test_a_killed_run_resumes_to_the_frames_of_an_uninterrupted_one_bit_for_bit(column, tmp_path):
    """`jaxsand run` is killed (SIGKILL) once frame 3 is on disk, then continued with --resume:
    every frame equals that of a `jaxsand run` that was never stopped, and no finished frame is
    lost. Every run is a fresh process of the command, as a user runs it."""
    out = tmp_path / "killed"
    proc = subprocess.Popen(
        [JAXSAND, "run", "-q", str(column), "-o", str(out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    on_disk = {}  # the frames written when the run was killed

    def kill_after_frame_3():
        deadline = time.monotonic() + 300
        while not (out / "frames" / "frame_00003.npz").exists() and time.monotonic() < deadline:
            time.sleep(0.005)
        os.kill(proc.pid, signal.SIGKILL)
        on_disk.update({p.name: p.read_bytes() for p in (out / "frames").glob("frame_*.npz")})

    killer = threading.Thread(target=kill_after_frame_3)
    killer.start()
    # meanwhile, the uninterrupted run (the same machine, the same compiled code)
    whole = [JAXSAND, "run", "-q", str(column), "-o", str(tmp_path / "reference")]
    assert subprocess.run(whole, capture_output=True, timeout=600).returncode == 0
    reference = SimpleNamespace(frames=load_frames(tmp_path / "reference"))
    killer.join()
    assert proc.wait() == -signal.SIGKILL
    assert 4 <= len(on_disk) < FRAMES + 1, sorted(on_disk)

    again = [JAXSAND, "run", "-q", str(column), "-o", str(out), "--resume"]
    assert subprocess.run(again, capture_output=True, timeout=600).returncode == 0

    frames = sorted((out / "frames").glob("frame_*.npz"))
    assert [p.name for p in frames] == [f"frame_{k:05d}.npz" for k in range(FRAMES + 1)]
    for k, path in enumerate(frames):
        assert _same_frames(load_frame(path), reference.frames[k]), path.name
    for name, data in on_disk.items():
        assert _same_frames(_npz(data), load_frame(out / "frames" / name)), name
    assert np.abs(reference.frames[-1]["x"] - reference.frames[0]["x"]).max() > 0.01

    pvd = [(tmp_path / d / "vtk" / "frames.pvd").read_text() for d in ("reference", "killed")]
    assert pvd[0] == pvd[1]
    summaries = [
        json.loads((tmp_path / d / "summary.json").read_text()) for d in ("reference", "killed")
    ]
    assert {k: v for k, v in summaries[1].items() if k not in TIMINGS} == {
        k: v for k, v in summaries[0].items() if k not in TIMINGS
    }
    assert summaries[1]["frames"] == FRAMES + 1 and summaries[1]["error"] is None
    ckpt = driver.read_checkpoint(load_scene(column), out)
    assert ckpt.frame == FRAMES and len(ckpt.times) == FRAMES + 1


def test_ctrl_c_stops_after_the_frame_with_a_checkpoint_and_says_how_to_resume(
    column, tmp_path, monkeypatch, capsys
):
    out = tmp_path / "out"
    write = FrameWriter.write

    def write_then_ctrl_c(self, index, frame, surfaces=None):
        write(self, index, frame, surfaces)
        if index == 3:
            signal.raise_signal(signal.SIGINT)

    monkeypatch.setattr(FrameWriter, "write", write_then_ctrl_c)
    assert cli.main(["run", "-q", str(column), "-o", str(out)]) == 130
    monkeypatch.undo()
    err = capsys.readouterr().err
    assert "stopping after this frame" in err
    assert f"interrupted after frame 3; continue with: jaxsand run {column} -o {out} --resume" in (
        err
    )
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    scene = load_scene(column)
    assert driver.read_checkpoint(scene, out).frame == 3
    assert len(list((out / "frames").glob("frame_*.npz"))) == 4
    assert json.loads((out / "summary.json").read_text())["error"].startswith("Interrupted")

    # a checkpoint resumes only its own scene
    other = tmp_path / "other.toml"
    other.write_text(COLUMN.replace("upper = [0.2, 0.2]", "upper = [0.2, 0.1]"))
    assert cli.main(["run", "-q", str(other), "-o", str(out), "--resume"]) == 1
    assert "is of another scene" in capsys.readouterr().err

    assert cli.main(["run", "-q", str(column), "-o", str(out), "--resume"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == FRAMES + 1 and summary["error"] is None
    assert summary["steps"] == FRAMES * scene.steps_per_frame
    assert len(ET.parse(out / "vtk" / "frames.pvd").getroot().findall(".//DataSet")) == FRAMES + 1


def test_resume_without_a_checkpoint_is_a_clear_error(column, tmp_path, capsys):
    assert cli.main(["run", "-q", str(column), "-o", str(tmp_path / "none"), "--resume"]) == 1
    err = capsys.readouterr().err.strip()
    assert (
        err
        == f"jaxsand: error: no checkpoint {str(tmp_path / 'none' / CHECKPOINT)!r} to resume from"
    )
    assert not (tmp_path / "none").exists()
