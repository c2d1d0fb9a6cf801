"""Walls: mirror images against brute force, the lattice density at walls, overflow reporting."""

import itertools
from types import SimpleNamespace

import jax.numpy as jnp
import numpy as np
import pytest

from jaxsand import load_scene, simulate
from jaxsand.boundary.walls import wall_geometry, wall_viscosity_term
from jaxsand.core import errors
from jaxsand.physics import water
from jaxsand.physics.water import IMAGE_OVERFLOW
from jaxsand.rollout import initialize_jit
from jaxsand.sph import kernels


def _box_scene(dim: int, jitter: float, wall_capacity: int | None = None):
    """A box of water filling the domain's lower corner region, on its lattice or jittered."""
    upper = [0.2, 0.16] if dim == 2 else [0.12, 0.1, 0.1]
    fill = [0.14, 0.16] if dim == 2 else [0.08, 0.1, 0.06]
    scene = {
        "name": "walls",
        "domain": {"dim": dim, "lower": [0.0] * dim, "upper": upper, "spacing": 0.02},
        "time": {"duration": 0.02, "frame_every": 0.01},
        "body": [{"material": "water", "shape": "box", "lower": [0.0] * dim, "upper": fill}],
        "output": {"formats": [], "preview": False},
    }
    if wall_capacity is not None:
        scene["neighbors"] = {"wall_capacity": wall_capacity}
    sc = load_scene(scene)
    s = sc.state
    if jitter:
        noise = jitter * 0.02 * np.random.default_rng(1).uniform(-1, 1, s.x.shape)
        s = s._replace(x=jnp.where(s.alive[:, None], s.x + jnp.asarray(noise, s.x.dtype), 0.0))
    s, nbrs, diag = initialize_jit(s, sc.params, sc.cfg)
    return sc, s, nbrs, diag


def _density(s, nbrs, sc):
    return water.density(s, nbrs.nbr, water.wall_images(s, sc.cfg), sc.params, sc.cfg)


def _brute_force_density(x, mass, h, lower, upper):
    """Σ_j m_j W over every particle and every mirror image across the nearest faces of i."""
    dim = x.shape[1]
    rho = np.zeros(len(x))
    for i in range(len(x)):
        wall = np.where(x[i] - lower <= upper - x[i], lower, upper)
        for flip in itertools.product((False, True), repeat=dim):
            y = np.where(flip, 2 * wall - x, x)
            r = np.linalg.norm(x[i] - y, axis=1)
            rho[i] += np.sum(mass * np.asarray(kernels.w(jnp.asarray(r), h, dim)))
    return rho


@pytest.mark.parametrize("dim", [2, 3])
def test_image_density_equals_brute_force_mirrors(dim):
    sc, s, nbrs, diag = _box_scene(dim, jitter=0.3)
    assert errors.raised(diag) == 0
    a = np.asarray(s.alive)
    rho = np.asarray(_density(s, nbrs, sc))[a]
    want = _brute_force_density(
        np.asarray(s.x, np.float64)[a],
        np.asarray(s.mass, np.float64)[a],
        sc.cfg.support,
        np.array(sc.cfg.lower),
        np.array(sc.cfg.upper),
    )
    np.testing.assert_allclose(rho, want, rtol=2e-5)


@pytest.mark.parametrize("dim", [2, 3])
def test_lattice_against_walls_has_rest_density(dim):
    """Mirrored, the lattice goes on behind the walls: ρ = ρ0 at faces, edges and corners too,
    so only the free surface (whose kernel is cut) departs from it."""
    sc, s, nbrs, _ = _box_scene(dim, jitter=0.0)
    a = np.asarray(s.alive)
    x = np.asarray(s.x)[a]
    rho = np.asarray(_density(s, nbrs, sc))[a]
    top = np.max(x[:, -1])
    side = np.max(x[:, 0])
    inside = (x[:, -1] < top - sc.cfg.support) & (x[:, 0] < side - sc.cfg.support)
    assert inside.sum() > 3
    np.testing.assert_allclose(rho[inside], 1000.0, rtol=1e-4)


def test_images_of_a_resting_particle_push_it_off_the_floor():
    sc, s, nbrs, _ = _box_scene(2, jitter=0.0)
    images = water.wall_images(s, sc.cfg)
    rho = water.density(s, nbrs.nbr, images, sc.params, sc.cfg)
    p = water.tait_pressure(rho * 1.01, 1000.0, sc.params.sound_speed, sc.cfg.gamma)
    params = sc.params._replace(gravity=jnp.float32(0.0))
    acc = water.image_pressure_acceleration(s, nbrs.nbr, images, rho, p, s.mass, params, sc.cfg)
    x = np.asarray(s.x)
    floor = np.asarray(s.alive) & (x[:, 1] < 0.02) & (x[:, 0] > 0.06) & (x[:, 0] < 0.1)
    assert floor.sum() == 2
    assert np.all(np.asarray(acc)[floor, 1] > 0)  # away from the floor


