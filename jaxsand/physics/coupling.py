"""Sand–water coupling: the reaction on sand of the forces water feels from sand, and, with porous
sand, the drag between water and sand at their interface (thesis 3.5)."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from ..backends import PassInputs, PassLists, Term
from ..core.context import Context, stage
from ..core.formula import F, formula
from ..core.params import Config, Params
from ..core.state import SAND, WATER, State
from ..core.sweep import if_present
from ..sph.pairs import pair_pass
from .water import pair_acceleration, safe_support


@formula
def interface_drag(w, m_j, rho_i, rho_j, cross, rate):
    """Thesis 3.5 (Bell et al. 2005; Clavet et al. 2005), reconstructed as a linear drag between a
    water and a sand particle: the pair force F_ij = −c_d (2 m_i m_j/(ρ_i + ρ_j)) W̄_ij v_ij, so
    F_ji = −F_ij (momentum is conserved) and the relative velocity of a particle surrounded by
    the other material relaxes at the rate c_d (Σ_j V_j W̄_ij ≈ 1). ``cross`` = 1 for a water–sand
    pair, 0 otherwise. Returns c_v with a_ij = c_v v_ij."""
    return -rate * cross * F(2.0) * m_j / (rho_i + rho_j) * w


class DragSide(NamedTuple):
    """Per-particle scalars of the drag, [C] each: mass (sand with its absorbed water), rho, and
    water, sand (1.0 where the particle is of that material)."""

    mass: jnp.ndarray
    rho: jnp.ndarray
    water: jnp.ndarray
    sand: jnp.ndarray


class DragCoefficients(NamedTuple):
    """rate c_d [1/s], the traced constant of the drag."""

    rate: jnp.ndarray


@formula
def drag_term(i, j, r2, vx, w, f, hbar, side, coef):
    """``interface_drag`` of the pair (i, j): (c_x, c_v) = (0, c_v)."""
    cross = side.water[i] * side.sand[j] + side.sand[i] * side.water[j]
    c_v = interface_drag(w, side.mass[j], side.rho[i], side.rho[j], cross, coef.rate)
    return w * F(0.0), c_v


drag_pass = pair_pass(Term("neighbors", drag_term, vector=True))


def drag_acceleration(state: State, nbr, params: Params, cfg: Config) -> jnp.ndarray:
    """[C, d] the acceleration of every particle from ``interface_drag`` (sand rows divided by the
    wet mass m + m_f). nbr [C, K]; state.rho of this step."""
    sand, water = state.kind == SAND, state.kind == WATER
    mass = jnp.where(sand, state.mass + state.absorbed, state.mass)
    rho = jnp.where(state.alive & (state.rho > 0), state.rho, 1.0)
    side = DragSide(mass, rho, water.astype(rho.dtype), sand.astype(rho.dtype))
    inputs = PassInputs(
        state.x, state.v, safe_support(state), side, DragCoefficients(params.sand.drag)
    )
    return drag_pass(inputs, PassLists(nbr), cfg)


def water_force_on_sand(state: State, nbr, rho, p, params: Params, cfg: Config) -> jnp.ndarray:
    """The reaction on sand of the pair forces ``water.water_acceleration`` applies to water from
    its sand neighbors, so that the sand–water interface conserves momentum (Newton's third law).

    ``water.water_acceleration`` sums ``water.water_pair_term`` over *all* neighbors of a water
    particle, sand included: the pressure force (thesis eq. 4), eq. (5) viscosity, Monaghan's
    artificial viscosity and Becker–Teschner cohesion. Each of these pair terms obeys
    m_i a_ij = −m_j a_ji, so the force on sand particle i from water neighbor j is m_i a_ij, the
    same term with i the sand particle. This sums it over the water neighbors of each sand
    particle: the neighbor side carries zero mass on every non-water slot (every pair term is
    proportional to m_j), so sand–sand pairs add nothing. rho, p [C] are the densities and
    pressures of this step. Returns the force in N, [C, d], zero on non-sand rows.
    """
    sand = state.kind == SAND
    water_mass = jnp.where(state.kind == WATER, state.mass, 0.0)
    rho_safe = jnp.where(state.alive & (rho > 0), rho, 1.0)
    acc = pair_acceleration(state, nbr, rho_safe, p, water_mass, params, cfg, rows=sand)
    return jnp.where(sand[:, None], state.mass[:, None] * acc, 0.0)


@stage("coupling")
def stage_fn(ctx: Context):
    """ctx.acc on sand rows += the reaction of water's pair forces (``water_force_on_sand``)
    divided by the mass (with its absorbed water); with porous sand (PorousConfig.enabled), every
    row += ``drag_acceleration``; skipped unless both materials are present, left out of the
    compiled step unless the Config has both (Config.water, SandConfig.enabled)."""
    s, cfg = ctx.state, ctx.cfg
    if not (cfg.water and cfg.sand.enabled):
        return ctx, None
    sand = s.kind == SAND
    both = jnp.any(s.kind == WATER) & jnp.any(sand)
    force = if_present(
        both,
        lambda: water_force_on_sand(s, ctx.nbrs.nbr, s.rho, ctx.p, ctx.params, cfg),
        lambda: jnp.zeros_like(s.x),
        cfg,
    )
    m = jnp.where(sand, s.mass + s.absorbed, 1.0)
    acc = ctx.acc + jnp.where(sand[:, None], force / m[:, None], 0.0)
    if cfg.porous.enabled:
        acc = acc + if_present(
            both,
            lambda: drag_acceleration(s, ctx.nbrs.nbr, ctx.params, cfg),
            lambda: jnp.zeros_like(s.x),
            cfg,
        )
    return ctx._replace(acc=acc), None
