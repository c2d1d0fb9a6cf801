"""Rollouts: ``advance`` and ``rollout`` as checkpointed lax.scans of ``pipeline.step``, and their
jit wrappers. The carry is the State and the neighbor list; a rollout saves Frames.

Reverse mode through a rollout trades memory for time. Checkpointed per frame and per step, every
step runs three times forward (the run, its frame's recompute, its own recompute before its
pullback) and the memory holds the carries of the frames and of one frame's steps. The last
``kept_steps`` steps of a rollout can instead keep every step's State (not its neighbor list:
that is rebuilt, once per rebuild of the run, from the kept State it was built from), so that
reverse mode runs them twice forward; ``kept_steps_within`` says how many fit a memory budget.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from .backends import resolve
from .core import diagnostics
from .core.context import Context
from .core.params import Config, Params
from .core.state import Frame, State, frame_of
from .core.sweep import shared_over_sweep
from .physics import water
from .physics.sand.elastoplastic import geostatic_stress
from .pipeline import step
from .sph.neighbors import NeighborList, build, empty_list, refresh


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


def _check_frames(n_steps: int, save_every: int) -> None:
    """ValueError unless a Frame every ``save_every`` steps divides ``n_steps``."""
    if n_steps % save_every:
        raise ValueError(f"n_steps ({n_steps}) must be a multiple of save_every ({save_every})")


def rollout(state: State, nbrs, params: Params, cfg: Config, n_steps: int, save_every: int,
            kept_steps: int = 0):  # fmt: skip
    """Pure rollout: ``n_steps`` steps, a Frame every ``save_every`` steps.

    One lax.scan over frames of a checkpointed lax.scan over steps, so the memory of a reverse-mode
    gradient grows with the number of frames plus the steps of one frame, not with n_steps.
    With ``kept_steps`` > 0 (a multiple of save_every, at most n_steps), the last kept_steps
    steps run as ``kept_rollout`` instead: reverse mode keeps their States and runs them twice
    forward instead of three times, and forward mode (``jax.jvp``, ``jax.jacfwd``) cannot go
    through them. Returns (final state, final nbrs, frames: a Frame stacked over frames
    [F, C, ...], diagnostics [F]).
    """
    _check_frames(n_steps, save_every)
    if kept_steps % save_every or not 0 <= kept_steps <= n_steps:
        raise ValueError(f"kept_steps ({kept_steps}) must be a multiple of save_every "
                         f"({save_every}) from 0 to n_steps ({n_steps})")  # fmt: skip
    if kept_steps == 0:
        return _checkpointed(state, nbrs, params, cfg, n_steps, save_every)
    if kept_steps == n_steps:
        return kept_rollout(state, nbrs, params, cfg, n_steps, save_every)
    state, nbrs, head, head_diags = _checkpointed(
        state, nbrs, params, cfg, n_steps - kept_steps, save_every
    )
    state, nbrs, tail, tail_diags = kept_rollout(state, nbrs, params, cfg, kept_steps, save_every)
    stack = jax.tree.map(
        lambda a, b: jnp.concatenate([a, b]), (head, head_diags), (tail, tail_diags)
    )
    return state, nbrs, *stack


def _checkpointed(state: State, nbrs, params: Params, cfg: Config, n_steps: int, save_every: int):
    """``rollout`` checkpointed per frame and per step (module docstring)."""

    @jax.checkpoint
    def frame(carry, _):
        s, n = carry
        s, n, d = advance(s, n, params, cfg, save_every)
        return (s, n), (frame_of(s), d)

    (state, nbrs), (frames, diags) = jax.lax.scan(
        frame, (state, nbrs), None, length=n_steps // save_every
    )
    return state, nbrs, frames, diags


def _frames_and_kept(state: State, nbrs, params: Params, cfg: Config, n_steps: int,
                     save_every: int):  # fmt: skip
    """``rollout`` without checkpoints, and what reverse mode keeps of it: the State before every
    step [F, S, C, ...] and the step (0 … n_steps − 1) whose input State its neighbor list was
    built from [F, S] (−1: the list the rollout started with). A step's neighbor stage rebuilds
    from the step's input State (``neighbors.refresh``)."""
    _check_frames(n_steps, save_every)

    def one_step(carry, _):
        s, n, d, built, k = carry
        s_next, n_next, d_new = step(s, n, params, cfg)
        rebuilt = d_new["neighbors"].rebuilds > 0
        carry = (s_next, n_next, diagnostics.merge(d, d_new), jnp.where(rebuilt, k, built), k + 1)
        return carry, (s, built)

    def frame(carry, _):
        s, n, built, k = carry
        d0 = _zero_diagnostics(s, n, params, cfg)
        (s, n, d, built, k), kept = jax.lax.scan(
            one_step, (s, n, d0, built, k), None, length=save_every
        )
        return (s, n, built, k), (frame_of(s), d, kept)

    (state, nbrs, _, _), (frames, diags, kept) = jax.lax.scan(
        frame, (state, nbrs, jnp.int32(-1), jnp.int32(0)), None, length=n_steps // save_every
    )
    return (state, nbrs, frames, diags), kept


