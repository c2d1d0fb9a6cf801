"""Weakly compressible SPH for water (thesis sections 3.1–3.2).

Pairwise terms are written for one (i, j) pair of row-aligned arrays, so that ``pair_sum`` can loop
over neighbor slots. Every pair term is antisymmetric in i and j (shooting–gathering averages of
kernel and gradient), so the internal forces obey Newton's third law and conserve momentum.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from . import kernels, native
from .boundary import (
    Images,
    find_images,
    image_density,
    image_pressure_acceleration,
    wall_viscous_acceleration,
)
from .neighbors import FAR, pad, pair_sum
from .params import Config, Params
from .state import SAND, WATER, State


class Pair(NamedTuple):
    """Geometry of a pair, row-aligned: x_ij [.., d], r [..], kernel W̄ and gradient factor F̄."""

    x_ij: jnp.ndarray
    r2: jnp.ndarray
    w: jnp.ndarray
    f: jnp.ndarray
    h: jnp.ndarray


def pair_geometry(x_i, x_j, h_i, h_j, dim: int, uniform: float | None = None) -> Pair:
    """x_ij = x_i − x_j, r², W̄_ij and F̄_ij (∇W̄_ij = F̄_ij x_ij), and h̄ = (h_i + h_j)/2.

    ``uniform``: the one support radius of every particle (Config.uniform_support), a constant;
    h_i and h_j are then ignored and a single kernel is evaluated.
    """
    x_ij = x_i - x_j
    r2 = jnp.sum(x_ij * x_ij, axis=-1)
    r = jnp.sqrt(r2 + 1e-20)
    if uniform is not None:
        w, f = kernels.w_and_grad_factor(r, uniform, dim)
        return Pair(x_ij=x_ij, r2=r2, w=w, f=f, h=jnp.full_like(r2, uniform))
    return Pair(
        x_ij=x_ij,
        r2=r2,
        w=kernels.w_sym(r, h_i, h_j, dim),
        f=kernels.grad_w_sym_factor(r, h_i, h_j, dim),
        h=0.5 * (h_i + h_j),
    )


def _uniform(cfg: Config) -> float | None:
    return cfg.support if cfg.uniform_support else None


def safe_support(state: State) -> jnp.ndarray:
    """[C] support radii with free slots set to 1, so no gradient of a masked slot is NaN."""
    return jnp.where(state.alive, state.h, 1.0)


def rest_density(state: State, params: Params) -> jnp.ndarray:
    """[C] rest density of each slot's material: water's ρ0, sand's ρ_s0 (water's on free slots)."""
    return jnp.where(state.kind == SAND, params.sand_density, params.water_density)


def wall_images(state: State, cfg: Config) -> Images:
    """The wall images of the particles of ``state`` (``boundary.find_images``)."""
    return find_images(state.x, state.alive, safe_support(state), cfg)


def density_sum(x, h, mass, nbr, images: Images, cfg: Config) -> jnp.ndarray:
    """Thesis eq. (6): Σ_j m_j W̄(x_ij) over the neighbors, i itself and the wall images
    (``boundary.image_density``). x [C, d]; h (``safe_support``), mass [C]; nbr [C, K]. [C]"""
    uniform = cfg.uniform_support
    own = (x, None if uniform else h)
    other = (pad(x, FAR), None if uniform else pad(h, 1.0), pad(mass, 0.0))

    def term(o, t):
        g = pair_geometry(o[0], t[0], o[1], t[1], cfg.dim, _uniform(cfg))
        return t[2] * g.w

    rho = pair_sum(term, nbr, own, other, cfg.pair_loop)
    rho = rho + mass * kernels.w(0.0, h, cfg.dim)
    return rho + image_density(x, h, mass, nbr, images, cfg)


_density_sum_compiled = native.compiled(density_sum, native.density, n_diff=3)


def density_summation(state: State, params: Params, cfg: Config, images: Images | None = None):
    """Thesis eq. (6), ρ_i = Σ_j m_j W̄(x_ij) including i itself and the wall images
    (``density_sum``; a compiled loop under Config.pair_loop = "native"), the rest density on
    free slots. [C]. ``images`` defaults to ``wall_images(state)``."""
    images = wall_images(state, cfg) if images is None else images
    rho = _density_sum_compiled(state.x, safe_support(state), state.mass, state.nbr, images, cfg)
    return jnp.where(state.alive, rho, rest_density(state, params))


def tait_pressure(rho: jnp.ndarray, rho0, sound_speed, gamma: float) -> jnp.ndarray:
    """Thesis eq. (7), Becker & Teschner 2007: p = B((ρ/ρ0)^γ − 1), B = ρ0 c0²/γ.

    Negative pressure is clamped to zero (no tension at the free surface). [C] -> [C].
    """
    b = rho0 * sound_speed**2 / gamma
    return jnp.maximum(b * ((rho / rho0) ** gamma - 1.0), 0.0)


class PairSide(NamedTuple):
    """Per-particle inputs of the water pair terms, hoisted out of the pair loop. [C, ...] each
    (or [C+1, ...] padded for the neighbor side); h is None under Config.uniform_support.

    x, v [C, d]; h support; inv_rho = 1/ρ; pp = p/ρ²; mass.
    """

    x: jnp.ndarray
    v: jnp.ndarray
    h: jnp.ndarray | None
    inv_rho: jnp.ndarray
    pp: jnp.ndarray
    mass: jnp.ndarray


def pair_sides(x, v, h, rho, p, mass, cfg: Config) -> tuple[PairSide, PairSide]:
    """(own, other): the PairSide of every slot, and the same with the inert padding row (index C)
    appended. x, v [C, d]; h (``safe_support``), rho, p, mass [C]."""
    inv_rho = 1.0 / rho
    own = PairSide(
        x=x,
        v=v,
        h=None if cfg.uniform_support else h,
        inv_rho=inv_rho,
        pp=p * inv_rho * inv_rho,
        mass=mass,
    )
    fills = PairSide(x=FAR, v=0.0, h=1.0, inv_rho=1.0, pp=0.0, mass=0.0)
    other = PairSide(*[None if a is None else pad(a, f) for a, f in zip(own, fills, strict=True)])
    return own, other


def pair_side(state: State, rho, p, cfg: Config, padded: bool) -> PairSide:
    """The PairSide of every slot of ``state``; ``padded`` appends the padding row."""
    sides = pair_sides(state.x, state.v, safe_support(state), rho, p, state.mass, cfg)
    return sides[1] if padded else sides[0]


def pressure_acceleration(g: Pair, pp_i, pp_j, m_j):
    """Thesis eq. (4), the pressure force of particles of different radii, in the variational form
    a_i = −Σ_j m_j (p_i/ρ_i² + p_j/ρ_j²) ∇W̄_ij (Monaghan 1992): the exact gradient of the Tait
    energy of the summation density (6), so it conserves energy as well as momentum. At ρ_i = ρ_j
    the pair force is eq. (4)'s V_i V_j (p_i + p_j) ∇W̄_ij; eq. (4)'s literal half of that gives
    only half the pressure gradient (Σ_j V_j (p_j − p_i) ∇W̄_ij ≈ ∇p) and cannot hold a
    hydrostatic column. Returns the coefficient c with a_ij = c x_ij.
    """
    return -m_j * (pp_i + pp_j) * g.f


def viscosity_acceleration(g: Pair, inv_r2, mu, m_j, inv_rho_i, inv_rho_j):
    """Thesis eq. (5), a_i = (μ/ρ_i) Σ_j V_j (v_j − v_i) ∇²W̄_ij, with Morris et al. 1997's
    ∇²W̄_ij = 2 (x_ij·∇W̄_ij)/(r² + 0.01 h_s²) (h_s = h/2), the form of the Laplacian for kernels
    other than Müller's viscosity kernel. Returns c with a_ij = c (v_i − v_j) (c <= 0).
    """
    return 2.0 * mu * m_j * inv_rho_i * inv_rho_j * g.f * g.r2 * inv_r2


def artificial_viscosity_acceleration(g: Pair, vx, inv_r2, m_j, inv_rho_i, inv_rho_j, alpha, c0):
    """Monaghan 1992 artificial viscosity, the WCSPH stabiliser: a_i = −Σ_j m_j Π_ij ∇W̄_ij with
    Π_ij = −α c0 h_s μ_ij / ρ̄_ij, μ_ij = h_s min(v_ij·x_ij, 0)/(r² + 0.01 h_s²), h_s = h/2 and
    1/ρ̄_ij the mean of 1/ρ_i and 1/ρ_j. Returns c with a_ij = c x_ij.
    """
    hs = 0.5 * g.h
    mu_ij = hs * jnp.minimum(vx, 0.0) * inv_r2
    pi_ij = -alpha * c0 * mu_ij * 0.5 * (inv_rho_i + inv_rho_j)
    return -m_j * pi_ij * g.f


def surface_tension_acceleration(g: Pair, m_j, kappa, m_ref):
    """Becker & Teschner 2007 cohesion, a_i = −κ Σ_j (m_j/m_ref) x_ij W̄_ij with m_ref = ρ0 Δx^d the
    mass of a particle at the initial spacing: for equal masses their a_i = −(κ/m_i) Σ_j m_j x_ij
    W_ij, and the pair force m_i a_ij stays symmetric for unequal ones. Returns c, a_ij = c x_ij.
    """
    return -kappa * (m_j / m_ref) * g.w


def pair_acceleration(o: PairSide, t: PairSide, params: Params, cfg: Config) -> jnp.ndarray:
    """a_i contributed by neighbor j: eqs. (4), (5), artificial viscosity, surface tension.

    o, t: row-aligned PairSide of i and j. m_i a_ij = −m_j a_ji, so momentum is conserved.
    """
    g = pair_geometry(o.x, t.x, o.h, t.h, cfg.dim, _uniform(cfg))
    v_ij = o.v - t.v
    vx = jnp.sum(v_ij * g.x_ij, axis=-1)
    inv_r2 = 1.0 / (g.r2 + kernels.ETA2 * (0.5 * g.h) ** 2)
    m_ref = params.water_density * cfg.spacing**cfg.dim
    cx = (
        pressure_acceleration(g, o.pp, t.pp, t.mass)
        + artificial_viscosity_acceleration(
            g,
            vx,
            inv_r2,
            t.mass,
            o.inv_rho,
            t.inv_rho,
            params.artificial_viscosity,
            params.sound_speed,
        )
        + surface_tension_acceleration(g, t.mass, params.surface_tension, m_ref)
    )
    cv = viscosity_acceleration(g, inv_r2, params.viscosity, t.mass, o.inv_rho, t.inv_rho)
    return cx[..., None] * g.x_ij + cv[..., None] * v_ij


def water_acceleration_terms(x, v, h, rho, p, mass, params: Params, nbr, images: Images, cfg):
    """[C, d] Σ_j ``pair_acceleration`` over the neighbors, the pressure of the wall images
    (``boundary.image_pressure_acceleration``) and the walls' viscosity
    (``boundary.wall_viscous_acceleration``). x, v [C, d]; h (``safe_support``), rho, p,
    mass [C]; nbr [C, K]."""
    own, other = pair_sides(x, v, h, rho, p, mass, cfg)
    acc = pair_sum(
        lambda o, t: pair_acceleration(o, t, params, cfg), nbr, own, other, cfg.pair_loop
    )
    acc = acc + image_pressure_acceleration(x, h, rho, p, mass, nbr, images, cfg, params.gravity)
    return acc + wall_viscous_acceleration(
        x, v, h, rho, params.water_density, params.artificial_viscosity, params.sound_speed, cfg
    )


_water_acceleration_terms_compiled = native.compiled(
    water_acceleration_terms, native.acceleration, n_diff=7
)


def water_acceleration(
    state: State, rho, p, params: Params, cfg: Config, images: Images | None = None
) -> jnp.ndarray:
    """[C, d] acceleration of water particles from eqs. (4)–(5), artificial viscosity, surface
    tension and the walls (their images' pressure and viscosity): ``water_acceleration_terms``, a
    compiled loop under Config.pair_loop = "native". Zero on non-water slots. ``images``
    defaults to ``wall_images(state)``."""
    images = wall_images(state, cfg) if images is None else images
    acc = _water_acceleration_terms_compiled(
        state.x, state.v, safe_support(state), rho, p, state.mass, params, state.nbr, images, cfg
    )
    return jnp.where((state.kind == WATER)[:, None], acc, 0.0)
