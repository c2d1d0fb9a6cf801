"""Observables of a sand deposit, measured on particle positions (NumPy, no JAX).

Every function takes the positions ``x`` of the sand particles as an array [n, d] (float, metres)
and the initial particle spacing Δx (``spacing``, metres), and treats each particle as a square
cell of side Δx centred on its position: an edge of the deposit lies half a spacing beyond the
outermost particle centre. Lengths come back in metres, angles in degrees.

``main_body`` works in any dimension. The others measure a 2D deposit (or a 2D slice): column 0
is the horizontal coordinate x along the floor, column 1 the height y (gravity along −y), and
the back wall of a column collapse is the plane x = 0.

These are the measures of tests/test_sand_validation.py and docs/validation/make_sand_plots.py
(REFERENCES.md §3–4 of ../shared/validation). They are not differentiable; the gradient test
of tests/test_sand_validation.py measures its runout with a smooth maximum instead.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree


def main_body(x: np.ndarray, spacing: float, link: float = 1.5) -> np.ndarray:
    """The particles of the largest connected piece of the deposit.

    Two particles are linked when their centres are at most ``link · spacing`` apart; the
    function returns the rows of ``x`` [n, d] that belong to the largest connected set of linked
    particles, [m, d] with m <= n, in their original order. This is the deposit without the few
    grains that saltated off it (a grain further than ``link · spacing`` from every other belongs
    to a piece of its own).
    """
    pairs = cKDTree(x).query_pairs(link * spacing, output_type="ndarray")
    n = len(x)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    return x[label == np.bincount(label).argmax()]


def runout(x: np.ndarray, spacing: float) -> float:
    """L∞ [m]: the toe of the deposit, measured from the back wall x = 0.

    The largest x of a particle of ``main_body(x, spacing)``, plus ``spacing / 2`` (the outer edge
    of that particle, as the length L0 of the initial column counts it). ``x``: [n, 2] positions.
    """
    return float(main_body(x, spacing)[:, 0].max() + 0.5 * spacing)


def mean_distance(x: np.ndarray) -> float:
    """The mean distance [m] of the deposit's particles from the back wall x = 0: the x of its
    centroid (particles of equal mass), a runout averaged over the whole deposit. Unlike
    ``runout`` it does not hinge on the few particles at the toe, whose position after a
    cohesionless collapse changes by tenths of L0 with the last bit of the initial state.
    ``x``: [n, 2] positions."""
    return float(np.mean(x[:, 0]))


def top_height(x: np.ndarray, spacing: float) -> float:
    """H∞ [m]: the height of the deposit above the floor y = 0.

    The largest y of a particle of ``main_body(x, spacing)``, plus ``spacing / 2`` (the top edge
    of that particle). ``x``: [n, 2] positions.
    """
    return float(main_body(x, spacing)[:, 1].max() + 0.5 * spacing)


def surface_profile(
    x: np.ndarray, spacing: float, bin_width: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The free-surface height of a 2D deposit, binned along x.

    The bins have width ``bin_width`` (default: ``spacing``) and start at the left edge of the
    leftmost particle, min x − spacing/2; there are as many as it takes to reach the right edge
    of the rightmost particle, max x + spacing/2. A particle falls in the bin holding its centre.
    The height of a bin is the top edge of its highest particle (y + spacing/2), with no
    smoothing; a bin without particles reads 0. Every particle of ``x`` [n, 2] counts (pass
    ``main_body(x, spacing)`` to leave out stray grains).

    Returns (centres [nb], heights [nb]) in metres: the bins' centres along x and their heights.
    """
    w = spacing if bin_width is None else bin_width
    lo = x[:, 0].min() - 0.5 * spacing
    nb = int(math.ceil((x[:, 0].max() + 0.5 * spacing - lo) / w))
    b = np.clip(((x[:, 0] - lo) / w).astype(int), 0, nb - 1)
    h = np.zeros(nb)
    np.maximum.at(h, b, x[:, 1] + 0.5 * spacing)
    return lo + (np.arange(nb) + 0.5) * w, h


def flank_angles(
    x: np.ndarray, spacing: float, axis: float, lo: float = 0.2, hi: float = 0.8
) -> tuple[float, float]:
    """Slope angles [degrees] of the two flanks of a 2D heap centred on x = ``axis``.

    On the main body (``main_body(x, spacing)``), for each side of the axis: the surface profile
    in bins of one spacing (``surface_profile``), measured outward from the axis; a straight
    line fitted by least squares to the bins beyond the axis whose height lies between ``lo``
    and ``hi`` times the heap's height (the highest bin; the defaults take the middle 60 % of
    the flank, REFERENCES.md §4); the angle atan(−slope) of that line. A flank that falls away
    from the axis has a positive angle. ``x``: [n, 2] positions.

    Returns (left, right): the flank at x < axis, the flank at x > axis.
    """
    body = main_body(x, spacing)
    out = []
    for side in (-1.0, 1.0):
        pts = body.copy()
        pts[:, 0] = side * (pts[:, 0] - axis)
        c, h = surface_profile(pts, spacing)
        sel = (c > 0) & (h >= lo * h.max()) & (h <= hi * h.max())
        slope = np.polyfit(c[sel], h[sel], 1)[0]
        out.append(math.degrees(math.atan(-slope)))
    return tuple(out)
