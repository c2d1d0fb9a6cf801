"""Neighbor lists against brute force; overflow is reported with the size needed."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import box_config, fill_state

from jaxsand.core.errors import SimulationError, check
from jaxsand.core.params import NeighborConfig, make_params
from jaxsand.core.state import WATER
from jaxsand.rollout import initialize
from jaxsand.sph import neighbors

build = jax.jit(neighbors.build, static_argnames="cfg")


def _cloud(dim, n, capacity, seed):
    rng = np.random.default_rng(seed)
    x = np.zeros((capacity, dim), np.float32)
    x[:n] = rng.uniform(0.0, 1.0, (n, dim))
    alive = np.zeros(capacity, bool)
    alive[:n] = True
    rng.shuffle(alive)  # free slots scattered through the arrays
    x[~alive] = 0.0
    return x, alive


@pytest.mark.parametrize("backend", ["numba", "jax"])
@pytest.mark.parametrize("dim,n,radius", [(2, 700, 0.06), (3, 900, 0.15), (3, 2500, 0.1)])
def test_lists_equal_brute_force(dim, n, radius, backend):
    capacity = n + 137
    x, alive = _cloud(dim, n, capacity, seed=dim + n)
    cfg = box_config(
        dim=dim,
        upper=1.0,
        capacity=capacity,
        spacing=0.02,
        support=radius * 0.8,
        dt=1e-4,
        backend=backend,
        neighbors=NeighborConfig(capacity=160, cell_capacity=160, skin=radius * 0.2),
    )
    b = build(jnp.asarray(x), jnp.asarray(alive), cfg)
    assert int(b.max_neighbors) <= cfg.neighbors.capacity
    d2 = np.sum((x[:, None] - x[None]) ** 2, axis=-1)
    truth = (d2 < cfg.search_radius**2) & alive[:, None] & alive[None, :]
    np.fill_diagonal(truth, False)
    nbr = np.asarray(b.nbr)
    for i in range(capacity):
        got = set(nbr[i][nbr[i] < capacity].tolist())
        assert got == set(np.nonzero(truth[i])[0].tolist()), f"particle {i}"
    assert int(b.max_neighbors) == truth.sum(1).max()


def test_overflow_is_reported_with_the_capacity_needed():
    x, alive = _cloud(2, 800, 900, seed=3)
    cfg = box_config(
        dim=2,
        upper=1.0,
        capacity=900,
        spacing=0.02,
        support=0.08,
        dt=1e-4,
        neighbors=NeighborConfig(capacity=4, cell_capacity=64, skin=0.0),
    )
    b = build(jnp.asarray(x), jnp.asarray(alive), cfg)
    need = int(b.max_neighbors)
    assert need > 4
    s = fill_state(x, 900, kind=np.where(alive, WATER, 0), mass=np.where(alive, 1.0, 0.0), h=0.08)
    _, _, diag = initialize(s, make_params(), cfg)
    with pytest.raises(SimulationError, match=f"capacity to at least {need}"):
        check(diag, cfg)
    small_cells = cfg.replace(neighbors={"capacity": 64, "cell_capacity": 2})
    _, _, diag = initialize(s, make_params(), small_cells)
    with pytest.raises(SimulationError, match="cell_capacity to at least"):
        check(diag, small_cells)


def test_skin_triggers_rebuild_only_past_half_the_skin():
    cfg = box_config(
        dim=2,
        upper=1.0,
        capacity=3,
        spacing=0.1,
        support=0.2,
        dt=1e-3,
        neighbors=NeighborConfig(skin=0.04),
    )
    x_ref = jnp.zeros((3, 2))
    alive = jnp.array([True, True, False])
    assert not bool(neighbors.moved_past_skin(x_ref.at[0, 0].set(0.019), x_ref, alive, cfg))
    assert bool(neighbors.moved_past_skin(x_ref.at[1, 1].set(0.021), x_ref, alive, cfg))
    assert not bool(neighbors.moved_past_skin(x_ref.at[2, 1].set(0.5), x_ref, alive, cfg))


def test_take_rows_is_the_gather_in_a_batch_and_under_both_modes_of_autodiff():
    """take_rows in a vmapped batch of runs (the axis SWEEP_AXIS; rows and indices batched, either
    alone, nested) equals a[idx]; its forward and reverse derivatives equal those of a[idx]."""
    from jaxsand.core.sweep import SWEEP_AXIS, in_sweep, take_rows

    rng = np.random.default_rng(3)
    a = jnp.asarray(rng.normal(size=(5, 9, 2)), jnp.float32)  # a batch of 5 [9, 2] arrays
    idx = jnp.asarray(rng.integers(0, 9, size=(5, 7, 4)), jnp.int32)

    def plain(x, i):
        return x[i]

    def swept(fn, axes=0):
        return jax.vmap(fn, axes, axis_name=SWEEP_AXIS)

    seen = []
    jax.vmap(lambda x: seen.append(in_sweep()) or x, axis_name=SWEEP_AXIS)(a)
    assert seen == [True] and not in_sweep()
    for axes in [(0, 0), (0, None), (None, 0)]:
        xs = a if axes[0] == 0 else a[0]
        ids = idx if axes[1] == 0 else idx[0]
        want = jax.vmap(plain, axes)(xs, ids)
        np.testing.assert_array_equal(jax.jit(swept(take_rows, axes))(xs, ids), want)
    a3, idx3 = jnp.stack([a, a[::-1], a]), jnp.stack([idx, idx, idx[::-1]])
    np.testing.assert_array_equal(
        jax.vmap(swept(take_rows))(a3, idx3), jax.vmap(jax.vmap(plain))(a3, idx3)
    )
    assert swept(take_rows)(idx, idx % 7).dtype == jnp.int32

    def loss(gather, x):
        return jnp.sum(jnp.sin(swept(gather)(x, idx)) * jnp.arange(2.0))

    for mode in (jax.grad, jax.jacfwd):
        np.testing.assert_allclose(
            mode(lambda x: loss(take_rows, x))(a), mode(lambda x: loss(plain, x))(a), rtol=1e-6
        )
