"""Rigid clusters: connected components of rigid sand particles (thesis section 3.3)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ...core.formula import F, formula
from ...core.params import Config
from ...core.state import SAND, State
from ...sph.pairs import FAR, pad


@formula
def cluster_edge(r2, h_i, h_j):
    """Thesis 3.3: two rigid particles belong to one cluster where they are "neighboring
    particles and within a support range", r² < h̄², h̄ = (h_i + h_j)/2."""
    hbar = F(0.5) * (h_i + h_j)
    return r2 < hbar * hbar


class Clusters(NamedTuple):
    """Rigid clusters.

    labels  [C] int32, the smallest slot index of the particle's cluster for rigid sand particles,
            C (the empty marker) for every other slot
    count   []  int32, number of clusters
    rounds  []  int32, propagation rounds the while_loop took (converged when < capacity + 1)
    """

    labels: jnp.ndarray
    count: jnp.ndarray
    rounds: jnp.ndarray


def cluster_edges(state: State, nbr, rigid: jnp.ndarray, cfg: Config) -> jnp.ndarray:
    """[C, K] bool: list slot k of particle i (nbr [C, K]) joins two rigid sand particles
    (``cluster_edge``)."""
    c = state.capacity
    x = jax.lax.stop_gradient(state.x)
    h = jax.lax.stop_gradient(state.h)
    ok = jnp.concatenate([rigid & (state.kind == SAND), jnp.zeros((1,), bool)])
    x_pad, h_pad = pad(x, FAR), pad(h, 1.0)

    def column(_, col):
        dx = x - x_pad[col]
        near = cluster_edge(jnp.sum(dx * dx, axis=-1), h, h_pad[col])
        return None, near & ok[:c] & ok[col] & (col < c)

    _, cols = jax.lax.scan(column, None, nbr.T)
    return cols.T


def rigid_clusters(state: State, nbr, rigid: jnp.ndarray, cfg: Config) -> Clusters:
    """Connected components of the rigid sand particles (the thesis's breadth-first search).

    Min-label propagation over the neighbor list until nothing changes (lax.while_loop), each round:
    pull (l_i ← min(l_i, min_j l_j) over edges), push (l_j ← min(l_j, l_i), so an asymmetric list
    from an overflowed neighbor list still counts as undirected), hook (l[l_i] ← min(l[l_i], l_i),
    which moves the component's root) and two pointer jumps l ← l[l]. Every label is at all times
    a slot of the same component and never above the slot's own index, so the fixed point is the
    smallest index of each component; hooking and jumping only lower labels faster than plain
    propagation, so at most (diameter + 1) <= C rounds are needed and in practice O(log C).
    Inputs are stop_gradient'ed. nbr [C, K], rigid [C] bool -> Clusters (labels [C]: C on
    non-rigid slots).
    """
    c = state.capacity
    rigid = jax.lax.stop_gradient(rigid) & (state.kind == SAND)
    edges = cluster_edges(state, nbr, rigid, cfg)
    nbr_e = jnp.where(edges, nbr, c)  # [C, K], C where no edge
    idx = jnp.arange(c, dtype=jnp.int32)
    lab0 = jnp.concatenate([jnp.where(rigid, idx, c), jnp.array([c], jnp.int32)])  # [C + 1]

    def body(carry):
        lab, _, it = carry
        pulled = jnp.minimum(lab[:c], jnp.min(lab[nbr_e], axis=1))
        new = jnp.concatenate([pulled, jnp.array([c], jnp.int32)])
        new = new.at[lab[:c]].min(pulled)  # hook: the old root takes the new label
        new = new.at[nbr_e].min(jnp.where(edges, pulled[:, None], c))  # push along edges
        new = new.at[c].set(c)
        new = new[new]
        new = new[new]
        return new, jnp.any(new != lab), it + 1

    def cond(carry):
        return carry[1] & (carry[2] < c + 1)

    lab, _, rounds = jax.lax.while_loop(cond, body, (lab0, jnp.bool_(True), jnp.int32(0)))
    labels = lab[:c]
    count = jnp.sum(rigid & (labels == idx)).astype(jnp.int32)
    return Clusters(labels=labels, count=count, rounds=rounds)
