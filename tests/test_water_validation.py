"""Water against external references (the project's validation references, REFERENCES.md
§1–2); the dam-break data tables are in tests/data/ (see tests/data/README.md)."""

from __future__ import annotations

import functools
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from jaxsand import load_scene
from jaxsand import rollout as ro
from jaxsand.core.errors import raised
from jaxsand.physics import water
from jaxsand.physics.water import tait_pressure
from jaxsand.sph import kernels

DATA = Path(__file__).resolve().parent / "data"
pytestmark = pytest.mark.xdist_group("water_validation")  # one worker runs each cached case once


def _reference(name: str) -> np.ndarray:
    """A table of tests/data/ as [rows, columns] (the first line, the column names, skipped)."""
    return np.loadtxt(DATA / name, delimiter=",", skiprows=1)


def dam_break_scene(a: float, per_a: int) -> dict:
    """Martin & Moyce n² = 2 / Koshizuka & Oka: a column a wide and 2a high at the left wall."""
    return {
        "name": "dam_break_validation",
        "domain": {"dim": 2, "lower": [0.0, 0.0], "upper": [5 * a, 3 * a], "spacing": a / per_a},
        "time": {
            "duration": 3.0 / np.sqrt(2 * 9.81 / a),
            "frame_every": 0.5 / np.sqrt(2 * 9.81 / a),
        },
        "water": {"artificial_viscosity": 0.05},
        "body": [{"material": "water", "shape": "box", "lower": [0.0, 0.0], "upper": [a, 2 * a]}],
        "output": {"formats": [], "preview": False},
    }


@functools.cache
def dam_break_front(a: float = 0.1, per_a: int = 20) -> tuple[np.ndarray, np.ndarray, float]:
    """Front Z = z/a at T = t sqrt(2g/a) = 0.5, 1, ..., 3, and the largest compression."""
    scene = load_scene(dam_break_scene(a, per_a))
    s, nbrs, _ = ro.initialize_jit(scene.state, scene.params, scene.cfg)
    times, fronts, comp = [], [], 0.0
    for k in range(scene.n_frames):
        s, nbrs, diag = ro.advance_jit(s, nbrs, scene.params, scene.cfg, scene.steps_per_frame)
        assert raised(diag) == 0
        comp = max(comp, float(diag["densities"].max_compression))
        x = np.asarray(s.x)[np.asarray(s.alive)]
        times.append((k + 1) * scene.steps_per_frame * scene.cfg.dt * np.sqrt(2 * 9.81 / a))
        fronts.append(x[:, 0].max() / a)
    return np.array(times), np.array(fronts), comp


@pytest.mark.parametrize("data", ["martin_moyce_n2_2.csv", "koshizuka_oka.csv"])
def test_dam_break_front_within_ten_percent(data):
    ref = _reference(data)
    t, z, _ = dam_break_front()
    window = (t >= 1.0 - 1e-6) & (t <= 3.0 + 1e-6)
    assert window.sum() >= 4
    z_ref = np.interp(t[window], ref[:, 0], ref[:, 1])
    rel = z[window] / z_ref - 1.0
    assert np.all(np.abs(rel) <= 0.10), dict(zip(t[window].round(2), rel.round(3), strict=False))


def test_dam_break_front_advances_and_stays_nearly_incompressible():
    t, z, comp = dam_break_front()
    assert np.all(np.diff(z) > 0)
    assert comp < 0.03, comp  # c0 = 10 v_max keeps |ρ/ρ0 − 1| at a few per cent even at impact


