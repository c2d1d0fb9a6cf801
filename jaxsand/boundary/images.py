"""Domain walls made of mirror images of the fluid: which images a step needs.

Every particle i closer than one support to a face sees, behind the face, the mirror images of
its own neighbors and of itself: the reflection R x_j across that face, and across two (three)
faces at once near an edge (a corner). The images take part in the SPH sums of i as if the
material went on behind the wall, mirrored (the ghost particles of Colagrossi & Landrini 2003):
the density of eq. (6) and the pressure force of eq. (4) (``jaxsand.boundary.walls``). An image
j' can only be within the support of i if j is (each reflected coordinate is farther from i than
the original), so the neighbor list of i holds every image i needs; ``find_images`` lists the
(particle, set of faces) rows, and ``jaxsand.sph.pairs.image_sum`` sums a term over them.
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import backends
from ..backends import search
from ..core.params import Config
from ..sph.pairs import pad


class Images(NamedTuple):
    """The wall images of one step, one row per (particle, set of faces) with the particle within
    the largest support of each face in the set; M = Config.image_rows rows.

    row     [M]     int32, the particle (C on unused rows)
    flip    [M, d]  bool, the axes reflected (the nearest face of each)
    wall    [M, d]  the coordinate of the nearest face on each axis
    needed  []      int32, the rows this step needed (> M is an overflow)
    """

    row: jnp.ndarray
    flip: jnp.ndarray
    wall: jnp.ndarray
    needed: jnp.ndarray


def face_sets(dim: int) -> np.ndarray:
    """[S, d] bool: the non-empty sets of axes reflected at once (S = 3 in 2D, 7 in 3D)."""
    sets = [s for s in itertools.product((False, True), repeat=dim) if any(s)]
    return np.array(sets, dtype=bool)


def find_images(x: jnp.ndarray, alive: jnp.ndarray, h: jnp.ndarray, cfg: Config) -> Images:
    """The image rows of particles at x [C, d] (alive [C], supports h [C]), in (particle, set)
    order; the compiled search under the "numba" backend gives the same rows."""
    x = jax.lax.stop_gradient(x)
    h = jax.lax.stop_gradient(h)
    if backends.runs_compiled(cfg, x):
        return Images(*search.find_images(x, alive, h, cfg, face_sets(cfg.dim)))
    c = x.shape[0]
    lo = jnp.asarray(cfg.lower, x.dtype)
    hi = jnp.asarray(cfg.upper, x.dtype)
    d_lo, d_hi = x - lo, hi - x
    wall = jnp.where(d_lo <= d_hi, lo, hi)  # [C, d] the nearest face on each axis
    reach = jnp.max(jnp.where(alive, h, 0.0))
    near = (jnp.minimum(d_lo, d_hi) < reach) & alive[:, None]  # [C, d]
    sets = face_sets(cfg.dim)
    wanted = jnp.all(jnp.where(sets[None], near[:, None, :], True), axis=-1)  # [C, S]
    flat = wanted.reshape(-1)
    n_sets = sets.shape[0]
    (sel,) = jnp.nonzero(flat, size=cfg.image_rows, fill_value=c * n_sets)
    row = (sel // n_sets).astype(jnp.int32)
    used = row < c
    flip = jnp.asarray(sets)[sel % n_sets] & used[:, None]
    return Images(
        row=row,
        flip=flip,
        wall=pad(wall, 0.0)[row],
        needed=jnp.sum(flat).astype(jnp.int32),
    )
