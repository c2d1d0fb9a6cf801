"""Rollouts: ``advance`` and ``rollout`` as checkpointed lax.scans of ``pipeline.step``, and their
jit wrappers. The carry is the State and the neighbor list; a rollout saves Frames."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .backends import resolve
from .core import diagnostics
from .core.context import Context
from .core.params import Config, Params
from .core.state import State, frame_of
from .physics import water
from .physics.sand.elastoplastic import geostatic_stress
from .pipeline import step
from .sph.neighbors import NeighborList, empty_list, refresh


def _zero_diagnostics(state, nbrs, params, cfg):
    shapes = jax.eval_shape(lambda s, n: step(s, n, params, cfg)[2], state, nbrs)
    return diagnostics.zeros_like(shapes)


def initialize(state: State, params: Params, cfg: Config):
    """The first neighbor list and densities of a fresh state (no time advance): returns
    (state, nbrs, diagnostics) with the reports of those two stages. Under the elastoplastic
    sand law, sand whose stress is zero everywhere (a fresh scene; a resumed one carries its
    stress) starts from the stress at rest (``elastoplastic.geostatic_stress``)."""
    cfg = resolve(cfg)
    if cfg.sand.enabled and cfg.sand.model == "elastoplastic":
        fresh = jnp.all(state.stress == 0.0)
        stress = jnp.where(fresh, geostatic_stress(state, params, cfg), state.stress)
        state = state._replace(stress=stress)
    nbrs = empty_list(state.capacity, cfg.dim, cfg.neighbors.capacity)
    nbrs, report = refresh(state, nbrs, cfg, force=True)
    ctx, dens = water.densities_stage(Context(state=state, nbrs=nbrs, params=params, cfg=cfg))
    diag = _zero_diagnostics(state, nbrs, params, cfg)
    diag.update(neighbors=report, densities=dens)
    return ctx.state, nbrs, diag


def advance(state: State, nbrs: NeighborList, params: Params, cfg: Config, n_steps: int):
    """``n_steps`` steps as one lax.scan (checkpointed per step); returns (state, nbrs,
    diagnostics accumulated over the steps)."""

    @jax.checkpoint
    def body(carry, _):
        s, n, d = carry
        s, n, d_new = step(s, n, params, cfg)
        return (s, n, diagnostics.merge(d, d_new)), None

    d0 = _zero_diagnostics(state, nbrs, params, cfg)
    (state, nbrs, diag), _ = jax.lax.scan(body, (state, nbrs, d0), None, length=n_steps)
    return state, nbrs, diag


def rollout(state: State, nbrs, params: Params, cfg: Config, n_steps: int, save_every: int):
    """Pure rollout: ``n_steps`` steps, a Frame every ``save_every`` steps.

    One lax.scan over frames of a checkpointed lax.scan over steps, so the memory of a reverse-mode
    gradient grows with the number of frames plus the steps of one frame, not with n_steps.
    Returns (final state, final nbrs, frames: a Frame stacked over frames [F, C, ...],
    diagnostics [F]).
    """
    if n_steps % save_every:
        raise ValueError(f"n_steps ({n_steps}) must be a multiple of save_every ({save_every})")

    @jax.checkpoint
    def frame(carry, _):
        s, n = carry
        s, n, d = advance(s, n, params, cfg, save_every)
        return (s, n), (frame_of(s), d)

    (state, nbrs), (frames, diags) = jax.lax.scan(
        frame, (state, nbrs), None, length=n_steps // save_every
    )
    return state, nbrs, frames, diags


advance_jit = jax.jit(advance, static_argnames=("cfg", "n_steps"))
initialize_jit = jax.jit(initialize, static_argnames=("cfg",))
rollout_jit = jax.jit(rollout, static_argnames=("cfg", "n_steps", "save_every"))