@partial(jax.custom_vjp, nondiff_argnums=(3, 4, 5))
def kept_rollout(state: State, nbrs, params: Params, cfg: Config, n_steps: int, save_every: int):
    """``rollout`` (the same returns) whose reverse mode keeps every step's State.

    Reverse mode runs the steps once forward, keeping the State before each (``state_bytes``
    a step), then walks them back: each step runs again under ``jax.vjp`` from its
    kept State and pulls the cotangent back, so every step runs twice forward, not three times
    as under ``rollout``'s nested checkpoints. The neighbor list is not kept: a list is a
    function of the State it was built from (``neighbors.refresh``), so the walk rebuilds each
    list of the run once, from that kept State (the first from the list the rollout started
    with). The diagnostics and the neighbor lists carry no derivative. A ``jax.custom_vjp``:
    forward mode (``jax.jvp``, ``jax.jacfwd``) cannot go through it."""
    return _frames_and_kept(state, nbrs, params, cfg, n_steps, save_every)[0]


def _kept_forward(state, nbrs, params, cfg, n_steps, save_every):
    """``kept_rollout``'s forward: its returns, and the kept States, the steps their lists were
    built from, the rollout's first list and the Params."""
    out, (states, built) = _frames_and_kept(state, nbrs, params, cfg, n_steps, save_every)
    return out, (states, built, nbrs, params)


def _kept_backward(cfg, n_steps, save_every, kept, cotangents):
    """``kept_rollout``'s backward: the cotangents of the final State and of the Frames pulled
    back step by step, from the last, to those of the first State and of the Params."""
    states, built, nbrs0, params = kept
    ct_state, _, ct_frames, _ = cotangents
    differentiable = [
        f for f in State._fields if jnp.issubdtype(getattr(states, f).dtype, jnp.inexact)
    ]
    frame_fields = [f for f in differentiable if f in Frame._fields]
    rcfg = resolve(cfg)

    def kept_at(b):
        return jax.tree.map(lambda a: a[b // save_every, b % save_every], states)

    def neighbor_list(b, cached_b, cached):
        """The list a step read whose input list was built from step b's State."""

        def rebuild(_):
            s_b = kept_at(jnp.maximum(b, 0))
            fresh = build(s_b.x, s_b.alive, rcfg).nbr
            return jnp.where(b < 0, nbrs0.nbr, fresh)

        nbr = jax.lax.cond(shared_over_sweep(b != cached_b), rebuild, lambda _: cached, None)
        x_ref = jnp.where(b < 0, nbrs0.x_ref, kept_at(jnp.maximum(b, 0)).x)
        return NeighborList(nbr, x_ref)

    def back_one_step(carry, k, j):
        ct, ct_params, cached_b, cached = carry
        s_k, b = kept_at(j * save_every + k), built[j, k]
        n_k = neighbor_list(b, cached_b, cached)

        def advanced(fields, p):
            s_next, _, _ = step(s_k._replace(**fields), n_k, p, cfg)
            return {f: getattr(s_next, f) for f in differentiable}

        _, pullback = jax.vjp(advanced, {f: getattr(s_k, f) for f in differentiable}, params)
        ct, d_params = pullback(ct)
        ct_params = jax.tree.map(jnp.add, ct_params, d_params)
        return (ct, ct_params, b, n_k.nbr), None

    def back_one_frame(carry, j):
        ct, *rest = carry
        ct = {f: ct[f] + getattr(ct_frames, f)[j] if f in frame_fields else ct[f] for f in ct}
        carry, _ = jax.lax.scan(
            lambda c, k: back_one_step(c, k, j), (ct, *rest), jnp.arange(save_every), reverse=True
        )
        return carry, None

    start = ({f: getattr(ct_state, f) for f in differentiable},
             jax.tree.map(jnp.zeros_like, params), jnp.int32(-2), nbrs0.nbr)  # fmt: skip
    (ct, ct_params, _, _), _ = jax.lax.scan(
        back_one_frame, start, jnp.arange(n_steps // save_every), reverse=True
    )
    no_derivative = {f: jnp.zeros(getattr(states, f).shape[2:], jax.dtypes.float0)
                     for f in State._fields if f not in differentiable}  # fmt: skip
    ct_nbrs = NeighborList(
        jnp.zeros(nbrs0.nbr.shape, jax.dtypes.float0), jnp.zeros_like(nbrs0.x_ref)
    )
    return State(**ct, **no_derivative), ct_nbrs, ct_params


kept_rollout.defvjp(_kept_forward, _kept_backward)


def state_bytes(state: State) -> int:
    """The bytes of one State: what ``kept_rollout`` keeps per step."""
    return sum(a.size * a.dtype.itemsize for a in jax.tree.leaves(state))


def kept_steps_within(state: State, n_steps: int, save_every: int, memory_mb: float) -> int:
    """The most steps (a multiple of save_every, at most n_steps) whose States fit ``memory_mb``
    [MiB]: the ``kept_steps`` of a ``rollout`` whose reverse mode may keep that much."""
    fit = int(memory_mb * 2**20 // (state_bytes(state) * save_every)) * save_every
    return min(n_steps, max(fit, 0))


advance_jit = jax.jit(advance, static_argnames=("cfg", "n_steps"))
initialize_jit = jax.jit(initialize, static_argnames=("cfg",))
rollout_jit = jax.jit(rollout, static_argnames=("cfg", "n_steps", "save_every", "kept_steps"))
