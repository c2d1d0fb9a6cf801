"""Water step: conservation, no recompilation, vmap over Params, gradients vs finite differences."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import box_config, fill_state, lattice

from jaxsand import rollout as ro
from jaxsand.core import errors
from jaxsand.core.params import NeighborConfig, make_params
from jaxsand.core.state import WATER
from jaxsand.physics import water
from jaxsand.sph import kernels


def _state(x, v, dx, support, capacity):
    """Water particles x [n, d] with velocities v in a state of the given capacity, each of the
    mass that gives ρ0 = 1000 kg/m³ by summation inside a lattice of spacing dx."""
    dim = x.shape[1]
    off = np.arange(-4, 5) * dx
    grid = np.stack(np.meshgrid(*[off] * dim), -1).reshape(-1, dim)
    wsum = float(jnp.sum(kernels.w(jnp.asarray(np.linalg.norm(grid, axis=1)), support, dim)))
    return fill_state(x, capacity, kind=WATER, mass=1000.0 / wsum, h=support, v=v)


DX = 0.01


@functools.cache
def blob_case():
    """A 2D water blob with random velocities, away from the walls of a closed box."""
    x = lattice((20, 20), DX, origin=0.3, centred=True)  # fills [0.3, 0.5]²
    v = np.random.default_rng(0).normal(0.0, 0.05, x.shape).astype(np.float32)
    cfg = box_config(
        dim=2,
        upper=0.8,
        capacity=len(x) + 20,
        spacing=DX,
        support=3 * DX,
        dt=1.5e-4,
        neighbors=NeighborConfig(capacity=48, cell_capacity=16, skin=0.3 * DX),
    )
    return _state(x, v, DX, 3 * DX, cfg.capacity), cfg


@functools.cache
def collapse_case():
    """A small 2D water column collapsing in a closed box."""
    x = lattice((10, 15), DX, centred=True)  # fills [0, 0.1] × [0, 0.15]
    cfg = box_config(
        dim=2,
        upper=(0.3, 0.2),
        capacity=len(x) + 10,
        spacing=DX,
        support=3 * DX,
        dt=2e-4,
        neighbors=NeighborConfig(capacity=48, cell_capacity=16, skin=0.3 * DX),
    )
    return _state(x, np.zeros_like(x), DX, 3 * DX, cfg.capacity), cfg


def test_mass_exact_and_momentum_conserved_without_gravity():
    s0, cfg = blob_case()
    params = make_params(
        gravity=0.0, sound_speed=20.0, water=dict(viscosity=0.01, artificial_viscosity=0.1)
    )
    s, nbrs, _ = ro.initialize_jit(s0, params, cfg)
    s, nbrs, diag = ro.advance_jit(s, nbrs, params, cfg, 300)
    assert errors.raised(diag) == 0
    assert float(jnp.sum(s.mass)) == float(jnp.sum(s0.mass))
    p0 = np.asarray(jnp.sum(s0.mass[:, None] * s0.v, 0), np.float64)
    p1 = np.asarray(jnp.sum(s.mass[:, None] * s.v, 0), np.float64)
    scale = float(jnp.sum(s0.mass * jnp.linalg.norm(s0.v, axis=1)))
    assert np.linalg.norm(p1 - p0) / scale < 1e-5
    # the flow did something: kinetic energy changed by more than round-off
    ke0 = 0.5 * float(jnp.sum(s0.mass[:, None] * s0.v**2))
    assert abs(float(diag["boundaries"].kinetic_energy) - ke0) > 1e-3 * ke0


def test_changing_params_does_not_recompile():
    s0, cfg = collapse_case()
    s0, nbrs, _ = ro.initialize_jit(s0, make_params(), cfg)
    fn = jax.jit(ro.advance, static_argnames=("cfg", "n_steps"))
    a = jax.block_until_ready(fn(s0, nbrs, make_params(water=dict(viscosity=0.01)), cfg, 5))
    compiled = fn._cache_size()
    b = jax.block_until_ready(
        fn(s0, nbrs, make_params(sound_speed=25.0, gravity=9.0, water=dict(viscosity=0.02)), cfg, 5)
    )
    assert fn._cache_size() == compiled
    assert not np.allclose(np.asarray(a[0].x), np.asarray(b[0].x))


def _final_kinetic_energy(mu, s0, cfg, n_steps):
    params = make_params(sound_speed=15.0, water=dict(viscosity=mu, artificial_viscosity=0.05))
    s, nbrs, _ = ro.initialize(s0, params, cfg)
    s, nbrs, diag = ro.advance(s, nbrs, params, cfg, n_steps)
    return diag["boundaries"].kinetic_energy


def test_vmap_over_four_viscosities():
    s0, cfg = collapse_case()
    mus = jnp.array([0.0, 0.05, 0.1, 0.2])
    ke = jax.jit(jax.vmap(lambda m: _final_kinetic_energy(m, s0, cfg, 40)))(mus)
    ke = np.asarray(ke)
    assert ke.shape == (4,) and np.all(np.isfinite(ke))
    assert np.all(np.diff(ke) < 0)  # more viscous, less kinetic energy
    one = float(jax.jit(lambda m: _final_kinetic_energy(m, s0, cfg, 40))(mus[2]))
    assert ke[2] == pytest.approx(one, rel=1e-4)


def test_gradient_of_kinetic_energy_wrt_viscosity_matches_finite_differences():
    s0, cfg = collapse_case()
    f = jax.jit(lambda m: _final_kinetic_energy(m, s0, cfg, 50))
    g = float(jax.jit(jax.grad(lambda m: _final_kinetic_energy(m, s0, cfg, 50)))(0.1))
    eps = 0.02
    fd = (float(f(0.1 + eps)) - float(f(0.1 - eps))) / (2 * eps)
    assert g < 0
    assert g == pytest.approx(fd, rel=0.05)


def test_uniform_support_path_equals_the_shooting_gathering_average():

    s0, cfg = collapse_case()
    params = make_params()
    s, nbrs, _ = ro.initialize_jit(s0, params, cfg)
    nbr = nbrs.nbr
    general = cfg.replace(uniform_support=False)
    images = water.wall_images(s, cfg)
    rho_u = water.density(s, nbr, images, params, cfg)
    rho_g = water.density(s, nbr, images, params, general)
    np.testing.assert_allclose(np.asarray(rho_u), np.asarray(rho_g), rtol=1e-5)
    p = water.tait_pressure(rho_u, params.water.density, params.sound_speed, cfg.gamma)
    a_u = water.water_acceleration(s, nbr, images, rho_u, p, params, cfg)
    a_g = water.water_acceleration(s, nbr, images, rho_u, p, params, general)
    np.testing.assert_allclose(np.asarray(a_u), np.asarray(a_g), rtol=1e-4, atol=1e-3)
    # with unequal supports the pair terms stay antisymmetric: momentum is conserved (the pair
    # terms alone, without the walls' share; test_native checks the compiled loops against them)
    h = s.h * (1.0 + 0.2 * jnp.sin(jnp.arange(s.h.shape[0])))
    s2 = s._replace(h=jnp.where(s.alive, h, 0.0), v=s.v + 0.1)
    a = water.pair_acceleration(s2, nbr, rho_u, p, s2.mass, params, general)
    internal = jnp.where(s2.alive[:, None], a, 0.0)
    total = jnp.sum(s2.mass[:, None] * internal, axis=0)
    scale = jnp.sum(s2.mass[:, None] * jnp.abs(internal), axis=0)
    assert np.all(np.abs(np.asarray(total)) < 1e-4 * np.asarray(scale))


def test_elastoplastic_sand_alone_does_not_read_the_summation_density(tiny_dict):
    """Without water the step skips the density sum (``water.reads_summation_density``); the
    sand's motion and stress are those of the step that sums it and runs the water stages."""
    from jaxsand import load_scene

    tiny_dict["body"] = tiny_dict["body"][1:]  # the sand cylinder only
    scene = load_scene(tiny_dict)
    assert not water.reads_summation_density(scene.cfg)
    runs = []
    for cfg in (scene.cfg, scene.cfg.replace(water=True)):
        s, nbrs, _ = ro.initialize_jit(scene.state, scene.params, cfg)
        s, _, _ = ro.advance_jit(s, nbrs, scene.params, cfg, 40)
        runs.append(s)
    (a, b), moved = runs, float(jnp.max(jnp.abs(runs[0].v)))
    assert moved > 1e-3
    np.testing.assert_allclose(np.asarray(a.x), np.asarray(b.x), atol=1e-7)
    np.testing.assert_allclose(np.asarray(a.stress), np.asarray(b.stress), rtol=1e-5, atol=1e-3)
    sand = np.asarray(a.kind) > 0
    assert not np.allclose(np.asarray(b.rho)[sand], np.asarray(a.rho)[sand])  # b summed it