@functools.cache
def settled_tank():
    """A 2D tank 0.3 m wide filled to H = 0.3 m, settled for 2 s under a light damping (the
    square lattice the column starts from is not its resting state: it rearranges, near 1.6–2 s
    along the free-slip side walls, and the damping takes out the energy that releases), then run
    free for 1 s."""
    depth, width, dx = 0.3, 0.3, 0.01
    scene = load_scene(
        {
            "name": "hydrostatic",
            "domain": {"dim": 2, "lower": [0.0, 0.0], "upper": [width, 0.45], "spacing": dx},
            "time": {"duration": 1.0, "frame_every": 0.05},
            "water": {"artificial_viscosity": 0.1},
            "body": [
                {"material": "water", "shape": "box", "lower": [0.0, 0.0], "upper": [width, depth]}
            ],
            "output": {"formats": [], "preview": False},
        }
    )
    cfg, params = scene.cfg, scene.params
    s, nbrs, _ = ro.initialize_jit(scene.state, params, cfg)
    settle = params._replace(damping=jnp.float32(5.0))
    n = scene.steps_per_frame
    for _ in range(40):  # 2 s of damped settling
        s, nbrs, diag = ro.advance_jit(s, nbrs, settle, cfg, n)
    energies = []
    for _ in range(20):  # 1 s without damping (same compiled function: only Params change)
        s, nbrs, diag = ro.advance_jit(s, nbrs, params, cfg, n)
        assert raised(diag) == 0
        energies.append(float(diag["boundaries"].kinetic_energy))
    return s, nbrs.nbr, params, cfg, depth, dx, np.array(energies)


def _kernel_average(s, nbr, cfg, field: np.ndarray) -> np.ndarray:
    """What a pressure probe reads at each particle: the kernel (Shepard) interpolation
    Σ_j V_j f_j W_ij / Σ_j V_j W_ij over the particle and its neighbors (V = m/ρ)."""
    nbr = np.asarray(nbr)
    x = np.vstack([np.asarray(s.x), np.full((1, cfg.dim), 1e6)])
    vol = np.append(np.asarray(s.mass) / np.asarray(s.rho), 0.0)
    f = np.append(field, 0.0)
    idx = np.hstack([np.arange(nbr.shape[0])[:, None], nbr])
    r = np.linalg.norm(x[idx] - x[:-1, None, :], axis=-1)
    w = vol[idx] * np.asarray(kernels.w(jnp.asarray(r), cfg.support, cfg.dim))
    den = np.sum(w, axis=1)
    return np.sum(w * f[idx], axis=1) / np.where(den > 0, den, 1.0)


def test_hydrostatic_pressure_profile():
    s, nbr, params, cfg, depth, dx, _ = settled_tank()
    alive = np.asarray(s.alive)
    rho0 = float(params.water.density)
    p_all = np.asarray(tait_pressure(s.rho, params.water.density, params.sound_speed, cfg.gamma))
    probe = _kernel_average(s, nbr, cfg, p_all)[alive]
    x, rho, p = np.asarray(s.x)[alive], np.asarray(s.rho)[alive], p_all[alive]
    depth = float(np.asarray(s.mass).sum()) / (rho0 * 0.3)  # the fill height, from the mass
    p_bottom = rho0 * 9.81 * depth
    ref = rho0 * 9.81 * (depth - x[:, 1])
    # more than two spacings from the walls and from the free surface
    inner = (x[:, 0] > 2 * dx) & (x[:, 0] < 0.3 - 2 * dx)
    far = inner & (x[:, 1] > 2 * dx) & (x[:, 1] < depth - 2 * dx)
    # the pressure field p(y) = ρ0 g (H − y) within 3 % of the bottom pressure ρ0 g H, read as a
    # probe reads it; single particles scatter about it by 2–3 % rms, and up to 12 % (WCSPH's
    # pressure noise: δp = c0² δρ, and c0² = 200 g H here)
    err_probe = np.abs(probe - ref)[far] / p_bottom
    err_particle = np.abs(p - ref)[far] / p_bottom
    assert err_probe.max() < 0.03, err_probe.max()
    assert np.sqrt(np.mean(err_particle**2)) < 0.03, np.sqrt(np.mean(err_particle**2))
    assert err_particle.max() < 0.15, err_particle.max()
    # row means, from the first layer at the floor to the surface, and the slope −ρ0 g
    ys, ps, refs = [], [], []
    for y0 in np.arange(0.0, depth - 2 * dx, dx):
        m = inner & (x[:, 1] >= y0) & (x[:, 1] < y0 + dx)
        ys.append(x[m, 1].mean())
        ps.append(p[m].mean())
        refs.append(ref[m].mean())
    ps, refs = np.array(ps), np.array(refs)
    assert np.max(np.abs(ps - refs)) < 0.04 * p_bottom, np.round((ps - refs) / p_bottom, 4)
    assert abs(ys[0] / dx - 0.5) < 0.1  # the first layer rests half a spacing above the floor
    slope = np.polyfit(ys, ps, 1)[0]
    assert slope == pytest.approx(-rho0 * 9.81, rel=0.03)
    # density error away from the walls and the free surface (whose kernel is cut)
    assert np.max(np.abs(rho[far] / rho0 - 1.0)) < 0.01


