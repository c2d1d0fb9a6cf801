"""The elastoplastic sand law (SandConfig.model = "elastoplastic", MODEL.md 3.3b) through the full
step, against the external references of REFERENCES.md, on the scenes of
tests/test_sand_validation.py:

  §3 granular column collapse (Lube et al. 2005; Lajeunesse et al. 2005),
  §4 a slope stands below the friction angle and fails above it (infinite-slope Mohr–Coulomb),
  §5 the vertical cut: Rankine / Culmann's critical height H_c separates standing and failing,
  and at rest: a bed, and a deposit once its collapse has stopped, do not creep.

Measured figures and plots: docs/validation/sand.md.
"""

from __future__ import annotations

import functools
import math

import jax.numpy as jnp
import numpy as np
from test_sand_validation import (
    advance,
    sand_positions,
    sand_scene,
    start,
    vertical_cut,
)

from fitting.observables import mean_distance, runout, top_height
from jaxsand.core.state import SAND, release

PLASTIC = "elastoplastic"


@functools.cache
def collapse(friction_angle: float, n_across: int = 20, durations=(1.0,)):
    """The a = 0.5 column of ``test_sand_validation.column_collapse`` under this law: the sand
    positions at each of the (increasing) ``durations``, and the spacing."""
    l0 = 0.2
    h0, dx = 0.5 * l0, l0 / n_across
    scene = sand_scene(
        (l0 * 3.0, 1.25 * h0), dx, [((0.0, 0.0), (l0, h0))], friction_angle, model=PLASTIC
    )
    state, nbrs, params = start(scene)
    out, t = [], 0.0
    for d in durations:
        state, nbrs = advance(state, nbrs, params, scene.cfg, d - t)
        out.append(sand_positions(state))
        t = d
    return out, dx


def test_collapse_runout_height_friction_and_rest():
    """a = 0.5 at 20 across: (L∞ − L0)/L0 within [0.85·1.2a, 1.15·1.8a] and H∞ = H0 within 10 %
    at φ = 30°; the deposit's mean distance from the back wall and its toe fall at each step of
    φ from 25° to 35°; once stopped (1 s), the deposit creeps by at most 0.1 spacing over the next
    second (99 % of its particles; the largest displacement is reported)."""
    l0 = 0.2
    runs = {phi: collapse(phi) for phi in (25.0, 35.0)}
    runs[30.0] = collapse(30.0, durations=(1.0, 2.0))
    (x30, x30_later), dx = runs[30.0]
    rel_runout = (runout(x30, dx) - l0) / l0
    assert 0.85 * 1.2 * 0.5 <= rel_runout <= 1.15 * 1.8 * 0.5, rel_runout
    assert abs(top_height(x30, dx) / (0.5 * l0) - 1.0) <= 0.10, top_height(x30, dx)
    means = [mean_distance(runs[phi][0][0]) for phi in (25.0, 30.0, 35.0)]
    assert means[0] > means[1] > means[2], means
    toes = [runout(runs[phi][0][0], dx) for phi in (25.0, 30.0, 35.0)]
    assert toes[0] > toes[1] > toes[2], toes
    moved = np.linalg.norm(x30_later - x30, axis=1) / dx
    assert np.percentile(moved, 99) <= 0.1, (np.percentile(moved, 99), moved.max())


def test_cut_critical_height_separates_standing_and_failing():
    """A vertical cut of 0.9 H_c stands for 0.6 s (no face particle moves a spacing); one of
    1.2 H_c fails within 0.5 s (its face moves by more than 5 spacings). φ = 30°, H_c = 20
    layers."""
    standing, _, _, _, _ = vertical_cut(30.0, 0.9, 0.6, model=PLASTIC)
    failing, _, _, _, _ = vertical_cut(30.0, 1.2, 0.5, model=PLASTIC)
    assert standing <= 1.0, standing
    assert failing > 5.0, failing


@functools.cache
def slope(friction_angle: float, beta: float, duration: float = 0.6):
    """A plateau of sand 12 layers high against the left wall whose right side is a plane slope
    of angle ``beta`` [degrees] down to the floor. Returns the largest displacement of a particle
    of the slope's surface layer, in spacings, over ``duration``."""
    dx, layers = 0.005, 12
    height = layers * dx
    run = height / math.tan(math.radians(beta))
    plateau = 0.03
    width = plateau + run
    scene = sand_scene(
        (width + 0.1, 1.3 * height),
        dx,
        [((0.0, 0.0), (round(width / dx) * dx, height))],
        friction_angle=friction_angle,
        model=PLASTIC,
    )
    x = np.asarray(scene.state.x)
    surface = height - (x[:, 0] - plateau) * math.tan(math.radians(beta))
    outside = (np.asarray(scene.state.kind) == SAND) & (x[:, 1] > surface)
    state0 = release(scene.state, jnp.asarray(outside))
    near = (np.asarray(state0.kind) == SAND) & (x[:, 1] > surface - 1.5 * dx) & ~outside
    near &= x[:, 0] > plateau
    state, nbrs, params = start(scene._replace(state=state0))
    x0 = np.asarray(state.x, np.float64)
    state, _ = advance(state, nbrs, params, scene.cfg, duration)
    disp = np.linalg.norm(np.asarray(state.x, np.float64) - x0, axis=1) / dx
    return float(disp[near].max())


def test_slope_stands_below_friction_angle_and_fails_above():
    """φ = 30°: a 27° slope stands (its surface moves less than a spacing in 0.6 s); a 33° slope
    fails (its surface moves by more than 3 spacings): the angle of repose within ±3° of φ."""
    assert slope(30.0, 27.0) <= 1.0, slope(30.0, 27.0)
    assert slope(30.0, 33.0) > 3.0, slope(30.0, 33.0)


def test_bed_does_not_creep():
    """A bed at rest from its geostatic start moves by at most 0.1 spacing over 2 s."""
    dx = 0.005
    width, depth = 24 * dx, 8 * dx
    scene = sand_scene((width, 2.0 * depth), dx, [((0.0, 0.0), (width, depth))], model=PLASTIC)
    state, nbrs, params = start(scene)
    x_init = sand_positions(state)
    state, _ = advance(state, nbrs, params, scene.cfg, 2.0, chunk=0.25)
    assert np.linalg.norm(sand_positions(state) - x_init, axis=1).max() <= 0.1 * dx
