"""Weakly compressible SPH for water (thesis sections 3.1–3.2): density, Tait pressure, forces.

Each equation is one pair formula (``jaxsand.core.formula``), called by the JAX pair sums and by
the compiled loops alike; the passes (``density``, ``water_acceleration``) are sums of terms that
gather a pair's scalars and call the formulas (``jaxsand.backends.pair_pass``). Every pair term is
antisymmetric in i and j (shooting–gathering averages of kernel and gradient), so the internal
forces obey Newton's third law and conserve momentum.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..backends import PassInputs, PassLists, Term
from ..boundary.images import Images, find_images
from ..boundary.walls import image_pressure, wall_geometry, wall_viscosity_term
from ..core.context import Context, stage
from ..core.diagnostics import MAX, OR, new_flag, set_if
from ..core.errors import needed
from ..core.formula import F, formula, maximum, minimum
from ..core.params import Config, Params
from ..core.state import SAND, WATER, State
from ..core.sweep import if_present
from ..sph.kernels import ETA2
from ..sph.pairs import pair_pass


def safe_support(state: State) -> jnp.ndarray:
    """[C] support radii with free slots set to 1, so no gradient of a masked slot is NaN."""
    return jnp.where(state.alive, state.h, 1.0)


def wall_images(state: State, cfg: Config) -> Images:
    """The wall images of the particles of ``state`` (``boundary.images.find_images``)."""
    return find_images(state.x, state.alive, safe_support(state), cfg)


def rest_density(state: State, params: Params) -> jnp.ndarray:
    """[C] rest density of each slot's material: water's ρ0, sand's ρ_s0 (water's on free slots)."""
    return jnp.where(state.kind == SAND, params.sand.density, params.water.density)


# ---------------------------------------------------------------------------------------------
# the formulas


@formula
def tait_pressure(rho, rho0, sound_speed, gamma):
    """Thesis eq. (7), Becker & Teschner 2007: p = B((ρ/ρ0)^γ − 1), B = ρ0 c0²/γ.

    Negative pressure is clamped to zero (no tension at the free surface)."""
    b = rho0 * sound_speed**2 / gamma
    return maximum(b * ((rho / rho0) ** gamma - F(1.0)), F(0.0))


@formula
def density_contribution(m_j, w):
    """Thesis eq. (6): neighbor j's share m_j W̄_ij of the summation density ρ_i."""
    return m_j * w


@formula
def inverse_r2(r2, hbar):
    """1/(r² + η (h̄/2)²), η = kernels.ETA2: the regularised 1/r² of the viscous terms."""
    hs = F(0.5) * hbar
    return F(1.0) / (r2 + F(ETA2) * (hs * hs))


@formula
def pressure_acceleration(f, pp_i, pp_j, m_j):
    """Thesis eq. (4), the pressure force of particles of different radii, in the variational form
    a_i = −Σ_j m_j (p_i/ρ_i² + p_j/ρ_j²) ∇W̄_ij (Monaghan 1992): the exact gradient of the Tait
    energy of the summation density (6), so it conserves energy as well as momentum. At ρ_i = ρ_j
    the pair force is eq. (4)'s V_i V_j (p_i + p_j) ∇W̄_ij; eq. (4)'s literal half of that gives
    only half the pressure gradient and cannot hold a hydrostatic column. pp = p/ρ². Returns c
    with a_ij = c x_ij."""
    return -m_j * (pp_i + pp_j) * f


@formula
def viscosity_acceleration(f, r2, inv_r2, mu, m_j, inv_rho_i, inv_rho_j):
    """Thesis eq. (5), a_i = (μ/ρ_i) Σ_j V_j (v_j − v_i) ∇²W̄_ij, with Morris et al. 1997's
    ∇²W̄_ij = 2 (x_ij·∇W̄_ij)/(r² + 0.01 h_s²) (h_s = h/2), the form of the Laplacian for kernels
    other than Müller's viscosity kernel. Returns c with a_ij = c (v_i − v_j) (c <= 0)."""
    return F(2.0) * mu * m_j * inv_rho_i * inv_rho_j * f * r2 * inv_r2


