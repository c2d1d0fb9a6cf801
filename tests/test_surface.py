"""Surface meshes of particle sets: closed, watertight, enclosing the bodies' volume, also where
a body lies against the walls of the domain."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from helpers import lattice

from jaxsand.core.state import SAND, WATER
from jaxsand.io import write_ply
from jaxsand.surface import LEVEL, colour_field, material_surfaces, surface

S = 0.02  # particle spacing [m]
LOWER, UPPER = (0.0, 0.0, 0.0), (0.6, 0.4, 0.4)
CELLS = lattice((30, 20, 20), S, centred=True)  # the lattice that fills the domain


def _ball(center, radius: float) -> np.ndarray:
    return CELLS[np.linalg.norm(CELLS - np.asarray(center), axis=1) < radius]


def _box(lower, upper) -> np.ndarray:
    return CELLS[np.all((CELLS > np.asarray(lower)) & (CELLS < np.asarray(upper)), axis=1)]


def _ply(tmp_path, mesh) -> trimesh.Trimesh:
    """The mesh written as PLY and read back with trimesh."""
    path = tmp_path / "surface.ply"
    write_ply(path, mesh.vertices, mesh.faces)
    return trimesh.load(path)


@pytest.mark.parametrize("radius", [0.06, 0.1])
def test_sphere_surface_is_watertight_and_holds_the_sphere(tmp_path, radius):
    center = (0.3, 0.2, 0.2)
    m = _ply(tmp_path, surface(_ball(center, radius), S, LOWER, UPPER))
    assert m.is_watertight and m.is_winding_consistent
    # measured: 1.02 (r = 3 spacings) and 0.99 (r = 5 spacings) of the sphere's volume
    assert m.volume == pytest.approx(4.0 / 3.0 * math.pi * radius**3, rel=0.05)
    np.testing.assert_allclose(m.center_mass, center, atol=0.05 * S)
    r = np.linalg.norm(m.vertices - np.asarray(center), axis=1)
    assert np.all(np.abs(r - radius) < 0.5 * S)


def test_box_against_the_walls_is_closed_on_them(tmp_path):
    """A block on the floor in a corner of the domain: its faces on the walls are on the walls."""
    lower, upper = (0.0, 0.0, 0.0), (0.2, 0.4, 0.1)  # touches x = 0, both y walls and the floor
    m = _ply(tmp_path, surface(_box(lower, upper), S, LOWER, UPPER))
    assert m.is_watertight
    # measured: 0.984 of the block's volume (the free edges are rounded)
    assert m.volume == pytest.approx(0.2 * 0.4 * 0.1, rel=0.03)
    np.testing.assert_allclose(m.bounds, [lower, upper], atol=0.05 * S)


def test_colour_field_is_one_inside_and_half_on_a_face():
    field = colour_field(_box((0.0, 0.0, 0.0), (0.3, 0.4, 0.2)), S, LOWER, UPPER)
    nodes = [field.origin[a] + field.cell[a] * np.arange(field.values.shape[a]) for a in range(3)]
    inside = field.values[np.ix_(nodes[0] < 0.2, nodes[1] < 0.4, nodes[2] < 0.1)]
    np.testing.assert_allclose(inside, 1.0, atol=1e-3)
    # along a line through the free face x = 0.3 (1 from the wall inwards, 0 beyond 2 spacings)
    line = field.values[:, 5, 5]
    assert np.interp(0.3, nodes[0], line) == pytest.approx(LEVEL, abs=0.02)
    assert np.all(line[nodes[0] > 0.3 + 2.5 * S] < 1e-6)


def test_each_material_gets_its_own_surface(tmp_path):
    water, sand = _ball((0.15, 0.2, 0.2), 0.1), _box((0.4, 0.0, 0.0), (0.6, 0.2, 0.1))
    frame = {
        "x": np.concatenate([water, sand]),
        "kind": np.array([WATER] * len(water) + [SAND] * len(sand)),
    }
    meshes = material_surfaces(frame, S, LOWER, UPPER)
    assert set(meshes) == {"water", "sand"}
    assert _ply(tmp_path, meshes["water"]).bounds[1, 0] < 0.3
    assert _ply(tmp_path, meshes["sand"]).volume == pytest.approx(0.2 * 0.2 * 0.1, rel=0.05)


def test_no_particles_or_too_few_make_no_surface():
    assert surface(np.zeros((0, 3)), S, LOWER, UPPER) is None
    assert surface(np.array([[0.3, 0.2, 0.2]]), S, LOWER, UPPER) is None
    frame = {"x": _ball((0.3, 0.2, 0.2), 0.1), "kind": np.full(552, WATER)}
    assert set(material_surfaces(frame, S, LOWER, UPPER)) == {"water"}
