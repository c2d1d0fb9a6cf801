"""A saturated sand column under a head (porous issue, acceptance c): the constant-head permeameter.

A column of sand, its grains held in place (the permeameter's packed sample), saturated, between
two porous plates: the top band of rows is held at the pore pressure of a head H_w of water above
the sample, p = ρ_w g H_w (a pore fill s* with k_p (s*^7 − 1) = p, eq. 25), the bottom band at
p = 0 (the outlet at ambient pressure). The porous stage's own fields and exchange
(``porous.porous_fields``, ``porous.exchange``) move the pore water; the plates take and give
what reaches them. At steady state Darcy's law with gravity (eqs. 26–27) gives the flux

    ρ_w q = ρ_w (κ/μ) λ (ΔΦ/L),   ΔΦ = p_top + ρ_w g L,   Φ = p − Ψ + ρ_w g z,

with L the length between the plates' inner rows (where their pressures are held: a particle's
value is its centre's) and λ the factor of the model's Laplacian along the flow (0.98 in a full
support, ``test_porous_imbibition.strip_rows``): the classical (κ/μ)(ΔP/L) with ΔP the head
difference H_w + L in pressure units. Measured in the columns away from the side walls, whose
rows lack the neighbors behind the wall (the exchange has no images).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_porous_imbibition import strip_rows

from jaxsand import load_scene
from jaxsand.core.params import with_leaf
from jaxsand.core.state import SAND
from jaxsand.physics import porous
from jaxsand.physics.pores import PORE_GAMMA
from jaxsand.sph import neighbors

DX = 0.01
COLUMNS, ROWS, PLATE = 16, 28, 4  # the sample's width and height in spacings; rows per plate
RHO_W, G = 1000.0, 9.81
KAPPA, MU, K_P = 1e-9, 1e-3, 300.0  # [m²], [Pa s], the default pore modulus [Pa]
DT = 2e-4  # [s]: a diffusion number of about 0.2
HEADS = (0.0, 0.1)  # [m] of water above the sample

pytestmark = pytest.mark.xdist_group("porous_darcy")  # one worker runs the cached runs once


def permeameter_scene() -> dict:
    """The sample: a box of sand filling the column's width, ROWS spacings tall."""
    return {
        "domain": {
            "dim": 2,
            "lower": [0.0, 0.0],
            "upper": [COLUMNS * DX, (ROWS + 4) * DX],
            "spacing": DX,
        },  # fmt: skip
        "time": {"duration": 1.0, "frame_every": 0.1},
        "sand": {"porosity": 0.4, "permeability": KAPPA, "pore_modulus": K_P},
        "neighbors": {"backend": "jax"},
        "body": [
            {
                "material": "sand",
                "shape": "box",
                "lower": [0.0, 0.0],
                "upper": [COLUMNS * DX, ROWS * DX],
            }
        ],  # fmt: skip
    }


class Permeameter(NamedTuple):
    """A run's outcome: flux_in and flux_out (ρ_w q out of the top plate and into the bottom one,
    per unit width of the middle columns, mean over the last quarter of the run [kg/(m² s)]),
    law (ρ_w (κ/μ) ΔΦ/L between the plates' inner rows), local (ρ_w (κ/μ) |dΦ/dz| of the interior's
    fitted gradient), z [n] and pot [n] (the interior's heights and potentials at the end),
    fill_top (s* of the top plate), L [m]."""

    flux_in: float
    flux_out: float
    law: float
    local: float
    z: np.ndarray
    pot: np.ndarray
    fill_top: float
    L: float


@functools.lru_cache(maxsize=1)
def _sample():
    """(scene, cfg with DT, nbr, the compiled run): ``run(state, params, held, plates, steps)``
    scans ``steps`` exchanges, each followed by the plates' reset to ``held``, and returns the
    state and the mass the bottom plate took and the top plate gave per step over the middle
    columns, and the largest diffusion number. One compilation for every head and κ."""
    scene = load_scene(permeameter_scene())
    cfg = dataclasses.replace(scene.cfg, dt=DT)
    nbr = neighbors.build(scene.state.x, scene.state.alive, cfg).nbr
    x = np.asarray(scene.state.x)
    middle = jnp.asarray((x[:, 0] > 4 * DX) & (x[:, 0] < (COLUMNS - 4) * DX))
    bottom = jnp.asarray(x[:, 1] < 0.5 * ROWS * DX)

    def step(params, held, plates, st, _):
        f = porous.porous_fields(st, nbr, params, cfg)
        ex = porous.exchange(st, nbr, f, params, cfg)
        taken = jnp.where(plates & middle, ex.absorbed - held, 0.0)  # < 0 where a plate gave
        st = st._replace(absorbed=jnp.where(plates, held, ex.absorbed))
        out = jnp.sum(jnp.where(bottom, taken, 0.0))
        return st, (out, -jnp.sum(jnp.where(bottom, 0.0, taken)), ex.diffusion)

    @functools.partial(jax.jit, static_argnums=4)
    def run(state, params, held, plates, steps):
        body = functools.partial(step, params, held, plates)
        return jax.lax.scan(body, state, None, length=steps)

    return scene, cfg, nbr, run


