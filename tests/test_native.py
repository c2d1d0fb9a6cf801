"""The compiled loops (Config.pair_loop = "native") against the JAX code they stand for: the same
neighbor lists and wall images, the same sums, the JAX code's gradients, vmap, float64 fallback."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import box_config, fill_state, lattice

from jaxsand import boundary, fluid, neighbors
from jaxsand import step as st
from jaxsand.params import make_params
from jaxsand.state import SAND, WATER


def _case(dim: int, uniform: bool, seed: int = 0):
    """A jittered block of water and a little sand in a box, free slots scattered, every particle
    moving; supports unequal unless ``uniform``. Returns (state with lists, cfg of "native")."""
    rng = np.random.default_rng(seed)
    dx = 0.05
    side = (14, 9) if dim == 2 else (8, 6, 5)
    x = lattice(side, dx, centred=True)
    x = x + rng.normal(0, 0.08 * dx, x.shape)
    n = len(x)
    cap = n + 40
    slots = rng.permutation(cap)[:n]
    support = 2.0 * dx
    cfg = box_config(
        dim=dim,
        upper=tuple(float(a) for a in np.array(side) * dx + dx),
        capacity=cap,
        spacing=dx,
        support=support,
        dt=1e-4,
        neighbor_capacity=80,
        cell_capacity=40,
        skin=0.3 * dx if uniform else 0.3 * dx + 0.3 * support,
        uniform_support=uniform,
        pair_loop="native",
    )
    h = support * (1.0 if uniform else 1.0 + 0.3 * rng.uniform(-1.0, 1.0, n))
    kind = np.where(rng.uniform(size=n) < 0.2, SAND, WATER)
    v = rng.normal(0, 0.3, (n, dim))
    mass = 1000.0 * dx**dim * rng.uniform(0.9, 1.1, n)
    s = fill_state(x, cap, cfg.neighbor_capacity, kind=kind, mass=mass, h=h, v=v, slots=slots)
    s = st.refresh_neighbors(s, cfg.replace(pair_loop="scan"), force=True)[0]
    return s, cfg


CASES = [(2, True), (2, False), (3, True), (3, False)]


@pytest.mark.parametrize("dim,uniform", CASES)
def test_lists_and_images_equal_the_jax_code(dim, uniform):
    s, cfg = _case(dim, uniform, seed=dim)
    jax_cfg = cfg.replace(pair_loop="scan")
    got = neighbors.build(s.x, s.alive, cfg)
    want = neighbors.build(s.x, s.alive, jax_cfg)
    np.testing.assert_array_equal(np.asarray(got.nbr), np.asarray(want.nbr))  # order too
    assert int(got.max_neighbors) == int(want.max_neighbors) > 0
    assert int(got.max_occupancy) == int(want.max_occupancy)
    for rows in (None, 7):  # enough rows, and an overflow that must report the rows needed
        c = cfg.replace(wall_capacity=rows)
        got = fluid.wall_images(s, c)
        want = fluid.wall_images(s, jax_cfg.replace(wall_capacity=rows))
        for a, b in zip(got, want, strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert int(got.needed) > 7


def _passes(s, params, cfg):
    images = fluid.wall_images(s, cfg)
    rho = fluid.density_summation(s, params, cfg, images)
    p = fluid.tait_pressure(rho, fluid.rest_density(s, params), params.sound_speed, cfg.gamma)
    return rho, fluid.water_acceleration(s, rho, p, params, cfg, images)


PARAMS = make_params(viscosity=0.05, surface_tension=0.5, artificial_viscosity=0.1)


@pytest.mark.parametrize("dim,uniform", CASES)
def test_sums_equal_the_jax_code(dim, uniform):
    s, cfg = _case(dim, uniform, seed=10 + dim)
    rho, acc = _passes(s, PARAMS, cfg)
    rho_j, acc_j = _passes(s, PARAMS, cfg.replace(pair_loop="scan"))
    np.testing.assert_allclose(np.asarray(rho), np.asarray(rho_j), rtol=2e-6)
    scale = float(jnp.max(jnp.abs(acc_j)))
    assert scale > 1.0
    np.testing.assert_allclose(np.asarray(acc), np.asarray(acc_j), atol=2e-6 * scale)


@pytest.mark.parametrize("dim,uniform", [(2, False), (3, True)])
def test_gradients_are_those_of_the_jax_code(dim, uniform):
    s, cfg = _case(dim, uniform, seed=20 + dim)
    u = jnp.asarray(np.random.default_rng(1).normal(size=s.x.shape), jnp.float32)

    def loss(x, v, mu, kappa, c):
        st_ = s._replace(x=x, v=v)
        params = PARAMS._replace(viscosity=mu, surface_tension=kappa)
        rho, acc = _passes(st_, params, c)
        return jnp.sum(acc * u) + 1e-2 * jnp.sum(rho)

    args = (s.x, s.v, PARAMS.viscosity, PARAMS.surface_tension)
    grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3)), static_argnums=4)
    got = grads(*args, cfg)
    want = grads(*args, cfg.replace(pair_loop="scan"))
    for g, w in zip(got, want, strict=True):
        scale = float(jnp.max(jnp.abs(w)))
        assert scale > 0.0
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), atol=1e-4 * scale)


def test_rollout_vmaps_over_parameters_and_matches_the_jax_code():
    s, cfg = _case(2, True, seed=3)

    def final_speed(mu, c):
        out, _ = st.advance(s, PARAMS._replace(viscosity=mu), c, 10)
        return jnp.sum(out.v**2)

    mus = jnp.array([0.01, 0.05, 0.1, 0.2], jnp.float32)
    run = jax.jit(jax.vmap(final_speed, in_axes=(0, None)), static_argnums=1)
    got = np.asarray(run(mus, cfg))
    want = np.asarray(run(mus, cfg.replace(pair_loop="scan")))
    np.testing.assert_allclose(got, want, rtol=1e-4)
    assert np.all(np.diff(got) < 0)  # more viscosity, less motion: the batch is not one value


def test_float64_runs_the_jax_code():
    with jax.enable_x64(True):
        s, cfg = _case(2, True, seed=4)
        s = jax.tree.map(lambda a: a.astype(jnp.float64) if a.dtype == jnp.float32 else a, s)
        params = jax.tree.map(lambda a: a.astype(jnp.float64), PARAMS)
        rho, acc = _passes(s, params, cfg)
        rho_j, acc_j = _passes(s, params, cfg.replace(pair_loop="scan"))
        assert rho.dtype == acc.dtype == jnp.float64
        np.testing.assert_array_equal(np.asarray(rho), np.asarray(rho_j))
        np.testing.assert_array_equal(np.asarray(acc), np.asarray(acc_j))
        assert boundary.find_images(s.x, s.alive, s.h, cfg).wall.dtype == jnp.float64
