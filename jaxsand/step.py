"""One time step as a composition of the stages (thesis fig. 3.9), and rollouts as lax.scan.

neighbors -> densities -> water forces -> sand stresses, rigid clusters and sand–water coupling
(``sand.sand_stage``) -> integrate water (symplectic Euler) -> walls on all.
Stages of later sections (porous flow, adaptive sampling) slot in between.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from . import errors, fluid, neighbors, sand
from .boundary import enforce_walls
from .errors import Diagnostics
from .params import Config, Params
from .state import SAND, WATER, State

CFL_NUMBER = 0.4  # dt <= CFL_NUMBER · Δx / (c0 + |v|max); the run-time check allows this


def stable_dt(
    spacing: float, sound_speed: float, max_speed: float, viscosity: float, density: float
) -> float:
    """Largest stable fixed time step: the CFL limit CFL_NUMBER·Δx/(c0 + v_max) and the viscous
    limit 0.125 Δx² ρ0/μ (Monaghan 1992; Morris et al. 1997)."""
    cfl = CFL_NUMBER * spacing / (sound_speed + max_speed)
    visc = 0.125 * spacing**2 * density / viscosity if viscosity > 0 else float("inf")
    return min(cfl, visc)


def gravity_vector(params: Params, cfg: Config) -> jnp.ndarray:
    """[d] gravity, along −y in 2D and −z in 3D."""
    g = jnp.asarray(params.gravity)
    return jnp.zeros(cfg.dim, g.dtype).at[cfg.dim - 1].set(-g)


def refresh_neighbors(state: State, cfg: Config, force: bool = False):
    """Rebuild the neighbor list when a particle left half the skin (or when forced).

    Returns (state, needed neighbors, needed cell occupancy, rebuilt flag).
    """

    def rebuild(s):
        b = neighbors.build(s.x, s.alive, cfg)
        return s._replace(nbr=b.nbr, x_ref=s.x), b.max_neighbors, b.max_occupancy

    def keep(s):
        return s, jnp.int32(0), jnp.int32(0)

    if force:
        s, need_k, need_m = rebuild(state)
        return s, need_k, need_m, jnp.bool_(True)
    moved = neighbors.moved_past_skin(state.x, state.x_ref, state.alive, cfg)
    s, need_k, need_m = jax.lax.cond(moved, rebuild, keep, state)
    return s, need_k, need_m, moved


def symplectic_euler(x, v, a, dt):
    """v ← v + Δt a,  x ← x + Δt v (semi-implicit Euler). [C, d] each."""
    v = v + dt * a
    return x + dt * v, v


def sand_forces(state: State, rho, p, params: Params, cfg: Config) -> jnp.ndarray:
    """[C, d] the forces on sand rows that are not sand–sand stress or the walls' pressure (N):
    gravity m g, the damping −ζ m v and the sand–water coupling ``sand.water_force_on_sand`` (the
    reaction to the forces water feels from sand, so the interface conserves momentum)."""
    is_sand = state.kind == SAND
    f = state.mass[:, None] * (gravity_vector(params, cfg) - params.damping * state.v)
    coupled = jnp.any(state.kind == WATER) & jnp.any(is_sand)
    f = f + jax.lax.cond(
        coupled,
        lambda: sand.water_force_on_sand(state, rho, p, params, cfg),
        lambda: jnp.zeros_like(state.x),
    )
    return jnp.where(is_sand[:, None], f, 0.0)


def _no_sand(state: State):
    zero = jnp.int32(0)
    return state.x, state.v, sand.SandDiagnostics(zero, zero, zero, zero)


def step(state: State, params: Params, cfg: Config) -> tuple[State, Diagnostics]:
    """Advance ``state`` by one fixed time step cfg.dt. Pure; returns (state, diagnostics).

    Water: eqs. (4)–(7) and symplectic Euler. Sand: ``sand.sand_stage`` moves sand rows itself
    (flowing particles by symplectic Euler, rigid clusters by an exact rigid-body motion), so its
    positions and velocities are taken as they come and not integrated again. Each stage runs
    under a lax.cond on whether its material is present (one compilation per Config either way;
    under vmap over states both branches run); Config.sand = False leaves the sand stage out.
    """
    state, need_k, need_m, rebuilt = refresh_neighbors(state, cfg)
    alive = state.alive
    water = state.kind == WATER
    is_sand = state.kind == SAND

    images = fluid.wall_images(state, cfg)
    rho = fluid.density_summation(state, params, cfg, images)
    p = fluid.tait_pressure(rho, fluid.rest_density(state, params), params.sound_speed, cfg.gamma)
    acc = jax.lax.cond(
        jnp.any(water),
        lambda: fluid.water_acceleration(state, rho, p, params, cfg, images),
        lambda: jnp.zeros_like(state.x),
    )
    acc = acc + jnp.where(alive[:, None], gravity_vector(params, cfg), 0.0)
    acc = acc - params.damping * state.v
    x, v = symplectic_euler(state.x, state.v, acc, cfg.dt)

    def with_sand(s):
        f_other = sand_forces(s, rho, p, params, cfg)
        upd, sdiag = sand.sand_stage(s, rho, f_other, params, cfg, images=images)
        return upd.x, upd.v, sdiag

    if cfg.sand:
        x_s, v_s, sdiag = jax.lax.cond(jnp.any(is_sand), with_sand, _no_sand, state)
    else:
        x_s, v_s, sdiag = _no_sand(state)
    x = jnp.where(is_sand[:, None], x_s, x)
    v = jnp.where(is_sand[:, None], v_s, v)

    x, v = enforce_walls(x, v, cfg)
    x = jnp.where(alive[:, None], x, 0.0)
    v = jnp.where(alive[:, None], v, 0.0)
    state = state._replace(x=x, v=v, rho=rho)

    speed2 = jnp.sum(v * v, axis=-1)
    max_speed = jnp.sqrt(jax.lax.stop_gradient(jnp.max(speed2)))  # a health figure, not a loss
    finite = jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(v))
    unstable = cfg.dt * (params.sound_speed + max_speed) > CFL_NUMBER * 1.5 * cfg.spacing
    flags = (
        jnp.where(need_k > cfg.neighbor_capacity, errors.NEIGHBOR_OVERFLOW, 0)
        | jnp.where(need_m > cfg.cell_capacity, errors.CELL_OVERFLOW, 0)
        | jnp.where(finite, 0, errors.NOT_FINITE)
        | jnp.where(unstable, errors.UNSTABLE_DT, 0)
        | jnp.where(images.needed > cfg.image_rows, errors.IMAGE_OVERFLOW, 0)
        | jnp.where(jnp.any(is_sand) & (not cfg.sand), errors.SAND_LEFT_OUT, 0)
    ).astype(jnp.int32)
    diag = Diagnostics(
        flags=flags,
        max_neighbors=need_k,
        max_occupancy=need_m,
        max_speed=max_speed,
        max_compression=jax.lax.stop_gradient(
            jnp.max(jnp.where(water, rho / params.water_density - 1.0, -1.0))
        ),
        kinetic_energy=0.5 * jnp.sum(state.mass * speed2),
        rebuilds=rebuilt.astype(jnp.int32),
        pool_requests=jnp.int32(0),
        n_rigid=sdiag.n_rigid,
        n_clusters=sdiag.n_clusters,
        cluster_rounds=sdiag.cluster_rounds,
        wall_images=images.needed,
    )
    return state, diag


def initialize(state: State, params: Params, cfg: Config) -> tuple[State, Diagnostics]:
    """Build the first neighbor list and densities of a fresh state (no time advance)."""
    state, need_k, need_m, _ = refresh_neighbors(state, cfg, force=True)
    images = fluid.wall_images(state, cfg)
    rho = fluid.density_summation(state, params, cfg, images)
    flags = (
        jnp.where(need_k > cfg.neighbor_capacity, errors.NEIGHBOR_OVERFLOW, 0)
        | jnp.where(need_m > cfg.cell_capacity, errors.CELL_OVERFLOW, 0)
        | jnp.where(images.needed > cfg.image_rows, errors.IMAGE_OVERFLOW, 0)
    )
    zero = jnp.float32(0.0)
    diag = Diagnostics(
        flags=flags.astype(jnp.int32),
        max_neighbors=need_k,
        max_occupancy=need_m,
        max_speed=zero,
        max_compression=zero,
        kinetic_energy=zero,
        rebuilds=jnp.int32(1),
        pool_requests=jnp.int32(0),
        n_rigid=jnp.int32(0),
        n_clusters=jnp.int32(0),
        cluster_rounds=jnp.int32(0),
        wall_images=images.needed,
    )
    return state._replace(rho=rho), diag


def advance(state: State, params: Params, cfg: Config, n_steps: int):
    """``n_steps`` steps as one lax.scan (checkpointed per step); returns (state, diagnostics)."""

    @jax.checkpoint
    def body(carry, _):
        s, d = carry
        s, d_new = step(s, params, cfg)
        return (s, errors.merge(d, d_new)), None

    shapes = jax.eval_shape(lambda s: step(s, params, cfg)[1], state)
    d0 = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), shapes)
    (state, diag), _ = jax.lax.scan(body, (state, d0), None, length=n_steps)
    return state, diag


def rollout(state: State, params: Params, cfg: Config, n_steps: int, save_every: int):
    """Pure rollout: ``n_steps`` steps, a frame every ``save_every`` steps.

    One lax.scan over frames of a checkpointed lax.scan over steps, so the memory of a reverse-mode
    gradient grows with the number of frames plus the steps of one frame, not with n_steps.
    Returns (final state, frames: a State stacked over frames [F, C, ...], diagnostics [F]).
    """
    if n_steps % save_every:
        raise ValueError(f"n_steps ({n_steps}) must be a multiple of save_every ({save_every})")

    @jax.checkpoint
    def frame(s, _):
        s, d = advance(s, params, cfg, save_every)
        return s, (s, d)

    state, (frames, diags) = jax.lax.scan(frame, state, None, length=n_steps // save_every)
    return state, frames, diags


advance_jit = jax.jit(advance, static_argnames=("cfg", "n_steps"))
initialize_jit = jax.jit(initialize, static_argnames=("cfg",))
rollout_jit = jax.jit(partial(rollout), static_argnames=("cfg", "n_steps", "save_every"))