def test_image_overflow_is_reported_with_the_capacity_needed():
    sc, s, _, diag = _box_scene(2, jitter=0.0, wall_capacity=8)
    assert errors.raised(diag) & IMAGE_OVERFLOW
    need = int(diag["densities"].wall_images)
    assert need > 8
    with pytest.raises(errors.SimulationError, match=f"wall_capacity to at least {need}"):
        errors.check(diag, sc.cfg)


def test_viscous_tables_match_a_direct_quadrature():
    """vn(q): the normal artificial-viscosity sum over the wall side, against a 2D midpoint rule
    over the half plane behind the wall (layers of δ = 0.02 approach the continuum)."""
    q, vn, vt = kernels.wall_tables(2, 0.02)
    assert np.all(vn >= 0) and np.all(vt >= 0)
    assert vn[-1] == pytest.approx(0.0, abs=1e-9) and vt[-1] == pytest.approx(0.0, abs=1e-9)
    n = 800
    z = (np.arange(n) + 0.5) / n  # depth behind the wall, in units of h
    s = (np.arange(-n, n) + 0.5) / n  # along the wall
    zz, ss = np.meshgrid(z, s, indexing="ij")
    for q0 in (0.1, 0.3, 0.6):
        dz = q0 + zz
        rr = np.sqrt(dz**2 + ss**2)
        f = 20 * kernels.SIGMA[2] * np.clip(1 - rr, 0, None) ** 3 / (rr**2 + 0.0025)
        want_n = np.sum(f * dz**2) / n**2
        want_t = np.sum(f * 0.5 * ss**2) / n**2
        assert np.interp(q0, q, vn) == pytest.approx(want_n, rel=0.02)
        assert np.interp(q0, q, vt) == pytest.approx(want_t, rel=0.02)


def test_simulate_grows_the_wall_rows_and_reruns_the_chunk():
    """39 image rows at the start, 43 after 0.08 s as the column slumps along the floor."""
    scene = load_scene(
        {
            "name": "grow",
            "domain": {"dim": 2, "lower": [0.0, 0.0], "upper": [0.2, 0.16], "spacing": 0.02},
            "time": {"duration": 0.08, "frame_every": 0.04},
            "neighbors": {"wall_capacity": 10**4},
            "body": [{"material": "water", "shape": "box", "lower": [0, 0], "upper": [0.1, 0.1]}],
            "output": {"formats": [], "preview": False},
        }
    )
    want = simulate(scene, progress=False).frames
    for rows in (30, 40):  # too few from the start, and once the column slumps
        small = scene._replace(cfg=scene.cfg.replace(neighbors={"wall_capacity": rows}))
        result = simulate(small, progress=False)
        diag = result.summary["diagnostics"]
        assert rows < diag["wall_images"] <= diag["wall_capacity"]
        assert result.summary["steps"] == 2 * small.steps_per_frame
        np.testing.assert_allclose(result.frames[-1]["x"], want[-1]["x"], atol=1e-6)


def test_wall_drag_acts_along_the_floor_and_not_along_the_side_walls():
    """The tangential part of the walls' artificial viscosity (a no-slip drag) slows a particle
    running along the floor, not one sliding along a side wall; the normal part still resists a
    particle moving towards a face (docs/model_notes.md, "Walls")."""
    sc, s, _, _ = _box_scene(2, jitter=0.0)
    walls = wall_geometry(sc.cfg)
    h = sc.cfg.support
    x = jnp.asarray([[0.3 * h, 0.3 * h]])  # in the corner of the side wall and the floor
    side = SimpleNamespace(h=jnp.asarray([h]), rho=jnp.asarray([1000.0]))
    coef = SimpleNamespace(rho0=1000.0, artificial_viscosity=0.05, sound_speed=20.0)

    def acc(v, axis):
        return float(wall_viscosity_term(0, axis, x, jnp.asarray([v]), side, coef, walls))

    assert acc([1.0, 0.0], 0) < -1.0  # along the floor: dragged [m/s² at 1 m/s]
    assert acc([0.0, 1.0], 1) == 0.0  # up along the side wall, away from the floor: free
    assert acc([-1.0, 0.0], 0) > 1.0  # towards the side wall: the normal part resists
