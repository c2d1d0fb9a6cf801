"""Porous flow (thesis sections 3.4–3.5, after Lenaerts, Adams & Dutré 2008): sand absorbs, carries
and emits water.

Every sand particle i is porous: porosity φ_i from the local density (eq. 24), absorbed water
mass m_f,i (``State.absorbed``), saturation s_i = m_f,i/(ρ_w φ_i V_i) (eq. 21,
``State.saturation``), capillary potential Ψ_i (eqs. 22–23), pore pressure p_i (eq. 25), and the
flow potential Φ_i = p_i − Ψ_i + ρ_w g z_i whose differences drive Darcy's flow with gravity
(eqs. 26–27). One step of the porous stage (thesis fig. 3.7):

  A  sand–sand diffusion of absorbed mass (eqs. 28–30) as a pair exchange: the pair flux
     ``porous_pair_flux`` is antisymmetric, so what i loses j gains;
  B  absorption: a water particle next to sand acts as a saturated porous particle of porosity 1
     at ambient pressure (Φ = ρ_w g z) and gives its mass by the same flux; a water particle whose
     mass is (nearly) gone hands the rest to its sand neighbor with the most room and is
     released to the free pool;
  C  emission: sand whose potential exceeds a water neighbor's gives it mass by the same flux; a
     surface sand particle holding more than its pore volume with no water near emits a new water
     particle drawn from the free pool.

Before the explicit Euler update (eq. 30) every transfer is limited, pair by pair and
symmetrically, by what the giver holds and by the room of the taker ((s_max − s*) ρ_w φ V of
sand, s_max = PorousConfig.max_fill: full pores take more only as compressed pore water, whose
pressure (eq. 25) drives it on; a water particle may take at most its own mass in one step), so
no particle's saturation leaves [0, 1] through the exchange. Shapes: C slots, K neighbor slots,
d = cfg.dim. The per-particle equations (porosity, saturation, potentials, pore pressure, wet
sand) are in ``physics.pores``. Reconstructions of the symbols the thesis lost are in
docs/model_notes.md.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..backends import PassInputs, PassLists, Term
from ..core.context import Context, stage
from ..core.diagnostics import LAST, MAX, OR, SUM, new_flag, set_if
from ..core.errors import needed
from ..core.formula import F, formula, maximum, minimum
from ..core.params import Config, Params
from ..core.state import SAND, WATER, State, allocate, place, release
from ..core.sweep import shared_over_sweep
from ..sph.pairs import FAR, pad, pair_pass
from ..sph.tensor import safe_norm
from .pores import (
    PORE_GAMMA,
    capillary_potential,
    flow_potential,
    pore_capacity,
    pore_fill,
    pore_pressure,
    porosity,
    saturation,
)
from .water import DensitySide, density_pass, inverse_r2, safe_support, wall_images

FLOW_FLOOR = 1e-18  # [kg per step] wanted flows up to this are paid in full or not at all
PAYABLE = 1.0 - 1e-6  # the share of its holding a giver may pay in one step: the limited
# outflows' float32 sum exceeds the holding by rounding (some 1e-7 of it) where it pays it all
SURFACE_DENSITY = 0.9  # sand whose sand-only summation density is below this share of ρ_s0 is
# at a free surface (a kernel support partly empty), where case C may emit a new particle


# ---------------------------------------------------------------------------------------------
# the pair formulas


@formula
def porous_conductance(f, r2, inv_r2, vol_i, vol_j, active, kappa):
    """The geometric factor of eqs. (28)–(29): G_ij = V_i V_j (κ_i + κ_j)(−F̄ r²)/(r² + η h²) >= 0
    (Cleary & Monaghan 1999's Laplacian, x_ij·∇W̄_ij = F̄ r² < 0), with κ_i = κ_j = κ;
    ``active`` = 1 for a pair with sand in it, 0 for water–water. Symmetric in i and j
    [m^(2+2d)]."""
    return active * (vol_i * vol_j) * (F(2.0) * kappa) * (-f * r2 * inv_r2)


@formula
def porous_pair_flux(conductance, pot_i, pot_j, rho_over_mu):
    """Thesis eqs. (28)–(29), MODEL.md (reconstructed): the mass rate into i from j,
    ṁ_ij = (ρ_w/μ) G_ij (Φ_j − Φ_i), the SPH discretisation of ρ_w V_i ∇·((κ/μ)∇Φ), the
    divergence of Darcy's flux (eqs. 26–27). Antisymmetric: ṁ_ji = −ṁ_ij [kg/s]."""
    return rho_over_mu * conductance * (pot_j - pot_i)


@formula
def limited_transfer(q, give_i, take_i, give_j, take_j):
    """The pair flux q = ṁ_ij (into i) limited before the Euler update (eq. 30): by the share
    ``give`` of its outflow the giver can pay from what it holds and the share ``take`` of its
    inflow the taker has room for, min(give_j, take_i) when j gives, min(give_i, take_j) when i
    gives. The pair (j, i) gets −q with the same factor: antisymmetric."""
    return maximum(q, F(0.0)) * minimum(give_j, take_i) + minimum(q, F(0.0)) * minimum(
        give_i, take_j
    )


class PorousSide(NamedTuple):
    """Per-particle scalars of the porous terms, [C] each: vol (V = m/ρ_s0 on sand, m/ρ_w on
    water, 0 elsewhere), sand (1.0 on sand), pot (Φ), give and take (``limited_transfer``)."""

    vol: jnp.ndarray
    sand: jnp.ndarray
    pot: jnp.ndarray
    give: jnp.ndarray
    take: jnp.ndarray


class ColourSide(NamedTuple):
    """Per-particle scalars of the colour gradient, [C] each: vol (V), sand (1.0 on sand)."""

    vol: jnp.ndarray
    sand: jnp.ndarray


class PorousCoefficients(NamedTuple):
    """The traced constants of the porous terms: permeability κ, rho_over_mu = ρ_w/μ."""

    permeability: jnp.ndarray
    rho_over_mu: jnp.ndarray


@formula
def pair_conductance(i, j, r2, f, hbar, side, coef):
    """``porous_conductance`` of the pair (i, j) from the side arrays."""
    active = side.sand[i] + side.sand[j] - side.sand[i] * side.sand[j]
    inv_r2 = inverse_r2(r2, hbar)
    return porous_conductance(f, r2, inv_r2, side.vol[i], side.vol[j], active, coef.permeability)


@formula
def porous_flow_term(i, j, x0, x1, x2, r2, w, f, hbar, side, coef):
    """The unlimited pair flux ṁ_ij into i (``porous_pair_flux``) as its inflow max(ṁ_ij, 0) and
    its outflow max(−ṁ_ij, 0) (sums of non-negative parts: a particle that gives anything has an
    outflow above zero), and (ρ_w/μ) G_ij (summed over j and times ∂Φ_i/∂m_f,i, the rate of the
    explicit diffusion at i, whose product with Δt must stay below one for eq. (30) to be
    stable): a tensor term of three components."""
    g = pair_conductance(i, j, r2, f, hbar, side, coef)
    q = porous_pair_flux(g, side.pot[i], side.pot[j], coef.rho_over_mu)
    return maximum(q, F(0.0)), maximum(-q, F(0.0)), coef.rho_over_mu * g


@formula
def porous_transfer_term(i, j, r2, vx, w, f, hbar, side, coef):
    """The limited pair flux into i (``limited_transfer``)."""
    g = pair_conductance(i, j, r2, f, hbar, side, coef)
    q = porous_pair_flux(g, side.pot[i], side.pot[j], coef.rho_over_mu)
    return limited_transfer(q, side.give[i], side.take[i], side.give[j], side.take[j])


@formula
def sand_colour_gradient_term(i, j, r2, vx, w, f, hbar, side, coef):
    """∇c_i = Σ_j V_j ∇W̄_ij over the sand neighbors (c the sand's colour field), pointing into
    the sand; (c_x, c_v) with the contribution x_ij c_x."""
    return side.sand[j] * side.vol[j] * f, f * F(0.0)


flow_pass = pair_pass(Term("neighbors", porous_flow_term, width=3))
transfer_pass = pair_pass(Term("neighbors", porous_transfer_term))
colour_gradient_pass = pair_pass(Term("neighbors", sand_colour_gradient_term, vector=True))


# ---------------------------------------------------------------------------------------------
# the stage


class PorousReport(NamedTuple):
    """The porous stage's diagnostics: flags; absorbed (kg of water held in sand) and free_water
    (kg in water particles) after the last step; drawn_in, the water mass sand took from water
    particles (case B), and given_out, the mass water particles took from sand or were emitted
    with (case C), kg summed over steps; released, water particles absorbed whole, and emitted,
    new ones, summed over steps; max_saturation, the largest s; max_fill, the largest pore fill
    s* (above 1 where compaction squeezes full pores, ``pore_fill``); diffusion, the largest
    explicit diffusion number Δt·(∂ṁ_f/∂m_f); pool_short, the largest number of emissions
    one step could not place."""

    flags: jnp.ndarray
    absorbed: jnp.ndarray
    free_water: jnp.ndarray
    drawn_in: jnp.ndarray
    given_out: jnp.ndarray
    released: jnp.ndarray
    emitted: jnp.ndarray
    max_saturation: jnp.ndarray
    max_fill: jnp.ndarray
    diffusion: jnp.ndarray
    pool_short: jnp.ndarray

    REDUCE = {
        "flags": OR,
        "absorbed": LAST,
        "free_water": LAST,
        "drawn_in": SUM,
        "given_out": SUM,
        "released": SUM,
        "emitted": SUM,
        "max_saturation": MAX,
        "max_fill": MAX,
        "diffusion": MAX,
        "pool_short": MAX,
    }


def _pool_empty(diag, cfg) -> str:
    short = needed(diag["porous"].pool_short)
    return (f"porous emission found the free pool empty (or above porous max_emit = "
            f"{cfg.porous.max_emit}): {short} new water particles could not be placed and their "
            f"water stays in the sand; raise [domain] capacity (now {cfg.capacity})")  # fmt: skip


def _unstable(diag, cfg) -> str:
    number = float(jnp.max(diag["porous"].diffusion))
    return (f"porous diffusion is unstable: Δt·(∂ṁ_f/∂m_f) reached {number:.3g} > "
            f"{cfg.porous.max_diffusion}; lower [time] dt, [sand] permeability or "
            f"capillary_pressure")  # fmt: skip


POOL_EMPTY = new_flag("porous pool empty", _pool_empty)
DIFFUSION_UNSTABLE = new_flag("porous diffusion unstable", _unstable)


class PorousFields(NamedTuple):
    """The porous state of every slot at the start of a step (zero off sand unless said):
    vol [C] (V), capacity [C] (ρ_w φ V of the packing), fill [C] (s*, ``pore_fill``),
    saturation [C] (s), pore_pressure [C] (p), pot [C] (Φ, also on water), surface [C] bool
    (sand at a free surface), near [C] bool (sand, and the particles with sand within their
    support: the rows the exchange can change)."""

    vol: jnp.ndarray
    capacity: jnp.ndarray
    fill: jnp.ndarray
    saturation: jnp.ndarray
    pore_pressure: jnp.ndarray
    pot: jnp.ndarray
    surface: jnp.ndarray
    near: jnp.ndarray


def porous_fields(state: State, nbr, params: Params, cfg: Config) -> PorousFields:
    """Eqs. (21)–(25) and the flow potential at every slot: porosity from the sand-only summation
    density over the neighbors nbr [C, K] and the wall images (``water.density_pass``)."""
    sand, water = state.kind == SAND, state.kind == WATER
    sp, rho_w = params.sand, params.water.density
    vol = jnp.where(sand, state.mass / sp.density, jnp.where(water, state.mass / rho_w, 0.0))
    sand_mass = DensitySide(jnp.where(sand, state.mass, 0.0))
    inputs = PassInputs(state.x, None, safe_support(state), sand_mass, ())
    rho_sand = density_pass(inputs, PassLists(nbr, wall_images(state, cfg)), cfg)
    phi = porosity(rho_sand, sp.density, sp.porosity)
    capacity = jnp.where(sand, pore_capacity(rho_w, phi, vol), 0.0)
    fill = pore_fill(jnp.where(sand, state.absorbed, 0.0), capacity)
    s = saturation(fill)
    p = jnp.where(sand, pore_pressure(fill, sp.pore_modulus), 0.0)
    psi = capillary_potential(s, sp.capillary_pressure)
    z = state.x[:, cfg.dim - 1]
    pot_sand = flow_potential(p, psi, rho_w, params.gravity, z)
    pot_water = flow_potential(0.0, 0.0, rho_w, params.gravity, z)
    pot = jnp.where(sand, pot_sand, jnp.where(water, pot_water, 0.0))
    surface = sand & (rho_sand < SURFACE_DENSITY * sp.density)
    near = sand | (state.alive & (rho_sand > 0.0))
    return PorousFields(vol, capacity, fill, s, p, pot, surface, near)


class Exchange(NamedTuple):
    """``exchange``'s outcome: absorbed [C] (m_f after the step), mass [C] (water particles'
    masses after the step), diffusion [] (the largest explicit diffusion number)."""

    absorbed: jnp.ndarray
    mass: jnp.ndarray
    diffusion: jnp.ndarray


def _share(have, want):
    """min(1, have/want): the share of a wanted flow that is paid. A want at or below FLOW_FLOOR
    is paid in full where ``have`` covers it and not at all where it does not, so that no value
    or gradient divides by a vanishing want (1/want² overflows float32 below 1e-19)."""
    ok = want > FLOW_FLOOR
    ratio = jnp.minimum(have / jnp.where(ok, want, 1.0), 1.0)
    return jnp.where(ok, ratio, jnp.where(have >= want, 1.0, 0.0))


def exchange(state: State, nbr, fields: PorousFields, params: Params, cfg: Config) -> Exchange:
    """Cases A, B and C of the pair exchange (module docstring), one explicit Euler step (eq. 30):
    the unlimited pair fluxes, each particle's outflow and inflow, the shares the giver can pay
    (PAYABLE of what it holds: m_f on sand, its mass on water) and the taker can take (its room
    up to PorousConfig.max_fill on sand, its own mass on water), then the limited fluxes.
    nbr [C, K]."""
    sand, water = state.kind == SAND, state.kind == WATER
    dt = cfg.dt
    held = jnp.where(sand, state.absorbed, jnp.where(water, state.mass, 0.0))
    top = cfg.porous.max_fill * fields.capacity
    room = jnp.where(sand, jnp.maximum(top - state.absorbed, 0.0), held)
    ones = jnp.ones_like(held)
    side = PorousSide(fields.vol, sand.astype(held.dtype), fields.pot, ones, ones)
    coef = PorousCoefficients(
        params.sand.permeability, params.water.density / params.water.viscosity
    )
    lists = PassLists(nbr, rows=fields.near)  # no flux elsewhere
    h = safe_support(state)
    inflow, outflow, rate = flow_pass(PassInputs(state.x, None, h, side, coef), lists, cfg).T
    side = side._replace(give=_share(PAYABLE * held, dt * outflow), take=_share(room, dt * inflow))
    dm = dt * transfer_pass(PassInputs(state.x, None, h, side, coef), lists, cfg)
    sp = params.sand
    squeeze = PORE_GAMMA * sp.pore_modulus * jnp.maximum(fields.fill, 1.0) ** (PORE_GAMMA - 1.0)
    stiffness = (sp.capillary_pressure + squeeze) / jnp.where(
        sand, fields.capacity, 1.0
    )  # ∂Φ/∂m_f at the step's fill, an upper bound of it near s* = 1
    diffusion = jnp.max(jnp.where(sand, dt * rate * stiffness, 0.0))
    return Exchange(
        absorbed=jnp.where(sand, state.absorbed + dm, 0.0),
        mass=jnp.where(water, state.mass + dm, state.mass),
        diffusion=jax.lax.stop_gradient(diffusion),
    )


def light_water(state: State, params: Params, cfg: Config) -> jnp.ndarray:
    """[C] bool: the water particles lighter than PorousConfig.release_fraction of ρ_w Δx^d, which
    ``hand_over`` releases."""
    m_ref = params.water.density * cfg.spacing**cfg.dim
    return (state.kind == WATER) & (state.mass < cfg.porous.release_fraction * m_ref)


def emission_excess(state: State, fields: PorousFields, params: Params, cfg: Config):
    """(excess [C], over [C] bool): what surface sand holds beyond its pore volume, and where that
    is over PorousConfig.emit_fraction of ρ_w Δx^d (``emit`` emits there unless water is near)."""
    sand = state.kind == SAND
    m_ref = params.water.density * cfg.spacing**cfg.dim
    excess = jnp.where(sand, state.absorbed - fields.capacity, 0.0)
    return excess, fields.surface & (excess > cfg.porous.emit_fraction * m_ref)


def hand_over(state: State, nbr, capacity, params: Params, cfg: Config):
    """Case B's end: a water particle lighter than PorousConfig.release_fraction of ρ_w Δx^d hands
    its mass to the sand neighbor with the most free pore volume, where that neighbor has room
    for all that comes to it this step, and is released to the free pool (``state.release``).
    capacity [C] (ρ_w φ V). Returns (state, released count [], mass handed over [])."""
    c = state.capacity
    sand = state.kind == SAND
    light = light_water(state, params, cfg)
    room = jnp.where(sand, capacity - state.absorbed, -1.0)
    cand = pad(jax.lax.stop_gradient(room), -1.0)[nbr]  # [C, K]
    k = jnp.argmax(cand, axis=1)
    best = jnp.take_along_axis(nbr, k[:, None], axis=1)[:, 0]
    headed = light & (jnp.take_along_axis(cand, k[:, None], axis=1)[:, 0] > 0)
    target = jnp.where(headed, best, c)
    load = jnp.zeros(c + 1, state.mass.dtype).at[target].add(jnp.where(headed, state.mass, 0.0))
    ok = headed & pad(load[:c] <= room, False)[target]
    absorbed = state.absorbed.at[jnp.where(ok, best, c)].add(
        jnp.where(ok, state.mass, 0.0), mode="drop"
    )
    handed = jnp.sum(jnp.where(ok, state.mass, 0.0))
    state = release(state._replace(absorbed=absorbed), ok)
    return state, jnp.sum(ok).astype(jnp.int32), handed


def emit(state: State, nbrs, fields: PorousFields, params: Params, cfg: Config):
    """Case C where no water is near: a surface sand particle (``PorousFields.surface``) with no
    water neighbor, holding more than its pore volume by over PorousConfig.emit_fraction of
    ρ_w Δx^d, emits the excess as a new water particle one spacing out along the sand's outward
    normal (−∇c), with its velocity; the particle is drawn from the free pool
    (``state.allocate``) and the neighbor list is marked for a rebuild. A request the pool cannot
    serve keeps its water. Returns (state, nbrs, emitted [], short [], mass emitted [])."""
    c = state.capacity
    sand, water = state.kind == SAND, state.kind == WATER
    nbr = nbrs.nbr
    excess, over = emission_excess(state, fields, params, cfg)
    wet_near = jnp.any(pad(water, False)[nbr], axis=1)
    request = over & ~wet_near
    grant = allocate(state, request, cfg.porous.max_emit)
    side = ColourSide(fields.vol, sand.astype(excess.dtype))
    inputs = PassInputs(state.x, None, safe_support(state), side, ())
    grad_c = jax.lax.cond(  # the colour pass only in a step that emits
        jnp.any(request),
        lambda: colour_gradient_pass(inputs, PassLists(nbr), cfg),
        lambda: jnp.zeros_like(state.x),
    )
    norm, pos = safe_norm(jnp.sum(grad_c * grad_c, axis=1))
    outward = -grad_c / jnp.where(pos, norm, 1.0)[:, None]
    parent = jnp.minimum(grant.parent, c - 1)
    state = place(
        state,
        grant.slot,
        kind=jnp.full(grant.slot.shape, WATER, jnp.int32),
        x=state.x[parent] + cfg.spacing * outward[parent],
        v=state.v[parent],
        mass=excess[parent],
        h=jnp.full(grant.slot.shape, cfg.support, state.h.dtype),
        rho=jnp.full(grant.slot.shape, params.water.density, state.rho.dtype),
    )
    paid = jnp.zeros(c, excess.dtype).at[grant.parent].set(excess[parent], mode="drop")
    state = state._replace(absorbed=state.absorbed - paid)
    x_ref = nbrs.x_ref.at[grant.slot].set(FAR, mode="drop")  # the next step rebuilds the list
    short = jnp.sum(request) - jnp.sum(grant.granted)
    count = jnp.sum(grant.granted).astype(jnp.int32)
    return state, nbrs._replace(x_ref=x_ref), count, short, jnp.sum(paid)


@stage("porous")
def porous_stage(ctx: Context):
    """Porous flow after the neighbors (thesis fig. 3.9): ``exchange`` (cases A, B, C),
    ``hand_over`` (B), ``emit`` (C), and state.absorbed and state.saturation (eq. 21) after
    them; ctx.pore, the pore pressure (eq. 25) the sand law's effective stress reads (eq. 32);
    left out of the compiled step (no report) unless PorousConfig.enabled."""
    cfg = ctx.cfg
    if not cfg.porous.enabled:
        return ctx, None
    s, params, nbrs = ctx.state, ctx.params, ctx.nbrs
    fields = porous_fields(s, nbrs.nbr, params, cfg)
    ex = exchange(s, nbrs.nbr, fields, params, cfg)
    dm = jnp.where(s.kind == WATER, ex.mass - s.mass, 0.0)
    s = s._replace(absorbed=ex.absorbed, mass=ex.mass)
    zero = jnp.zeros((), s.mass.dtype)
    s, released, handed = jax.lax.cond(  # the search for a taker only in a step that releases
        shared_over_sweep(jnp.any(light_water(s, params, cfg))),
        lambda: hand_over(s, nbrs.nbr, fields.capacity, params, cfg),
        lambda: (s, jnp.int32(0), zero),
    )
    s, nbrs, emitted, short, emitted_mass = jax.lax.cond(  # and emit only where sand may
        shared_over_sweep(jnp.any(emission_excess(s, fields, params, cfg)[1])),
        lambda: emit(s, nbrs, fields, params, cfg),
        lambda: (s, nbrs, jnp.int32(0), jnp.int32(0), zero),
    )
    sand = s.kind == SAND
    fill = jnp.where(sand, pore_fill(jnp.where(sand, s.absorbed, 0.0), fields.capacity), 0.0)
    s = s._replace(saturation=saturation(fill))
    flags = set_if(short > 0, POOL_EMPTY) | set_if(
        ex.diffusion > cfg.porous.max_diffusion, DIFFUSION_UNSTABLE
    )
    report = PorousReport(
        flags=flags,
        absorbed=jax.lax.stop_gradient(jnp.sum(s.absorbed)),
        free_water=jax.lax.stop_gradient(jnp.sum(jnp.where(s.kind == WATER, s.mass, 0.0))),
        drawn_in=jax.lax.stop_gradient(jnp.sum(jnp.maximum(-dm, 0.0)) + handed),
        given_out=jax.lax.stop_gradient(jnp.sum(jnp.maximum(dm, 0.0)) + emitted_mass),
        released=released,
        emitted=emitted,
        max_saturation=jax.lax.stop_gradient(jnp.max(s.saturation)),
        max_fill=jax.lax.stop_gradient(jnp.max(fill)),
        diffusion=ex.diffusion,
        pool_short=short.astype(jnp.int32),
    )
    return ctx._replace(state=s, nbrs=nbrs, pore=fields.pore_pressure), report
