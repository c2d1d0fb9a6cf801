"""Sand–water coupling: the reaction on sand of the forces water feels from sand."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..core.context import Context, stage
from ..core.params import Config, Params
from ..core.state import SAND, WATER, State
from ..core.sweep import shared_over_sweep
from .water import pair_acceleration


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
    acc = pair_acceleration(state, nbr, rho_safe, p, water_mass, params, cfg)
    return jnp.where(sand[:, None], state.mass[:, None] * acc, 0.0)


@stage("coupling")
def stage_fn(ctx: Context):
    """ctx.acc on sand rows += the reaction of water's pair forces (``water_force_on_sand``)
    divided by the mass; skipped unless both materials are present."""
    s = ctx.state
    sand = s.kind == SAND
    force = jax.lax.cond(
        shared_over_sweep(jnp.any(s.kind == WATER) & jnp.any(sand)),
        lambda: water_force_on_sand(s, ctx.nbrs.nbr, s.rho, ctx.p, ctx.params, ctx.cfg),
        lambda: jnp.zeros_like(s.x),
    )
    m = jnp.where(sand, s.mass, 1.0)
    return ctx._replace(acc=ctx.acc + jnp.where(sand[:, None], force / m[:, None], 0.0)), None
