"""The elastoplastic sand law (jaxsand.physics.sand.elastoplastic, MODEL.md 3.3b) piece by piece:
the cone against Mohr–Coulomb, the return map, the Jaumann rate, the stress at rest, and the
stress divergence's momentum balance."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import box_config, fill_state, lattice

from jaxsand.boundary.images import find_images
from jaxsand.core.params import make_params
from jaxsand.core.state import SAND
from jaxsand.physics.sand import elastoplastic as ep
from jaxsand.sph.neighbors import build
from jaxsand.sph.tensor import trace


def invariants(sigma):
    """(I1, √J2) of [..., 3, 3] stresses, in numpy float64."""
    sigma = np.asarray(sigma, np.float64)
    i1 = np.trace(sigma, axis1=-2, axis2=-1)
    s = sigma - i1[..., None, None] / 3.0 * np.eye(3)
    return i1, np.sqrt(0.5 * np.sum(s * s, axis=(-2, -1)))


def plane_strain(m, radius, angle):
    """The plane-strain stress of in-plane Mohr circle centre m, radius R (principal axes at
    ``angle`` to x) and σ_zz = m (the zero-dilatancy flow), [3, 3]."""
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    sig = rot @ np.diag([m + radius, m - radius]) @ rot.T
    out = np.zeros((3, 3))
    out[:2, :2] = sig
    out[2, 2] = m
    return out


@pytest.mark.parametrize("phi_deg, c", [(30.0, 0.0), (25.0, 200.0), (40.0, 50.0)])
def test_cone_is_mohr_coulomb_in_plane_strain(phi_deg, c):
    """A plane-strain state on the Mohr–Coulomb line (R = c cos φ − m sin φ) is on the cone,
    f = 0; 2 % inside it is returned unchanged; 20 % outside it is returned onto the line."""
    phi = np.deg2rad(phi_deg)
    alpha, k = ep.drucker_prager(jnp.float32(phi), jnp.float32(c))
    m = -1000.0
    r_mc = c * np.cos(phi) - m * np.sin(phi)
    for scale, expect in ((0.98, 0.98 * r_mc), (1.2, r_mc)):
        sigma = plane_strain(m, scale * r_mc, 0.3)
        out, over = ep.return_map(jnp.asarray(sigma, jnp.float32), alpha, k)
        i1, sqrt_j2 = invariants(out)
        assert bool(over) == (scale > 1.0)
        np.testing.assert_allclose(i1, 3 * m, rtol=1e-5)
        np.testing.assert_allclose(sqrt_j2, expect, rtol=1e-5)
    f = invariants(plane_strain(m, r_mc, 0.0))[1] + float(alpha) * 3 * m - float(k)
    assert abs(f) < 1e-6 * r_mc


def test_return_map_tension_cut_and_continuity():
    """Beyond the apex the stress goes to the apex (isotropic k/α/3); the map is continuous across
    the cone (a 1e-4 step of the input moves the output by at most that much)."""
    alpha, k = ep.drucker_prager(jnp.float32(np.deg2rad(30.0)), jnp.float32(100.0))
    apex = float(k / alpha)
    sigma = jnp.asarray(plane_strain(apex, 50.0, 0.2), jnp.float32)
    out, over = ep.return_map(sigma, alpha, k)
    np.testing.assert_allclose(np.asarray(out), apex / 3.0 * np.eye(3), atol=1e-3)
    assert bool(over)
    base = plane_strain(-800.0, 0.0, 0.0)
    r_mc = float(k) - float(alpha) * 3 * (-800.0)
    radii = np.linspace(0.9, 1.1, 201) * r_mc
    outs = np.stack(
        [np.asarray(ep.return_map(jnp.asarray(base + plane_strain(0.0, r, 0.4)), alpha, k)[0])
         for r in radii]
    )  # fmt: skip
    step = np.max(np.abs(np.diff(outs, axis=0)))
    assert step <= 1.01 * (radii[1] - radii[0]), step


def test_jaumann_rate_is_objective_and_elastic_moduli():
    """Pure spin rotates the stress (invariants kept to O(Δt²)); a uniaxial strain rate ε̇ gives
    σ̇_xx = (K + 4G/3) ε̇ and σ̇_yy = (K − 2G/3) ε̇."""
    bulk, shear = ep.elastic_moduli(1.0e6, 0.3)
    sigma = jnp.asarray(plane_strain(-500.0, 200.0, 0.1), jnp.float32)
    dt = 1e-3
    spin = jnp.asarray([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]], jnp.float32)
    out = ep.jaumann_update(sigma, spin, bulk, shear, dt)
    i1, j2 = invariants(sigma)
    o1, oj2 = invariants(out)
    assert abs(o1 - i1) < 1e-3 and abs(oj2 - j2) < 5.0 * dt**2 * j2 + 1e-3, (o1 - i1, oj2 - j2)
    assert np.max(np.abs(np.asarray(out - sigma))) > 0.1  # it did rotate (by 1e-3 rad)
    stretch = jnp.zeros((3, 3), jnp.float32).at[0, 0].set(1.0)
    rate = (ep.jaumann_update(jnp.zeros((3, 3)), stretch, bulk, shear, dt)) / dt
    np.testing.assert_allclose(float(rate[0, 0]), float(bulk + 4 * shear / 3), rtol=1e-5)
    np.testing.assert_allclose(float(rate[1, 1]), float(bulk - 2 * shear / 3), rtol=1e-5)
    np.testing.assert_allclose(float(rate[2, 2]), float(bulk - 2 * shear / 3), rtol=1e-5)


def test_wave_speed_and_modulus_inverse():
    """``youngs_modulus_for`` inverts ``wave_speed``."""
    e = ep.youngs_modulus_for(25.0, 0.3, 1600.0)
    np.testing.assert_allclose(float(ep.wave_speed(e, 0.3, 1600.0)), 25.0, rtol=1e-6)


@pytest.mark.parametrize("dim", [2, 3])
def test_geostatic_stress_of_a_bed(dim):
    """σ_v = −ρ g (depth + Δx/2) and σ_h = (1 − sin φ) σ_v in a bed of sand; zero off sand."""
    dx, layers = 0.01, 6
    shape = (8,) * (dim - 1) + (layers,)
    x = lattice(shape, dx, centred=True)
    n = x.shape[0]
    cfg = box_config(dim, 0.2, n + 8, dx, 2.0 * dx, 1e-4)
    state = fill_state(x, n + 8, SAND, 1.6 * dx**dim, 2.0 * dx)
    params = make_params(sand={"friction_angle": np.deg2rad(30.0)})
    sigma = np.asarray(ep.geostatic_stress(state, params, cfg))
    depth = layers * dx - x[:, -1]
    up = 2 if dim == 3 else 1
    sv = -1600.0 * 9.81 * depth
    np.testing.assert_allclose(sigma[:n, up, up], sv, rtol=1e-5)
    np.testing.assert_allclose(sigma[:n, 0, 0], 0.5 * sv, rtol=1e-5)
    assert np.all(sigma[n:] == 0.0)


@pytest.mark.parametrize("dim", [2, 3])
def test_stress_divergence_conserves_momentum(dim):
    """Without walls in reach, Σ m_i a_i of the stress and artificial-viscosity pair forces is
    zero for a random stress and velocity field (each pair force is antisymmetric)."""
    dx = 0.01
    shape = (6,) * dim
    rng = np.random.default_rng(1)
    x = lattice(shape, dx, origin=0.3) + rng.uniform(-0.2, 0.2, (6**dim, dim)) * dx
    n = x.shape[0]
    cfg = box_config(dim, 1.0, n + 4, dx, 2.5 * dx, 1e-4).replace(neighbors={"capacity": 160})
    state = fill_state(x, n + 4, SAND, 1.6 * dx**dim, 2.5 * dx, v=rng.normal(0, 0.1, (n, dim)))
    a = rng.normal(0.0, 500.0, (n + 4, 3, 3))
    stress = jnp.asarray(0.5 * (a + np.swapaxes(a, 1, 2)), jnp.float32)
    nbr = build(state.x, state.alive, cfg).nbr
    images = find_images(state.x, state.alive, state.h, cfg)
    terms = ep.stress_acceleration(state, nbr, images, stress, make_params(), cfg)
    total = np.asarray(jnp.sum(state.mass[:, None] * terms.neighbors, axis=0), np.float64)
    scale = np.sum(np.abs(np.asarray(state.mass[:, None] * terms.neighbors)))
    assert np.all(np.abs(total) < 1e-5 * scale), (total, scale)
    assert np.all(np.asarray(terms.walls) == 0.0)


def test_return_map_gradient_is_finite_at_zero_stress():
    """The gradient of the return map w.r.t. φ and c is finite at σ = 0 (the free surface)."""

    def f(phi, c):
        alpha, k = ep.drucker_prager(phi, c)
        out, _ = ep.return_map(jnp.zeros((3, 3)), alpha, k)
        return jnp.sum(out) + trace(out)

    g = jax.grad(f, argnums=(0, 1))(jnp.float32(0.5), jnp.float32(0.0))
    assert all(np.isfinite(float(v)) for v in g)


def test_return_map_is_finite_at_the_apex():
    """Hydrostatic tension at the cone's apex, I1 = k/α (a particle torn off a cohesive column),
    stays finite for every (φ, c) although α·(k/α) rounds past k in float32 for some of them;
    so does its gradient."""
    phi = jnp.radians(jnp.linspace(20.0, 45.0, 251, dtype=jnp.float32))
    c = jnp.linspace(10.0, 500.0, 251, dtype=jnp.float32)

    def at_apex(phi, c):
        alpha, k = ep.drucker_prager(phi, c)
        out, _ = ep.return_map((k / alpha / 3.0) * jnp.eye(3), alpha, k)
        return jnp.sum(out)

    grid = jax.jit(jax.vmap(jax.vmap(at_apex, (None, 0)), (0, None)))(phi, c)
    assert np.all(np.isfinite(np.asarray(grid)))
    grads = jax.jit(jax.vmap(jax.grad(at_apex, argnums=(0, 1))))(phi, c)
    assert all(np.all(np.isfinite(np.asarray(g))) for g in grads)


def test_floor_friction_on_the_whole_load():
    """A bed at rest under its own weight, sliding along the floor at 1 m/s away from the side
    walls: with SandConfig.wall_friction = "load" the floor's Coulomb friction on it is tan φ
    times the floor's push on it (within 1 %), which is its weight within 5 %, at supports of
    2.5, 3 and 4 spacings; with "contact" (the first layer alone) it is a share of that, which
    falls as the support widens and the first layer carries less of the floor's load."""
    dx, phi = 0.01, np.deg2rad(30.0)
    x = lattice((30, 10), dx, origin=(0.35, 0.0), centred=True)
    n = x.shape[0]
    params = make_params(sand={"friction_angle": phi})
    mass = float(params.sand.density) * dx**2
    weight = n * mass * 9.81  # [N/m]
    shares = {}
    for support in (2.5, 3.0, 4.0):
        for friction in ("contact", "load"):
            cfg = box_config(2, 1.0, n + 4, dx, support * dx, 1e-5).replace(
                neighbors={"capacity": 64}, sand={"wall_friction": friction}
            )
            state = fill_state(x, n + 4, SAND, mass, support * dx, v=np.tile([1.0, 0.0], (n, 1)))
            state = state._replace(stress=ep.geostatic_stress(state, params, cfg))
            nbr = build(state.x, state.alive, cfg).nbr
            images = find_images(state.x, state.alive, state.h, cfg)
            gravity = jnp.where(state.alive[:, None], jnp.asarray([0.0, -9.81]), 0.0)
            forces, _ = ep.elastoplastic_forces(state, nbr, images, gravity, params, cfg)
            drag = -float(jnp.sum(state.mass * forces.acceleration[:, 0]))
            walls = ep.stress_acceleration(state, nbr, images, state.stress, params, cfg).walls
            load = float(jnp.sum(state.mass * walls[:, 1]))
            assert abs(load / weight - 1.0) < 0.05, (support, load / weight)
            shares[support, friction] = drag / (np.tan(phi) * load)
    for support in (2.5, 3.0, 4.0):
        assert abs(shares[support, "load"] - 1.0) < 0.01, shares
    assert shares[2.5, "contact"] > shares[3.0, "contact"] > shares[4.0, "contact"], shares
    assert shares[4.0, "contact"] < 0.8, shares
