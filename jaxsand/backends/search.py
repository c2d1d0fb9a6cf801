"""Compiled searches for the CPU (Config.backend = "numba"): the neighbor build
(``jaxsand.sph.neighbors.build``) and the search for wall images
(``jaxsand.boundary.images.find_images``), which give the same lists and rows in the same order as
the JAX code. No formulas: the pair loops are ``jaxsand.backends.compiled``'s. With it, the only
module that imports numba."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numba
import numpy as np

from .compiled import _F, _JIT, _LOCK, as3, callback, threads


@numba.njit(parallel=True, **_JIT)
def _build(x, alive, lower, edge, shape, r2_max, k_cap, m_cap):
    """Cell list by a stable counting sort, then every alive pair closer than the search radius
    within the 27 cells around each particle. x [C, 3]; returns (nbr [C, K], max neighbors,
    max cell occupancy)."""
    n = x.shape[0]
    n_cells = shape[0] * shape[1] * shape[2]
    coords = np.empty((n, 3), np.int64)
    cid = np.empty(n, np.int64)
    for i in numba.prange(n):
        c = 0
        for a in range(3):
            k = min(max(int(np.floor((x[i, a] - lower[a]) / edge[a])), 0), shape[a] - 1)
            coords[i, a] = k
            c = c * shape[a] + k
        cid[i] = c if alive[i] else n_cells
    count = np.zeros(n_cells + 1, np.int64)
    for i in range(n):
        count[cid[i]] += 1
    start = np.zeros(n_cells + 1, np.int64)
    for c in range(1, n_cells + 1):
        start[c] = start[c - 1] + count[c - 1]
    fill = start.copy()
    order = np.empty(n, np.int64)
    for i in range(n):  # a stable counting sort: each cell's particles in slot order
        order[fill[cid[i]]] = i
        fill[cid[i]] += 1
    xs = np.empty((n, 3), x.dtype)  # positions in cell order: a cell's candidates are contiguous
    for t in numba.prange(n):
        xs[t] = x[order[t]]
    nbr = np.full((n, k_cap), n, np.int32)
    n_nb = np.zeros(n, np.int64)
    for u in numba.prange(start[n_cells]):  # the alive particles, in cell order
        i = order[u]
        found = 0
        for d0 in range(-1, 2):  # the cells around i, in the order of neighbors.build
            c0 = coords[i, 0] + d0
            for d1 in range(-1, 2):
                c1 = coords[i, 1] + d1
                for d2 in range(-1, 2):
                    c2 = coords[i, 2] + d2
                    if not (0 <= c0 < shape[0] and 0 <= c1 < shape[1] and 0 <= c2 < shape[2]):
                        continue
                    c = (c0 * shape[1] + c1) * shape[2] + c2
                    for t in range(start[c], start[c] + min(count[c], m_cap)):
                        dx0 = xs[u, 0] - xs[t, 0]
                        dx1 = xs[u, 1] - xs[t, 1]
                        dx2 = xs[u, 2] - xs[t, 2]
                        if t != u and dx0 * dx0 + dx1 * dx1 + dx2 * dx2 < r2_max:
                            if found < k_cap:
                                nbr[i, found] = order[t]
                            found += 1
        n_nb[i] = found
    return nbr, n_nb.max(), count[:n_cells].max()


def build(x, alive, cfg):
    """``jaxsand.sph.neighbors.build`` as a compiled loop: (nbr [C, K] int32, max neighbors,
    max occupancy), the same lists in the same order."""
    pad3 = 3 - cfg.dim
    lower = np.array(list(cfg.lower) + [0.0] * pad3, _F)
    edge = (np.array(cfg.upper) - np.array(cfg.lower)) / np.array(cfg.grid_shape)
    edge = np.array(list(edge) + [1.0] * pad3, _F)
    shape = np.array(list(cfg.grid_shape) + [1] * pad3, np.int64)
    r2_max = _F(cfg.search_radius**2)

    def host(x, alive):
        with _LOCK:
            numba.set_num_threads(threads(x.shape[0]))
            nbr, k, m = _build(
                as3(x), np.asarray(alive), lower, edge, shape, r2_max,
                cfg.neighbors.capacity, cfg.neighbors.cell_capacity,
            )  # fmt: skip
        return nbr, np.int32(k), np.int32(m)

    out = (
        jax.ShapeDtypeStruct((x.shape[0], cfg.neighbors.capacity), jnp.int32),
        jax.ShapeDtypeStruct((), jnp.int32),
        jax.ShapeDtypeStruct((), jnp.int32),
    )
    return callback(host, out, x, alive)


@numba.njit(**_JIT)
def _find_images(x, alive, h, lower, upper, sets, rows):
    """One row per (particle, set of faces) with the particle within the largest support of every
    face of the set, in (particle, set) order. x [C, d]; returns (row, flip, wall, needed)."""
    n, dim = x.shape
    reach = _F(0.0)
    for i in range(n):
        if alive[i]:
            reach = max(reach, h[i])
    row = np.full(rows, n, np.int32)
    flip = np.zeros((rows, dim), np.bool_)
    wall = np.zeros((rows, dim), _F)
    near = np.empty(dim, np.bool_)
    nearest = np.empty(dim, _F)
    needed = 0
    for i in range(n):
        if not alive[i]:
            continue
        for a in range(dim):
            d_lo, d_hi = x[i, a] - lower[a], upper[a] - x[i, a]
            nearest[a] = lower[a] if d_lo <= d_hi else upper[a]
            near[a] = min(d_lo, d_hi) < reach
        for s in range(sets.shape[0]):
            wanted = True
            for a in range(dim):
                wanted = wanted and (near[a] or not sets[s, a])
            if not wanted:
                continue
            if needed < rows:
                row[needed] = i
                for a in range(dim):
                    flip[needed, a] = sets[s, a]
                    wall[needed, a] = nearest[a]
            needed += 1
    return row, flip, wall, needed


def find_images(x, alive, h, cfg, sets: np.ndarray):
    """``jaxsand.boundary.images.find_images`` as a compiled loop: the same rows in the same
    order, (row [M], flip [M, d], wall [M, d], needed []); ``sets`` from ``face_sets``."""
    lower, upper = np.asarray(cfg.lower, _F), np.asarray(cfg.upper, _F)
    rows = cfg.image_rows

    def host(x, alive, h):
        with _LOCK:
            row, flip, wall, needed = _find_images(
                np.asarray(x), np.asarray(alive), np.asarray(h), lower, upper, sets, rows
            )
        return row, flip, wall, np.int32(needed)

    out = (
        jax.ShapeDtypeStruct((rows,), jnp.int32),
        jax.ShapeDtypeStruct((rows, cfg.dim), jnp.bool_),
        jax.ShapeDtypeStruct((rows, cfg.dim), x.dtype),
        jax.ShapeDtypeStruct((), jnp.int32),
    )
    return callback(host, out, x, alive, h)