@formula
def artificial_viscosity_acceleration(f, hbar, vx, inv_r2, m_j, inv_rho_i, inv_rho_j, alpha, c0):
    """Monaghan 1992 artificial viscosity, the WCSPH stabiliser: a_i = −Σ_j m_j Π_ij ∇W̄_ij with
    Π_ij = −α c0 h_s μ_ij / ρ̄_ij, μ_ij = h_s min(v_ij·x_ij, 0)/(r² + 0.01 h_s²), h_s = h̄/2 and
    1/ρ̄_ij the mean of 1/ρ_i and 1/ρ_j. Returns c with a_ij = c x_ij."""
    hs = F(0.5) * hbar
    mu_ij = hs * minimum(vx, F(0.0)) * inv_r2
    pi_ij = -alpha * c0 * mu_ij * F(0.5) * (inv_rho_i + inv_rho_j)
    return -m_j * pi_ij * f


@formula
def surface_tension_acceleration(w, m_j, kappa, m_ref):
    """Becker & Teschner 2007 cohesion, a_i = −κ Σ_j (m_j/m_ref) x_ij W̄_ij with m_ref = ρ0 Δx^d
    the mass of a particle at the initial spacing: for equal masses their a_i = −(κ/m_i) Σ_j m_j
    x_ij W_ij, and the pair force m_i a_ij stays symmetric for unequal ones. Returns c,
    a_ij = c x_ij."""
    return -kappa * (m_j / m_ref) * w


# ---------------------------------------------------------------------------------------------
# the terms: a pair's scalars gathered, the formulas called


class WaterSide(NamedTuple):
    """Per-particle scalars of the water terms, [C] each: support h, density rho, pressure p,
    inv_rho = 1/ρ, pp = p/ρ², mass (zero on particles whose share does not count)."""

    h: jnp.ndarray
    rho: jnp.ndarray
    p: jnp.ndarray
    inv_rho: jnp.ndarray
    pp: jnp.ndarray
    mass: jnp.ndarray


def water_side(h, rho, p, mass) -> WaterSide:
    """The WaterSide of supports h (``safe_support``), densities, pressures and masses [C]."""
    inv_rho = 1.0 / rho
    return WaterSide(h=h, rho=rho, p=p, inv_rho=inv_rho, pp=p * inv_rho * inv_rho, mass=mass)


class DensitySide(NamedTuple):
    """mass [C]: the per-particle scalar of the density terms."""

    mass: jnp.ndarray


class WaterCoefficients(NamedTuple):
    """The traced constants of the water terms: viscosity μ, artificial_viscosity α, sound_speed
    c0, surface_tension κ, m_ref = ρ0 Δx^d, gravity g, rho0 = ρ0 (all scalars)."""

    viscosity: jnp.ndarray
    artificial_viscosity: jnp.ndarray
    sound_speed: jnp.ndarray
    surface_tension: jnp.ndarray
    m_ref: jnp.ndarray
    gravity: jnp.ndarray
    rho0: jnp.ndarray


def coefficients(params: Params, cfg: Config) -> WaterCoefficients:
    """The WaterCoefficients of ``params``."""
    w = params.water
    return WaterCoefficients(
        viscosity=w.viscosity,
        artificial_viscosity=w.artificial_viscosity,
        sound_speed=params.sound_speed,
        surface_tension=w.surface_tension,
        m_ref=w.density * cfg.spacing**cfg.dim,
        gravity=params.gravity,
        rho0=w.density,
    )


@formula
def density_term(i, j, r2, vx, w, f, hbar, side, coef):
    """Eq. (6) over the neighbor list (``density_contribution``)."""
    return density_contribution(side.mass[j], w)


@formula
def image_density_term(i, j, r2, w, f, hbar, z_j, z_image, side, coef):
    """Eq. (6) over the wall images: Σ_j' m_j W̄(x_i − R x_j)."""
    return density_contribution(side.mass[j], w)


