"""Wet sand (thesis 3.4–3.5): a damp wall stands where a dry cohesionless one collapses and a soaked
one slumps (the capillary cohesion peaks at low saturation, Rankine's cut height
H_c = (4c/γ) tan(45° + φ/2)); the drag between water and sand conserves momentum."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsand import load_scene
from jaxsand import rollout as ro
from jaxsand.core.errors import check
from jaxsand.core.params import make_params
from jaxsand.core.state import SAND, WATER
from jaxsand.physics import coupling, pores

pytestmark = pytest.mark.xdist_group("wet_sand")  # one worker runs its fixture once

WIDTH, HEIGHT, DX = 0.04, 0.12, 0.01
C_CAP = 1000.0  # Pa; Rankine: H_c = 4 c tan(60°)/(ρ g) = 0.44 m at the peak, 0 dry


def wall_scene(saturation: float) -> dict:
    """A free-standing sand wall, WIDTH x HEIGHT, at a uniform initial saturation."""
    return {
        "domain": {"dim": 2, "lower": [0.0, 0.0], "upper": [0.3, 0.16], "spacing": DX},
        "time": {"duration": 0.4, "frame_every": 0.1},
        "sand": {
            "porosity": 0.4,
            "cohesion": 0.0,
            "capillary_cohesion": C_CAP,
            "peak_saturation": 0.05,
        },  # fmt: skip
        "neighbors": {"backend": "jax", "wall_capacity": 150},  # the slump spreads on the floor
        "body": [
            {
                "material": "sand",
                "shape": "box",
                "lower": [0.13, 0.0],
                "upper": [0.13 + WIDTH, HEIGHT],
                "saturation": saturation,
            },  # fmt: skip
        ],
    }


def settled_height(saturation: float) -> float:
    """The top of the wall (its highest particles' mean height) after 0.4 s, over HEIGHT."""
    sc = load_scene(wall_scene(saturation))
    state, nbrs, _ = ro.initialize_jit(sc.state, sc.params, sc.cfg)
    final, _, diag = ro.advance_jit(state, nbrs, sc.params, sc.cfg, sc.steps_per_frame * 4)
    check(diag, sc.cfg)
    z = np.sort(np.asarray(final.x)[np.asarray(final.kind) == SAND][:, 1])
    assert not np.any(np.isnan(z))
    return float(np.mean(z[-4:]) + 0.5 * DX) / HEIGHT


@pytest.fixture(scope="module")
def heights():
    return {s: settled_height(s) for s in (0.0, 0.05, 1.0)}


def test_a_damp_wall_stands_where_dry_and_soaked_walls_slump(heights):
    """Cohesionless dry sand cannot hold a vertical face (H_c = 0); at s = s_p the capillary
    cohesion holds a face 3.7 times higher than the wall; saturated, it is gone (c(1) ≈ 1e-7 c_cap)
    and the wall, heavier by its water, slumps like dry sand."""
    print({k: round(v, 3) for k, v in heights.items()})
    assert heights[0.05] > 0.97
    assert heights[0.0] < 0.85 and heights[1.0] < 0.85


def test_wet_cohesion_peaks_at_low_saturation():
    s = jnp.linspace(0.0, 1.0, 201)
    c = pores.wet_cohesion(s, 10.0, C_CAP, 0.05)
    assert float(c[0]) == 10.0 and float(s[jnp.argmax(c)]) == pytest.approx(0.05, abs=0.005)
    assert float(jnp.max(c)) == pytest.approx(10.0 + C_CAP, rel=1e-4)
    assert float(c[-1]) - 10.0 < 1e-5 * C_CAP


@pytest.mark.parametrize("backend", ["jax", "numba"])
def test_the_interface_drag_conserves_momentum_and_slows_the_relative_motion(backend):
    """Σ m a = 0 over a jittered mixed block (sand with absorbed water counts with its wet mass),
    each particle is pulled towards the other material's velocity, and the backends agree."""
    from test_porous import _mixed

    s, nbr, cfg = _mixed(seed=3)
    cfg = cfg.replace(backend=backend)
    rng = np.random.default_rng(3)
    v = jnp.where((s.kind == WATER)[:, None], 0.3, 0.0) + 0.01 * rng.normal(size=s.x.shape)
    s = s._replace(v=v.astype(jnp.float32), rho=jnp.where(s.alive, 1300.0, 0.0))
    params = make_params(sand=dict(porosity=0.4, drag=50.0))
    acc = jax.jit(lambda s, n: coupling.drag_acceleration(s, n, params, cfg))(s, nbr)
    mass = jnp.where(s.kind == SAND, s.mass + s.absorbed, s.mass)
    momentum = jnp.sum(mass[:, None] * acc, axis=0)
    scale = jnp.sum(mass[:, None] * jnp.abs(acc), axis=0)
    assert float(jnp.max(jnp.abs(momentum) / scale)) < 1e-5
    water = np.asarray(s.kind == WATER)
    sand = np.asarray(s.kind == SAND)
    assert np.mean(np.asarray(acc)[water, 0]) < 0 < np.mean(np.asarray(acc)[sand, 0])
    if backend == "numba":
        ref = coupling.drag_acceleration(s, nbr, params, cfg.replace(backend="jax"))
        np.testing.assert_allclose(np.asarray(acc), np.asarray(ref), rtol=1e-4, atol=1e-6)


def test_water_around_a_damp_wall_soaks_it_and_it_slumps():
    """Acceptance (d), second part: the damp wall stands in a pool 8 cm deep on both sides while
    the sand lets no water in (κ = 1e-13 m²); at κ = 1e-9 m² it drinks the pool, its capillary
    cohesion goes, and it slumps. One compiled run for both (κ a traced leaf)."""
    from jaxsand.core.params import with_leaf

    scene = wall_scene(0.05)
    scene["neighbors"]["wall_capacity"] = 400
    scene["body"] += [
        {"material": "water", "shape": "box", "lower": [0.0, 0.0], "upper": [0.13, 0.08]},
        {"material": "water", "shape": "box", "lower": [0.17, 0.0], "upper": [0.3, 0.08]},
    ]
    sc = load_scene(scene)
    out = {}
    for kappa in (1e-13, 1e-9):
        params = with_leaf(sc.params, "sand.permeability", kappa)
        state, nbrs, _ = ro.initialize_jit(sc.state, params, sc.cfg)
        final, _, diag = ro.advance_jit(state, nbrs, params, sc.cfg, sc.steps_per_frame * 4)
        check(diag, sc.cfg)
        sand = np.asarray(final.kind) == SAND
        z = np.sort(np.asarray(final.x)[sand][:, 1])
        out[kappa] = (float(np.mean(z[-4:]) + 0.5 * DX) / HEIGHT,
                      float(np.mean(np.asarray(final.saturation)[sand])))  # fmt: skip
    print(out)
    (top_tight, s_tight), (top_wet, s_wet) = out[1e-13], out[1e-9]
    assert s_tight < 0.1 and top_tight > 0.97
    assert s_wet > 0.5 and top_wet < 0.85
