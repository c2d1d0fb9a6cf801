"""Set-up shared by the unit tests: points on a lattice, a state holding given particles, and the
Config of a box with one corner at the origin."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxsand.core.params import Config
from jaxsand.core.state import State, empty_state


def lattice(shape, dx: float, origin=0.0, centred: bool = False) -> np.ndarray:
    """Points of a regular lattice of spacing dx, [prod(shape), d] float64 (d = len(shape)), the
    last axis running fastest: origin + i·dx for the integer indices i, or origin + (i + 1/2)·dx
    with ``centred`` (the centres of the cells that fill [origin, origin + shape·dx])."""
    axes = [np.arange(n) for n in shape]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(shape))
    return ((g + 0.5) if centred else g) * dx + origin


def fill_state(
    x,
    capacity: int,
    kind,
    mass,
    h,
    v=None,
    slots=None,
    dtype=jnp.float32,
) -> State:
    """``empty_state(capacity, d)`` holding the particles x [n, d]: in its first n slots, or in
    ``slots`` [n]. kind, mass and h (one value for all or one per particle) and v [n, d] (zero
    when None) are set there; every float field has ``dtype``. The other slots stay free."""
    x = np.asarray(x)
    n, d = x.shape
    at = np.s_[:n] if slots is None else slots
    s = empty_state(capacity, d)

    def put(leaf, val):
        return leaf.astype(dtype).at[at].set(jnp.asarray(val, dtype))

    return s._replace(
        x=put(s.x, x),
        v=s.v.astype(dtype) if v is None else put(s.v, v),
        kind=s.kind.at[at].set(jnp.asarray(kind, jnp.int32)),
        mass=put(s.mass, mass),
        rho=s.rho.astype(dtype),
        h=put(s.h, h),
        absorbed=s.absorbed.astype(dtype),
        saturation=s.saturation.astype(dtype),
        stress=s.stress.astype(dtype),
    )


def box_config(
    dim: int, upper, capacity: int, spacing: float, support: float, dt: float, **options
) -> Config:
    """The Config of the box [0, upper]: ``upper`` one length (a square or a cube) or one per
    axis; ``options`` the other fields of Config (neighbors, backend, ...)."""
    upper = tuple(upper) if np.ndim(upper) else (upper,) * dim
    return Config(
        dim=dim,
        capacity=capacity,
        spacing=spacing,
        support=support,
        dt=dt,
        lower=(0.0,) * dim,
        upper=upper,
        **options,
    )