@formula
def water_pair_term(i, j, r2, vx, w, f, hbar, side, coef):
    """a_i contributed by neighbor j, (c_x, c_v) with a_ij = c_x x_ij + c_v v_ij: eqs. (4), (5),
    artificial viscosity and surface tension. m_i a_ij = −m_j a_ji: momentum is conserved."""
    inv_r2 = inverse_r2(r2, hbar)
    m_j = side.mass[j]
    cx = (
        pressure_acceleration(f, side.pp[i], side.pp[j], m_j)
        + artificial_viscosity_acceleration(
            f,
            hbar,
            vx,
            inv_r2,
            m_j,
            side.inv_rho[i],
            side.inv_rho[j],
            coef.artificial_viscosity,
            coef.sound_speed,
        )  # fmt: skip
        + surface_tension_acceleration(w, m_j, coef.surface_tension, coef.m_ref)
    )
    cv = viscosity_acceleration(
        f, r2, inv_r2, coef.viscosity, m_j, side.inv_rho[i], side.inv_rho[j]
    )
    return cx, cv


@formula
def image_pressure_term(i, j, r2, w, f, hbar, z_j, z_image, side, coef):
    """Eq. (4) against the wall image j' of j, with the image's pressure ``image_pressure``:
    −m_j (p_i/ρ_i² + p_j'/ρ_j²) ∇W̄(x_i − R x_j). Returns c_x."""
    p_image = image_pressure(side.p[j], side.rho[j], z_j, z_image, coef.gravity)
    return pressure_acceleration(f, side.pp[i], p_image * side.inv_rho[j] * side.inv_rho[j],
                                 side.mass[j])  # fmt: skip


# ---------------------------------------------------------------------------------------------
# the passes

density_pass = pair_pass(
    Term("neighbors", density_term, include_self=True), Term("images", image_density_term)
)
acceleration_pass = pair_pass(
    Term("neighbors", water_pair_term, vector=True),
    Term("images", image_pressure_term, vector=True),
    Term("walls", wall_viscosity_term, vector=True),
)
image_pressure_pass = pair_pass(Term("images", image_pressure_term, vector=True))
pair_acceleration_pass = pair_pass(Term("neighbors", water_pair_term, vector=True))


def density(state: State, nbr, images: Images, params: Params, cfg: Config) -> jnp.ndarray:
    """Thesis eq. (6), ρ_i = Σ_j m_j W̄(x_ij) over the neighbors, i itself and the wall images;
    the rest density on free slots. nbr [C, K]. [C]"""
    inputs = PassInputs(state.x, None, safe_support(state), DensitySide(state.mass), ())
    rho = density_pass(inputs, PassLists(nbr, images), cfg)
    return jnp.where(state.alive, rho, rest_density(state, params))


def pressure(state: State, rho, params: Params, cfg: Config) -> jnp.ndarray:
    """[C] eq. (7) with each slot's rest density (``rest_density``)."""
    return tait_pressure(rho, rest_density(state, params), params.sound_speed, cfg.gamma)


def water_acceleration(state: State, nbr, images: Images, rho, p, params: Params, cfg: Config):
    """[C, d] acceleration of every water particle from its neighbors (water and sand) by eqs.
    (4)–(5), artificial viscosity and surface tension, from the pressure of the wall images and
    from the walls' viscosity (zero on the other rows). rho, p [C]."""
    side = water_side(safe_support(state), rho, p, state.mass)
    inputs = PassInputs(state.x, state.v, side.h, side, coefficients(params, cfg))
    lists = PassLists(nbr, images, wall_geometry(cfg), rows=state.kind == WATER)
    return acceleration_pass(inputs, lists, cfg)


def pair_acceleration(state: State, nbr, rho, p, mass_j, params: Params, cfg: Config, rows=None):
    """[C, d] Σ_j of ``water_pair_term`` alone, with the masses ``mass_j`` [C] on the neighbor
    side (the sand–water coupling reads it with water's masses only), at the particles ``rows``
    [C] bool (None: all; zero elsewhere)."""
    side = water_side(safe_support(state), rho, p, mass_j)
    inputs = PassInputs(state.x, state.v, side.h, side, coefficients(params, cfg))
    return pair_acceleration_pass(inputs, PassLists(nbr, rows=rows), cfg)


