"""fitting.observables on synthetic deposits whose answers are known by construction: blocks of
square cells on a lattice (runout, height, main body), a staircase (surface profile) and
triangular heaps of given flank slopes (flank angles)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import lattice

from fitting.observables import (
    flank_angles,
    main_body,
    mean_distance,
    runout,
    surface_profile,
    top_height,
)

DX = 0.01


def block(nx: int, ny: int, dx: float = DX, x0: float = 0.0, y0: float = 0.0) -> np.ndarray:
    """Centres [nx·ny, 2] of an nx × ny block of square cells of side dx whose lower left corner
    is (x0, y0): it spans [x0, x0 + nx·dx] × [y0, y0 + ny·dx]."""
    return lattice((nx, ny), dx, origin=np.array([x0, y0]), centred=True)


def heap(left: float, right: float, height: float, dx: float, axis: float) -> np.ndarray:
    """Centres of the lattice cells (side dx, columns symmetric about x = axis) under a triangle
    of the given height whose flanks fall at ``left`` and ``right`` degrees from the apex
    (axis, height) to the floor."""
    half = height / math.tan(math.radians(min(left, right))) + dx
    n = int(math.ceil(half / dx))
    xc = axis + (np.arange(-n, n) + 0.5) * dx
    yc = (np.arange(int(math.ceil(height / dx))) + 0.5) * dx
    x, y = (a.ravel() for a in np.meshgrid(xc, yc, indexing="ij"))
    slope = np.where(x < axis, math.tan(math.radians(left)), math.tan(math.radians(right)))
    keep = y <= height - np.abs(x - axis) * slope
    return np.stack([x[keep], y[keep]], axis=-1)


# ---------------------------------------------------------------------------------------------
# main_body
# ---------------------------------------------------------------------------------------------


def test_main_body_drops_a_distant_isolated_particle():
    x = block(20, 10)
    stray = np.array([[0.8, 0.005]])
    body = main_body(np.vstack([x, stray]), DX)
    np.testing.assert_array_equal(body, x)  # the block, in its order, without the stray grain


@pytest.mark.parametrize("gap,kept", [(1.4, True), (1.6, False)])
def test_main_body_links_particles_closer_than_one_and_a_half_spacings(gap, kept):
    x = block(20, 10)
    grain = np.array([[x[:, 0].max() + gap * DX, 0.5 * DX]])  # beside the toe, on the floor
    body = main_body(np.vstack([x, grain]), DX)
    assert len(body) == len(x) + kept
    assert (grain[0, 0] in body[:, 0]) == kept


def test_main_body_is_the_largest_of_two_pieces():
    small, large = block(5, 5), block(8, 8, x0=0.5)
    body = main_body(np.vstack([small, large]), DX)
    np.testing.assert_array_equal(body, large)
    body = main_body(np.vstack([large[:20], small]), DX)  # 20 particles first, then 25
    np.testing.assert_array_equal(body, small)


def test_main_body_in_three_dimensions():
    x = lattice((6, 5, 4), DX, centred=True)
    body = main_body(np.vstack([x, [[1.0, 1.0, 1.0]]]), DX)
    np.testing.assert_array_equal(body, x)


# ---------------------------------------------------------------------------------------------
# runout and top_height
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("nx,ny,dx", [(20, 10, 0.01), (7, 13, 0.005)])
def test_runout_and_top_height_of_a_rectangle(nx, ny, dx):
    """A block of nx × ny cells against the wall x = 0 on the floor y = 0: its toe is at nx·dx
    and its top at ny·dx (the outer edges of the cells, not their centres)."""
    x = block(nx, ny, dx)
    assert runout(x, dx) == pytest.approx(nx * dx, rel=1e-12)
    assert top_height(x, dx) == pytest.approx(ny * dx, rel=1e-12)


def test_runout_and_top_height_ignore_grains_off_the_main_body():
    x = block(20, 10)
    strays = np.array([[0.9, 0.005], [0.1, 0.5], [0.6, 0.3]])  # far ahead, far above
    x = np.vstack([x, strays])
    assert runout(x, DX) == pytest.approx(0.2, rel=1e-12)
    assert top_height(x, DX) == pytest.approx(0.1, rel=1e-12)


def test_runout_follows_a_toe_connected_to_the_body():
    x = np.vstack([block(20, 10), block(5, 1, x0=0.2)])  # a one-layer sheet ahead of the block
    assert runout(x, DX) == pytest.approx(0.25, rel=1e-12)
    assert top_height(x, DX) == pytest.approx(0.1, rel=1e-12)


# ---------------------------------------------------------------------------------------------
# surface_profile
# ---------------------------------------------------------------------------------------------


def staircase(cells, x0=0.0, dx=DX):
    """Columns of cells[i] cells each, from the floor up, side by side; the first at x0."""
    return np.vstack([block(1, n, dx, x0=x0 + i * dx) for i, n in enumerate(cells) if n > 0])


def test_mean_distance_of_a_rectangle_and_of_a_shifted_one():
    """A block spanning [0, 0.2] has its centroid at 0.1; moving a quarter of it out to the toe
    moves the centroid by a quarter of the shift."""
    x = block(20, 10)
    assert mean_distance(x) == pytest.approx(0.1, abs=1e-12)
    moved = x.copy()
    toe = x[:, 0] > 0.15
    moved[toe, 0] += 0.1
    assert mean_distance(moved) == pytest.approx(0.1 + 0.25 * 0.1, abs=1e-12)


def test_surface_profile_of_a_staircase():
    cells = [3, 5, 1, 0, 4, 2]  # the fourth column is empty
    x0 = 0.3
    centres, heights = surface_profile(staircase(cells, x0), DX)
    np.testing.assert_allclose(centres, x0 + (np.arange(len(cells)) + 0.5) * DX, atol=1e-12)
    np.testing.assert_allclose(heights, np.array(cells) * DX, atol=1e-12)  # empty column: 0


def test_surface_profile_with_wider_bins_takes_the_highest_particle():
    cells = [3, 5, 1, 0, 4, 2]
    centres, heights = surface_profile(staircase(cells), DX, bin_width=2 * DX)
    np.testing.assert_allclose(centres, [DX, 3 * DX, 5 * DX], atol=1e-12)
    np.testing.assert_allclose(heights, [5 * DX, 1 * DX, 4 * DX], atol=1e-12)


def test_surface_profile_counts_every_particle():
    x = np.vstack([staircase([2, 2]), [[0.015, 0.2]]])  # a grain high above the second column
    _, heights = surface_profile(x, DX)
    np.testing.assert_allclose(heights, [2 * DX, 0.2 + 0.5 * DX], atol=1e-12)


# ---------------------------------------------------------------------------------------------
# flank_angles
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("left,right", [(30.0, 30.0), (25.0, 35.0), (40.0, 20.0)])
def test_flank_angles_of_a_triangular_heap(left, right):
    """A lattice heap 50 cells high whose flanks fall at known angles: each within a degree, the
    left one on the left (x < axis)."""
    dx, axis = 0.002, 0.5
    x = heap(left, right, 0.1, dx, axis)
    got = flank_angles(x, dx, axis)
    assert abs(got[0] - left) < 1.0 and abs(got[1] - right) < 1.0, got


def test_flank_angles_ignore_grains_off_the_heap():
    """Grains far from the heap, at half its height beside it and above its crest, would enter
    the fit or raise the height it is taken at: the main body leaves them out."""
    dx, axis = 0.002, 0.5
    x = heap(30.0, 30.0, 0.1, dx, axis)
    base = flank_angles(x, dx, axis)
    strays = np.array([[0.1, 0.05], [0.9, 0.05], [0.5, 0.3]])
    assert flank_angles(np.vstack([x, strays]), dx, axis) == pytest.approx(base, abs=1e-12)


def test_flank_angles_fit_the_middle_of_the_flank_only():
    """A one-layer apron of 100 cells on each side of a 30° heap (the toe of a deposit that ran
    out) lies below 20 % of the height: it does not enter the fit. Fitted with the apron
    (lo = 0), the same flanks read far shallower."""
    dx, axis = 0.002, 0.5
    x = heap(30.0, 30.0, 0.1, dx, axis)
    half = x[:, 0].max() - axis + 0.5 * dx  # the heap's half width, to the cells' edges
    apron = np.vstack(
        [block(100, 1, dx, x0=axis + half), block(100, 1, dx, x0=axis - half - 100 * dx)]
    )
    x = np.vstack([x, apron])
    got = flank_angles(x, dx, axis)
    assert abs(got[0] - 30.0) < 1.0 and abs(got[1] - 30.0) < 1.0, got
    shallow = flank_angles(x, dx, axis, lo=0.0)
    assert max(shallow) < 25.0, shallow