def run_permeameter(head: float, kappa: float = KAPPA, steps: int = 3000) -> Permeameter:
    """The permeameter under a head ``head`` [m] of water, ``steps`` steps of DT from the
    pressure linear between the plates (the transient is then the plates' boundary layers)."""
    scene, cfg, nbr, run = _sample()
    params = with_leaf(scene.params, "sand.permeability", kappa)
    s = scene.state
    sand = np.asarray(s.kind) == SAND
    x, z = np.asarray(s.x)[:, 0], np.asarray(s.x)[:, 1]
    top = sand & (z > (ROWS - PLATE) * DX)
    bottom = sand & (z < PLATE * DX)
    middle = (x > 4 * DX) & (x < (COLUMNS - 4) * DX)
    capacity = np.asarray(porous.porous_fields(s, nbr, params, cfg).capacity)
    p_top = RHO_W * G * head
    fill_top = (1.0 + p_top / K_P) ** (1.0 / PORE_GAMMA)  # k_p (s*^7 − 1) = p_top
    z_lo, z_hi = (PLATE - 0.5) * DX, (ROWS - PLATE + 0.5) * DX  # the plates' inner rows
    p0 = np.clip(p_top * (z - z_lo) / (z_hi - z_lo), 0.0, p_top)
    fill0 = np.where(top, fill_top, np.where(bottom, 1.0, (1.0 + p0 / K_P) ** (1 / PORE_GAMMA)))
    absorbed = jnp.asarray(np.where(sand, fill0 * capacity, 0.0), s.absorbed.dtype)
    plates = jnp.asarray(top | bottom)
    s, (out_mass, in_mass, diffusion) = run(
        s._replace(absorbed=absorbed), params, jnp.where(plates, absorbed, 0.0), plates, steps
    )
    assert float(jnp.max(diffusion)) < cfg.porous.max_diffusion
    width = np.sum(top & middle) / PLATE * DX
    last = steps // 4
    flux_out = float(np.mean(np.asarray(out_mass)[-last:])) / (DT * width)
    flux_in = float(np.mean(np.asarray(in_mass)[-last:])) / (DT * width)
    pot = np.asarray(porous.porous_fields(s, nbr, params, cfg).pot)
    inner = middle & ~top & ~bottom & sand
    slope = np.polyfit(z[inner], pot[inner], 1)[0]
    length = z_hi - z_lo
    law = RHO_W * (kappa / MU) * (p_top + RHO_W * G * length) / length
    local = RHO_W * (kappa / MU) * abs(slope)
    return Permeameter(flux_in, flux_out, law, local, z[inner], pot[inner], fill_top, length)


@pytest.fixture(scope="module")
def runs():
    return {head: run_permeameter(head) for head in HEADS}


@pytest.mark.parametrize("head", HEADS)
def test_a_saturated_column_passes_the_darcy_flux_of_its_head(runs, head):
    r = runs[head]
    # steady: what the top plate gives the bottom one takes, to 1 %
    assert r.flux_in == pytest.approx(r.flux_out, rel=0.01)
    # Darcy's law between the plates, (κ/μ)(ΔP/L), within 5 % (REFERENCES.md §6)
    assert r.flux_out == pytest.approx(r.law, rel=0.05), (r.flux_out, r.law)
    # the model's law: λ (κ/μ) dΦ/dz, with the interior's own gradient of Φ, within 3 %
    lam = strip_rows(rows=15)[0][7]
    assert r.flux_out == pytest.approx(lam * r.local, rel=0.03), (r.flux_out, lam * r.local)
    # the interior's potential is linear in z (a uniform flux through a uniform sample)
    fit = np.polyval(np.polyfit(r.z, r.pot, 1), r.z)
    assert np.max(np.abs(r.pot - fit)) < 0.03 * (r.pot.max() - r.pot.min())
    assert r.fill_top > 1.0 or head == 0.0  # the head is carried as compressed pore water


def test_the_flux_grows_with_the_head_and_in_proportion_to_permeability(runs):
    # ΔP/L: a head of 0.1 m over L = 0.21 m adds nearly half to gravity's unit gradient
    ratio = runs[HEADS[1]].flux_out / runs[HEADS[0]].flux_out
    assert ratio == pytest.approx(runs[HEADS[1]].law / runs[HEADS[0]].law, rel=0.03)
    tenth = run_permeameter(HEADS[1], kappa=KAPPA / 10, steps=8000)  # its transient is slower
    assert tenth.flux_in == pytest.approx(tenth.flux_out, rel=0.02)
    assert tenth.flux_out == pytest.approx(runs[HEADS[1]].flux_out / 10, rel=0.05)