def image_pressure_acceleration(state: State, nbr, images: Images, rho, p, mass, params, cfg):
    """[C, d] the images' share of eq. (4) alone (``image_pressure_term``), with the masses
    ``mass`` [C] (zero on particles whose images do not count)."""
    side = water_side(safe_support(state), rho, p, mass)
    inputs = PassInputs(state.x, None, side.h, side, coefficients(params, cfg))
    return image_pressure_pass(inputs, PassLists(nbr, images), cfg)


# ---------------------------------------------------------------------------------------------
# the stages


class DensityReport(NamedTuple):
    """The densities stage's diagnostics: flags; wall_images, the image rows a step needed;
    max_compression, the largest ρ/ρ0 − 1 of a water particle."""

    flags: jnp.ndarray
    wall_images: jnp.ndarray
    max_compression: jnp.ndarray

    REDUCE = {"flags": OR, "wall_images": MAX, "max_compression": MAX}


def _image_overflow(diag, cfg) -> str:
    need = needed(diag["densities"].wall_images)
    return (f"wall image overflow: {need} particle-wall images were needed but "
            f"neighbors.wall_capacity is {cfg.image_rows}; raise [neighbors] wall_capacity to at "
            f"least {need}")  # fmt: skip


IMAGE_OVERFLOW = new_flag("image overflow", _image_overflow)
WATER_LEFT_OUT = new_flag(
    "water left out",
    lambda diag, cfg: (
        "the state holds water but its Config was built without the water force pass "
        "(Config.water = False, as load_scene sets for scenes without water bodies or porous "
        "sand); build the Config with water=True"
    ),
)


def reads_summation_density(cfg: Config) -> bool:
    """Whether a step reads the summation density (6): water's equation of state does, and so
    does the clusters model's sand pressure. The elastoplastic law's volumes are those of the
    rest density (``physics.sand.elastoplastic``), so in a scene of that sand alone
    (Config.water False) the sum would go unread."""
    return cfg.water or (cfg.sand.enabled and cfg.sand.model == "clusters")


@stage("densities")
def densities_stage(ctx: Context):
    """The wall images, eq. (6) and eq. (7): ctx.images, state.rho, ctx.p. Where the step does
    not read the summation density (``reads_summation_density``), state.rho stays the rest
    density the scene gave it."""
    s, cfg, params = ctx.state, ctx.cfg, ctx.params
    images = wall_images(s, cfg)
    if reads_summation_density(cfg):
        rho = density(s, ctx.nbrs.nbr, images, params, cfg)
    else:
        rho = s.rho
    compression = jnp.where(s.kind == WATER, rho / params.water.density - 1.0, -1.0)
    report = DensityReport(
        flags=set_if(images.needed > cfg.image_rows, IMAGE_OVERFLOW)
        | set_if(jnp.any(s.kind == WATER) & (not cfg.water), WATER_LEFT_OUT),
        wall_images=images.needed,
        max_compression=jax.lax.stop_gradient(jnp.max(compression)),
    )
    p = pressure(s, rho, params, cfg)
    return ctx._replace(state=s._replace(rho=rho), images=images, p=p), report


@stage("water_forces")
def forces_stage(ctx: Context):
    """ctx.acc on water rows: ``water_acceleration`` (zero elsewhere; skipped without water, left
    out of the compiled step under Config.water = False)."""
    s = ctx.state
    water = s.kind == WATER
    if not ctx.cfg.water:
        return ctx._replace(acc=jnp.zeros_like(s.x)), None
    acc = if_present(
        jnp.any(water),
        lambda: water_acceleration(s, ctx.nbrs.nbr, ctx.images, s.rho, ctx.p, ctx.params, ctx.cfg),
        lambda: jnp.zeros_like(s.x),
        ctx.cfg,
    )
    return ctx._replace(acc=jnp.where(water[:, None], acc, 0.0)), None