@pytest.mark.parametrize(
    "bodies, left_out, intruder, message",
    [
        (slice(None, 1), lambda cfg: not cfg.sand.enabled, "sand", "enabled"),
        (slice(1, None), lambda cfg: not cfg.water and cfg.sand.enabled, "water", "water=True"),
    ],
    ids=["water alone: no sand stage", "sand alone: no water passes"],
)
def test_a_config_leaves_an_absent_material_out_and_says_so_if_it_appears(
    tiny_dict, bodies, left_out, intruder, message
):
    from jaxsand import load_scene
    from jaxsand.core.errors import SimulationError, check
    from jaxsand.core.state import SAND

    tiny_dict["body"] = tiny_dict["body"][bodies]  # the water column, or the sand cylinder
    scene = load_scene(tiny_dict)
    assert left_out(scene.cfg)
    s, nbrs, diag = ro.initialize_jit(scene.state, scene.params, scene.cfg)
    s, nbrs, diag = ro.advance_jit(s, nbrs, scene.params, scene.cfg, 3)
    check(diag, scene.cfg)
    kind = {"sand": SAND, "water": WATER}[intruder]
    mixed = s._replace(kind=s.kind.at[0].set(kind))
    _, _, diag = ro.advance_jit(mixed, nbrs, scene.params, scene.cfg, 1)
    with pytest.raises(SimulationError, match=message):
        check(diag, scene.cfg)
