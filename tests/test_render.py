"""Previews: particle colours by material and saturation, the 3D perspective view, the
animation, and `jaxsand render OUT` redrawing them from a run's saved frames."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from matplotlib.colors import to_rgba
from mpl_toolkits.mplot3d import Axes3D
from PIL import Image

from jaxsand import cli
from jaxsand.core.state import SAND, WATER
from jaxsand.io import FrameWriter, write_json
from jaxsand.render import COLORS, WET_SAND, View, animation, particle_colours, preview_figure

JAXSAND = str(Path(sys.executable).with_name("jaxsand"))
VIEW_2D = View((0.0, 0.0), (0.6, 0.4), 0.02)
VIEW_3D = View((0.0, 0.0, 0.0), (0.6, 0.4, 0.4), 0.02)


def _frames(view: View, n: int = 3, wet: bool = False) -> list[dict]:
    """n frames of 40 particles, half water and half sand, falling through the domain."""
    rng = np.random.default_rng(1)
    x0 = np.asarray(view.lower) + rng.random((40, view.dim)) * np.subtract(view.upper, view.lower)
    kind = np.array([WATER, SAND] * 20, np.int32)
    frames = []
    for k in range(n):
        x = x0.copy()
        x[:, -1] *= 1.0 - 0.2 * k
        frames.append(
            {
                "x": x.astype(np.float32),
                "v": np.zeros_like(x, np.float32),
                "kind": kind,
                "mass": np.ones(40, np.float32),
                "absorbed": np.zeros(40, np.float32),
                "saturation": np.where(kind == SAND, 0.5 * k if wet else 0.0, 0.0).astype(
                    np.float32
                ),
                "t": np.float64(0.01 * k),
            }
        )
    return frames


def test_particle_colours_follow_material_and_saturation():
    kind = np.array([WATER, SAND, SAND, SAND])
    rgba = particle_colours(kind, np.array([0.7, 0.0, 1.0, 0.5]))
    np.testing.assert_allclose(rgba[0], to_rgba(COLORS[WATER]))  # water ignores saturation
    np.testing.assert_allclose(rgba[1], to_rgba(COLORS[SAND]))
    np.testing.assert_allclose(rgba[2], to_rgba(WET_SAND))
    np.testing.assert_allclose(rgba[3], (rgba[1] + rgba[2]) / 2, atol=0.01)


def test_3d_preview_has_side_and_perspective_views_and_a_saturation_bar():
    fig = preview_figure(_frames(VIEW_3D, 3, wet=True), VIEW_3D)
    views = [ax for ax in fig.axes if ax.get_label() != "<colorbar>"]
    assert sum(isinstance(ax, Axes3D) for ax in views) == 3 and len(views) == 6
    assert [ax.get_ylabel() for ax in views if not isinstance(ax, Axes3D)] == ["z [m]"] * 3
    assert any(ax.get_ylabel() == "sand saturation" for ax in fig.axes)

    dry = preview_figure(_frames(VIEW_2D, 3), VIEW_2D)
    assert len(dry.axes) == 3 and not any(isinstance(ax, Axes3D) for ax in dry.axes)


@pytest.mark.parametrize("view", [VIEW_2D, VIEW_3D], ids=["2d", "3d"])
def test_animation_is_a_gif_of_every_frame(tmp_path, view):
    animation(_frames(view, 5, wet=True), tmp_path / "a.gif", view)
    with Image.open(tmp_path / "a.gif") as gif:
        assert gif.format == "GIF" and gif.n_frames == 5
        first = np.asarray(gif.convert("RGB"))
        gif.seek(4)
        assert np.any(first != np.asarray(gif.convert("RGB")))  # the particles moved
    assert not list(tmp_path.glob("*.tmp"))


def test_render_redraws_preview_and_animation_from_the_saved_frames(tmp_path):
    out = tmp_path / "out"
    writer = FrameWriter(out, ["npz"])
    for k, frame in enumerate(_frames(VIEW_2D, 4)):
        writer.write(k, frame)
    domain = {"lower": list(VIEW_2D.lower), "upper": list(VIEW_2D.upper), "spacing": 0.02}
    write_json(out / "summary.json", {"domain": domain})
    for name in ("preview.png", "animation.gif"):
        (out / name).write_bytes(b"stale")
    proc = subprocess.run(
        [JAXSAND, "render", str(out)], capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr
    assert str(out / "animation.gif") in proc.stdout
    assert (out / "preview.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with Image.open(out / "animation.gif") as gif:
        assert gif.n_frames == 4
    assert json.loads((out / "summary.json").read_text()) == {"domain": domain}


def test_render_without_frames_is_a_clear_error(tmp_path, capsys):
    assert cli.main(["render", str(tmp_path)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"jaxsand: error: no frames in {tmp_path}")
    assert "jaxsand run SCENE -o" in err
    assert not (tmp_path / "preview.png").exists()
