"""Mesh bodies: winding-number sampling volumes, placement, file resolution and bad inputs."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh

from jaxsand.scene import SceneError, load_scene
from jaxsand.scene.mesh import closed_volume, rotation

DATA = Path(__file__).parent / "data"


def _scene(body: dict, spacing: float, upper=(0.5, 0.5, 0.5), dim: int = 3) -> dict:
    body = {"material": "sand", "shape": "mesh", **body}
    return {
        "domain": {
            "dim": dim,
            "lower": [0.0] * dim,
            "upper": list(upper)[:dim],
            "spacing": spacing,
        },
        "time": {"duration": 0.01, "frame_every": 0.01},
        "body": [body],
    }


def _particles(scene) -> np.ndarray:
    return np.asarray(scene.state.x)[np.asarray(scene.state.kind) > 0].astype(np.float64)


def test_box_mesh_volume(tmp_path):
    extents, spacing = np.array([0.2, 0.15, 0.1]), 0.01  # 20 particles across x
    trimesh.creation.box(extents=extents).export(tmp_path / "box.stl")
    s = load_scene(
        _scene({"file": str(tmp_path / "box.stl"), "translate": [0.253, 0.21, 0.17]}, spacing)
    )
    volume = len(_particles(s)) * spacing**3
    assert volume == pytest.approx(float(np.prod(extents)), rel=0.03)
    assert s.meshes[0].watertight and s.meshes[0].holes == 0 and s.meshes[0].faces == 12


def test_icosphere_volume(tmp_path):
    radius, spacing = 0.1, 0.01  # 20 particles across
    trimesh.creation.icosphere(subdivisions=4, radius=radius).export(tmp_path / "ball.obj")
    s = load_scene(_scene({"file": str(tmp_path / "ball.obj"), "translate": [0.25] * 3}, spacing))
    x = _particles(s)
    assert len(x) * spacing**3 == pytest.approx(4.0 / 3.0 * math.pi * radius**3, rel=0.03)
    assert np.all(np.linalg.norm(x - 0.25, axis=-1) <= radius)


def test_bunny_volume_matches_hole_filled_volume():
    """The open Stanford bunny at 20 particles across: the winding-number sample against the
    volume of the surface with its 5 holes closed by fans (divergence theorem, no sampling)."""
    bunny = trimesh.load(DATA / "bunny.ply", force="mesh")
    assert not bunny.is_watertight
    spacing = float(np.max(bunny.extents)) / 20
    reference, holes = closed_volume(np.asarray(bunny.vertices), np.asarray(bunny.faces))
    assert holes > 0
    s = load_scene(
        _scene(
            {"file": str(DATA / "bunny.ply"), "rotate": [90, 0, 0], "translate": [0.1, 0.1, 0.0]},
            spacing,
            upper=(0.2, 0.2, 0.2),
        )
    )
    info = s.meshes[0]
    assert info.faces == 16301 and not info.watertight and info.holes == holes
    assert info.volume == pytest.approx(reference, rel=1e-3)  # placement keeps the volume
    assert len(_particles(s)) * spacing**3 == pytest.approx(reference, rel=0.05)


def test_duck_volume_matches_hole_filled_volume():
    """The open glTF duck shipped with the package, scaled to 0.165 m and turned z up, at 20
    particles across: the winding-number sample against its hole-filled volume."""
    duck_file = Path(__file__).parents[1] / "jaxsand" / "meshes" / "Duck.glb"
    duck = trimesh.load(duck_file, force="mesh")
    assert not duck.is_watertight
    scale = 0.1
    spacing = scale * float(np.max(duck.extents)) / 20
    reference, _ = closed_volume(np.asarray(duck.vertices), np.asarray(duck.faces))
    placement = {"scale": scale, "rotate": [90, 0, 0], "translate": [0.1, 0.1, 0.0]}
    s = load_scene(_scene({"file": str(duck_file), **placement}, spacing, upper=(0.2, 0.2, 0.2)))
    assert s.meshes[0].volume == pytest.approx(reference * scale**3, rel=1e-3)
    assert len(_particles(s)) * spacing**3 == pytest.approx(reference * scale**3, rel=0.05)


def test_rotation_order():
    np.testing.assert_allclose(rotation([90, 0, 0]) @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    # x first (y -> z), then y (z -> x)
    np.testing.assert_allclose(rotation([90, 90, 0]) @ [0, 1, 0], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(rotation([0, 0, 90]) @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_scale_rotate_translate_move_the_particles(tmp_path):
    spacing = 0.01
    trimesh.creation.box(extents=[0.1, 0.04, 0.06]).export(tmp_path / "box.ply")
    plain = _particles(
        load_scene(_scene({"file": str(tmp_path / "box.ply"), "translate": [0.25] * 3}, spacing))
    )
    body = {
        "file": str(tmp_path / "box.ply"),
        "scale": [1.0, 2.0, 1.0],  # -> 0.1 x 0.08 x 0.06
        "rotate": [0.0, 0.0, 90.0],  # -> 0.08 x 0.1 x 0.06
        "translate": [0.3, 0.2, 0.1],
    }
    x = _particles(load_scene(_scene(body, spacing)))
    half = np.array([0.04, 0.05, 0.03])
    np.testing.assert_allclose(x.min(axis=0), [0.3, 0.2, 0.1] - half + spacing / 2, atol=1e-6)
    np.testing.assert_allclose(x.max(axis=0), [0.3, 0.2, 0.1] + half - spacing / 2, atol=1e-6)
    assert len(x) == 8 * 10 * 6 and len(plain) == 10 * 4 * 6
    uniform = _particles(
        load_scene(
            _scene(
                {**body, "scale": 0.5, "rotate": [0, 0, 0], "translate": [0.305, 0.2, 0.105]},
                spacing,
            )
        )
    )
    assert len(uniform) == 5 * 2 * 3


def test_relative_file_is_resolved_against_the_scene_file(tmp_path, monkeypatch):
    (tmp_path / "scenes").mkdir()
    trimesh.creation.box(extents=[0.1, 0.1, 0.1]).export(tmp_path / "scenes" / "cube.stl")
    (tmp_path / "scenes" / "cube.toml").write_text(
        "[domain]\ndim = 3\nlower = [0.0, 0.0, 0.0]\nupper = [0.3, 0.3, 0.3]\nspacing = 0.02\n"
        "[time]\nduration = 0.01\nframe_every = 0.01\n"
        '[[body]]\nmaterial = "water"\nshape = "mesh"\nfile = "cube.stl"\n'
        "translate = [0.15, 0.15, 0.05]\n"
    )
    monkeypatch.chdir(tmp_path)
    assert len(_particles(load_scene(Path("scenes") / "cube.toml"))) == 125
    with pytest.raises(SceneError, match="cube.stl' not found"):  # a dict: the current directory
        load_scene(_scene({"file": "cube.stl", "translate": [0.15, 0.15, 0.05]}, 0.02))


def _bad(tmp_path, name: str):
    """A mutation of a good mesh body (a 0.1 m cube at the centre of the domain)."""
    cube = tmp_path / "cube.stl"
    trimesh.creation.box(extents=[0.1, 0.1, 0.1]).export(cube)
    (tmp_path / "empty.obj").write_bytes(b"")
    (tmp_path / "garbage.ply").write_text("this is not a mesh\n")
    (tmp_path / "cube.xyz").write_text("0 0 0\n")
    shutil.copy(DATA / "soup.stl", tmp_path / "soup.stl")
    body = {"file": str(cube), "translate": [0.25, 0.25, 0.25]}
    dim = 3
    if name == "2d":
        dim = 2
    elif name == "missing file key":
        del body["file"]
    elif name == "not a string":
        body["file"] = 3
    else:
        body.update(
            {
                "missing": {"file": str(tmp_path / "nope.stl")},
                "empty": {"file": str(tmp_path / "empty.obj")},
                "garbage": {"file": str(tmp_path / "garbage.ply")},
                "format": {"file": str(tmp_path / "cube.xyz")},
                "soup": {"file": str(tmp_path / "soup.stl"), "translate": [0.0, 0.0, 0.0]},
                "outside": {"translate": [0.47, 0.25, 0.25]},
                "scale": {"scale": [1.0, -1.0, 1.0]},
                "zero scale": {"scale": 0.0},
                "rotate": {"rotate": [90.0, 0.0]},
                "unknown key": {"position": [0.0, 0.0, 0.0]},
            }[name]
        )
    return _scene(body, 0.02, dim=dim)


BAD = [
    ("2d", "[[body]] 1 (mesh) needs a 3D domain ([domain] dim = 3), got 2"),
    ("missing file key", "[[body]] 1 (mesh) file is required"),
    ("not a string", "[[body]] 1 (mesh) file must be the path of a mesh file, got 3"),
    ("missing", "nope.stl' not found (looked for"),
    ("empty", "empty.obj' is empty"),
    ("garbage", "garbage.ply' cannot be read as a mesh"),
    ("format", "cube.xyz': format '.xyz' is not supported; use one of .obj, .stl"),
    ("soup", "soup.stl' encloses no volume (100 triangles"),
    ("outside", "cube.stl') reaches outside the domain on axis x"),
    ("scale", "scale must be > 0 on every axis, got [1.0, -1.0, 1.0]"),
    ("zero scale", "scale must be > 0, got 0.0"),
    ("rotate", "rotate must be a list of 3 numbers"),
    ("unknown key", "(mesh) has unknown key 'position'; allowed keys"),
]


@pytest.mark.parametrize("name, fragment", BAD, ids=[b[0] for b in BAD])
def test_bad_mesh_body(tmp_path, name, fragment):
    with pytest.raises(SceneError) as info:
        load_scene(_bad(tmp_path, name))
    assert fragment in str(info.value)


def test_bad_mesh_messages_are_distinct():
    assert len({b[1] for b in BAD}) == len(BAD)
