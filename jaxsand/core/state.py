"""State pytree over fixed-capacity padded particle arrays, and the free pool.

Every leaf has leading size C (the capacity). A slot is alive or free by its ``kind``:
0 = free, 1 = water, 2 = sand. Merged or absorbed particles are released to the free pool
(kind 0, fields zeroed); split or emitted particles take free slots through ``allocate``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

FREE, WATER, SAND = 0, 1, 2


class State(NamedTuple):
    """Particle arrays, C slots.

    x           [C, d]  position [m]
    v           [C, d]  velocity [m/s]
    kind        [C]     0 free, 1 water, 2 sand (int32)
    mass        [C]     particle mass [kg]
    rho         [C]     density from the last summation [kg/m³]
    h           [C]     kernel support radius [m]
    absorbed    [C]     water mass held in a sand particle [kg]
    saturation  [C]     pore saturation of a sand particle, in [0, 1]
    stress      [C, 3, 3]  Cauchy stress of a sand particle under the elastoplastic law [Pa],
                        tension positive; in 2D (plane strain) the in-plane block and σ_zz

    The neighbor list is kept apart (``jaxsand.sph.neighbors.NeighborList``).
    """

    x: jnp.ndarray
    v: jnp.ndarray
    kind: jnp.ndarray
    mass: jnp.ndarray
    rho: jnp.ndarray
    h: jnp.ndarray
    absorbed: jnp.ndarray
    saturation: jnp.ndarray
    stress: jnp.ndarray

    @property
    def capacity(self) -> int:
        return self.kind.shape[0]

    @property
    def alive(self) -> jnp.ndarray:
        """[C] bool, the slots that hold a particle."""
        return self.kind != FREE


class Frame(NamedTuple):
    """What a rollout saves of a State: the fields of the output contract, C slots each.

    x [C, d], v [C, d], kind [C], mass [C], absorbed [C], saturation [C] (as in State).
    """

    x: jnp.ndarray
    v: jnp.ndarray
    kind: jnp.ndarray
    mass: jnp.ndarray
    absorbed: jnp.ndarray
    saturation: jnp.ndarray


def frame_of(state: State) -> Frame:
    """The Frame projection of ``state``."""
    return Frame(*[getattr(state, f) for f in Frame._fields])


def empty_state(capacity: int, dim: int) -> State:
    """A state whose every slot is free."""
    c = capacity
    zf = jnp.zeros((c,), jnp.float32)
    return State(
        x=jnp.zeros((c, dim), jnp.float32),
        v=jnp.zeros((c, dim), jnp.float32),
        kind=jnp.zeros((c,), jnp.int32),
        mass=zf,
        rho=zf,
        h=zf,
        absorbed=zf,
        saturation=zf,
        stress=jnp.zeros((c, 3, 3), jnp.float32),
    )


def release(state: State, mask: jnp.ndarray) -> State:
    """Return the slots where ``mask`` [C] is true to the free pool: kind 0, fields zeroed."""

    def clear(leaf):
        m = mask.reshape(mask.shape + (1,) * (leaf.ndim - 1))
        return jnp.where(m, jnp.zeros_like(leaf), leaf)

    return State(*[clear(leaf) for leaf in state])


class Allocation(NamedTuple):
    """The outcome of ``allocate``.

    parent     [M]  the requesting slot of each grant (C where none)
    slot       [M]  the free slot granted (C where none: writes there are dropped)
    granted    [M]  bool
    exhausted  []   bool, some request found no free slot or exceeded the static maximum M
    """

    parent: jnp.ndarray
    slot: jnp.ndarray
    granted: jnp.ndarray
    exhausted: jnp.ndarray


def allocate(state: State, request: jnp.ndarray, max_new: int) -> Allocation:
    """Grant free slots to the requesting slots ``request`` [C] bool, at most ``max_new`` (static).

    Pure and jit-safe: requests are served in slot order, and a request that finds no slot gets the
    out-of-range index C, so a write ``leaf.at[slot].set(..., mode="drop")`` never lands out of
    bounds. ``exhausted`` records that the pool (or the per-call maximum) ran dry.
    """
    c = state.capacity
    free = state.kind == FREE
    parent = jnp.nonzero(request, size=max_new, fill_value=c)[0]
    slot = jnp.nonzero(free, size=max_new, fill_value=c)[0]
    n_req = jnp.sum(request)
    n_ok = jnp.minimum(jnp.minimum(n_req, jnp.sum(free)), max_new)
    granted = jnp.arange(max_new) < n_ok
    return Allocation(
        parent=jnp.where(granted, parent, c),
        slot=jnp.where(granted, slot, c),
        granted=granted,
        exhausted=n_req > n_ok,
    )


def place(state: State, slots: jnp.ndarray, **fields: jnp.ndarray) -> State:
    """Write ``fields`` (each [M, ...]) into ``slots`` [M]; slot C is dropped, never written."""
    updates = {k: getattr(state, k).at[slots].set(val, mode="drop") for k, val in fields.items()}
    return state._replace(**updates)


def count_alive(state: State) -> jnp.ndarray:
    """[] int32, the number of alive slots."""
    return jnp.sum(state.alive).astype(jnp.int32)