def test_hydrostatic_kinetic_energy_decays():
    *_, energies = settled_tank()
    assert energies[-3:].mean() < energies[:3].mean()
    assert energies.max() < 1e-3  # J: a resting tank of 27 kg stays at rest (v_rms < 9 mm/s)


def test_walls_conserve_energy():
    """Without viscosity the walls' images exchange energy but create none: kinetic + Tait +
    potential energy of a stirred tank stays constant."""
    scene = load_scene(
        {
            "name": "energy",
            "domain": {"dim": 2, "lower": [0.0, 0.0], "upper": [0.3, 0.3], "spacing": 0.01},
            "time": {"duration": 0.5, "frame_every": 0.05},
            "water": {"artificial_viscosity": 0.0, "viscosity": 0.0},
            "body": [
                {"material": "water", "shape": "box", "lower": [0.0, 0.0], "upper": [0.3, 0.2]}
            ],
            "output": {"formats": [], "preview": False},
        }
    )
    cfg, params = scene.cfg, scene.params
    rho0, c0, gamma, g = 1000.0, float(params.sound_speed), cfg.gamma, float(params.gravity)
    b = rho0 * c0**2 / gamma

    def energy(s, nbrs):
        a = np.asarray(s.alive)
        m = np.asarray(s.mass, np.float64)[a]
        images = water.wall_images(s, cfg)
        rho = water.density(s, nbrs.nbr, images, params, cfg)
        rho = np.maximum(np.asarray(rho, np.float64)[a], rho0)
        tait = b * ((rho / rho0) ** (gamma - 1) / (rho0 * (gamma - 1)) + 1 / rho)
        tait -= b * (1 / (rho0 * (gamma - 1)) + 1 / rho0)  # e(ρ) = ∫ p/ρ² dρ, zero at ρ0
        v = np.asarray(s.v, np.float64)[a]
        kinetic = 0.5 * np.sum(m * np.sum(v * v, axis=1))
        return kinetic, np.sum(m * tait) + np.sum(m * g * np.asarray(s.x, np.float64)[a, 1])

    s, nbrs, _ = ro.initialize_jit(scene.state, params, cfg)
    stir = 0.05 * np.random.default_rng(0).standard_normal(s.v.shape)  # m/s
    s = s._replace(v=jnp.where(s.alive[:, None], jnp.asarray(stir, jnp.float32), 0.0))
    kinetic0, rest = energy(s, nbrs)
    e0, drift = kinetic0 + rest, 0.0
    for _ in range(scene.n_frames):
        s, nbrs, diag = ro.advance_jit(s, nbrs, params, cfg, scene.steps_per_frame)
        assert raised(diag) == 0
        kinetic, rest = energy(s, nbrs)
        drift = max(drift, abs(kinetic + rest - e0))
    assert drift < 0.03 * kinetic0, (drift, kinetic0)
