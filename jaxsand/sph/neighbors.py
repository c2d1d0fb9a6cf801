"""Neighbor search: a cell list sorted by cell, fixed capacity, overflow detection, Verlet skin.

The search radius is the largest particle support plus a skin. Lists are rebuilt only once a
particle has moved more than half the skin since the last build, so a list stays exact (it holds
every pair closer than the support) between rebuilds. Sizes are static: K neighbor slots per
particle and ``cell_capacity`` particles per cell. When either is too small the build reports the
size it needed, and the step turns that into a flag the host reads.
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import backends
from ..backends import search
from ..core.context import Context, stage
from ..core.diagnostics import MAX, OR, SUM, new_flag, set_if
from ..core.errors import needed
from ..core.params import Config
from ..core.state import State
from ..core.sweep import shared_over_sweep

_BLOCK = 2048  # particles per block of the candidate test (bounds the memory of a rebuild)


class NeighborList(NamedTuple):
    """The neighbor list of a state, kept apart from it.

    nbr    [C, K] int32, neighbor slot indices, C where a slot of the list is empty
    x_ref  [C, d] positions when the list was built (Verlet skin test)
    """

    nbr: jnp.ndarray
    x_ref: jnp.ndarray


def empty_list(capacity: int, dim: int, neighbor_capacity: int) -> NeighborList:
    """A list with every slot empty (to be built before a step reads it)."""
    return NeighborList(
        nbr=jnp.full((capacity, neighbor_capacity), capacity, jnp.int32),
        x_ref=jnp.zeros((capacity, dim), jnp.float32),
    )


class NeighborBuild(NamedTuple):
    """A rebuilt list and the sizes it needed.

    nbr            [C, K] int32, neighbor slots, C in empty list slots
    max_neighbors  []     the largest number of neighbors of one particle
    max_occupancy  []     the largest number of particles in one cell
    """

    nbr: jnp.ndarray
    max_neighbors: jnp.ndarray
    max_occupancy: jnp.ndarray


def _cell_edges(cfg: Config) -> np.ndarray:
    shape = np.array(cfg.grid_shape)
    return (np.array(cfg.upper) - np.array(cfg.lower)) / shape


def cell_coords(x: jnp.ndarray, cfg: Config) -> jnp.ndarray:
    """[C, d] int32 cell coordinates of positions x [C, d] (clipped into the grid)."""
    edge = jnp.asarray(_cell_edges(cfg), x.dtype)
    c = jnp.floor((x - jnp.asarray(cfg.lower, x.dtype)) / edge).astype(jnp.int32)
    return jnp.clip(c, 0, jnp.asarray(cfg.grid_shape, jnp.int32) - 1)


def _ravel(c: jnp.ndarray, shape: tuple[int, ...]) -> jnp.ndarray:
    idx = c[..., 0]
    for a in range(1, len(shape)):
        idx = idx * shape[a] + c[..., a]
    return idx


def build(x: jnp.ndarray, alive: jnp.ndarray, cfg: Config) -> NeighborBuild:
    """Neighbor lists of the alive particles: every alive j != i with |x_i − x_j| < search radius.

    x [C, d], alive [C] bool. Free slots get empty lists and appear in no list. The compiled
    search of ``jaxsand.backends`` gives the same lists in the same order.
    """
    x = jax.lax.stop_gradient(x)
    if backends.runs_compiled(cfg, x):
        return NeighborBuild(*search.build(x, alive, cfg))
    c_cap, k_cap, m_cap = x.shape[0], cfg.neighbors.capacity, cfg.neighbors.cell_capacity
    shape = cfg.grid_shape
    n_cells = int(np.prod(shape))
    coords = cell_coords(x, cfg)
    cid = jnp.where(alive, _ravel(coords, shape), n_cells)
    order = jnp.argsort(cid)
    start = jnp.searchsorted(cid[order], jnp.arange(n_cells + 1), side="left")
    count = start[1:] - start[:-1]
    offsets = jnp.asarray(list(itertools.product((-1, 0, 1), repeat=cfg.dim)), jnp.int32)
    r2_max = cfg.search_radius**2
    grid = jnp.asarray(shape, jnp.int32)

    x_sorted = x[order]  # candidates are read from contiguous runs of this copy

    def block(i_blk):
        ci = coords[i_blk]  # [B, d]
        nc = ci[:, None, :] + offsets[None, :, :]  # [B, 3^d, d]
        inside = jnp.all((nc >= 0) & (nc < grid), axis=-1)
        ncid = jnp.where(inside, _ravel(jnp.clip(nc, 0, grid - 1), shape), n_cells)
        first = start[ncid]  # [B, 3^d]; cell n_cells (none) starts at the end
        cnt = jnp.where(inside, count[jnp.minimum(ncid, n_cells - 1)], 0)
        m = jnp.arange(m_cap)
        pos = jnp.clip(first[:, :, None] + m[None, None, :], 0, c_cap - 1).reshape(len(i_blk), -1)
        ok = (m[None, None, :] < jnp.minimum(cnt, m_cap)[:, :, None]).reshape(pos.shape)
        dx = x_sorted[pos] - x[i_blk][:, None, :]
        r2 = jnp.sum(dx * dx, axis=-1)
        cand = order[pos]
        ok = ok & (r2 < r2_max) & (cand != i_blk[:, None]) & alive[i_blk][:, None]
        rank = jnp.cumsum(ok, axis=1) - 1
        n_nb = rank[:, -1] + 1
        rows = jnp.broadcast_to(jnp.arange(i_blk.shape[0])[:, None], cand.shape)
        cols = jnp.where(ok & (rank < k_cap), rank, k_cap)
        out = jnp.full((i_blk.shape[0], k_cap), c_cap, jnp.int32)
        out = out.at[rows, cols].set(cand.astype(jnp.int32), mode="drop")
        return out, n_nb

    n_blk = -(-c_cap // _BLOCK)
    padded = jnp.arange(n_blk * _BLOCK)
    ids = jnp.minimum(padded, c_cap - 1).reshape(n_blk, _BLOCK)
    if n_blk == 1:
        nbr, n_nb = block(jnp.arange(c_cap))
    else:
        nbr, n_nb = jax.lax.map(block, ids)
        nbr, n_nb = nbr.reshape(-1, k_cap)[:c_cap], n_nb.reshape(-1)[:c_cap]
    return NeighborBuild(
        nbr=nbr,
        max_neighbors=jnp.max(n_nb).astype(jnp.int32),
        max_occupancy=jnp.max(count[:n_cells]).astype(jnp.int32),
    )


def moved_past_skin(x: jnp.ndarray, x_ref: jnp.ndarray, alive: jnp.ndarray, cfg: Config):
    """[] bool: some alive particle moved more than half the skin since the last build."""
    d2 = jnp.sum((x - x_ref) ** 2, axis=-1)
    return jnp.any(alive & (d2 > (0.5 * cfg.neighbors.skin) ** 2))


class NeighborReport(NamedTuple):
    """The neighbor stage's diagnostics: flags; max_neighbors and max_occupancy, the most
    neighbors of one particle and particles of one cell a rebuild needed; rebuilds."""

    flags: jnp.ndarray
    max_neighbors: jnp.ndarray
    max_occupancy: jnp.ndarray
    rebuilds: jnp.ndarray

    REDUCE = {"flags": OR, "max_neighbors": MAX, "max_occupancy": MAX, "rebuilds": SUM}


def _overflow(problem: str, key: str, field: str):
    def message(diag, cfg):
        need = needed(getattr(diag["neighbors"], field))
        have = getattr(cfg.neighbors, key)
        return (f"{problem.format(need)} but neighbors.{key} is {have}; raise [neighbors] {key} "
                f"to at least {need}")  # fmt: skip

    return message


NEIGHBOR_OVERFLOW = new_flag(
    "neighbor overflow",
    _overflow("neighbor list overflow: a particle has {} neighbors", "capacity", "max_neighbors"),
)
CELL_OVERFLOW = new_flag(
    "cell overflow",
    _overflow("search cell overflow: a cell holds {} particles", "cell_capacity", "max_occupancy"),
)


def refresh(state: State, nbrs: NeighborList, cfg: Config, force: bool = False):
    """Rebuild the list when a particle left half the skin (or when forced; in a vmapped batch of
    runs, when a particle of any run did: ``shared_over_sweep``); returns (NeighborList,
    NeighborReport)."""

    def rebuild(_):
        b = build(state.x, state.alive, cfg)
        return NeighborList(b.nbr, state.x), b.max_neighbors, b.max_occupancy

    def keep(_):
        return nbrs, jnp.int32(0), jnp.int32(0)

    if force:
        moved = jnp.bool_(True)
        nbrs, need_k, need_m = rebuild(None)
    else:
        moved = shared_over_sweep(moved_past_skin(state.x, nbrs.x_ref, state.alive, cfg))
        nbrs, need_k, need_m = jax.lax.cond(moved, rebuild, keep, None)
    flags = set_if(need_k > cfg.neighbors.capacity, NEIGHBOR_OVERFLOW) | set_if(
        need_m > cfg.neighbors.cell_capacity, CELL_OVERFLOW
    )
    return nbrs, NeighborReport(flags, need_k, need_m, moved.astype(jnp.int32))


@stage("neighbors")
def neighbors_stage(ctx: Context):
    """The neighbor list, rebuilt when a particle left half the skin (``refresh``)."""
    nbrs, report = refresh(ctx.state, ctx.nbrs, ctx.cfg)
    return ctx._replace(nbrs=nbrs), report
