"""Runs as functions of parameters: the frames of a scene's rollout, jittered starts, and a loss
of one named parameter, ready for ``jax.grad``, ``jax.vmap`` and ``gradient_check``.

Value and gradient come from the same arithmetic: the runs here use the JAX backend end to end
(``jaxsand.backends.jax_only``). A rollout saves a Frame every ``save_every`` steps and is
checkpointed per frame and per step (``jaxsand.rollout.rollout``), so the memory of a
reverse-mode gradient grows with the frames plus the steps of one frame. A run for reverse mode
alone (``reverse=True``, for ``jax.grad`` and ``gradient_check``'s reverse mode) also keeps the
States of its last steps, up to ``REVERSE_MEMORY_MB``, so that reverse mode runs those steps
twice forward instead of three times (``jaxsand.rollout.kept_rollout``); forward mode
(``jax.jvp``, ``jax.jacfwd``) cannot go through such a run, so ``calibrate``, whose std takes a
forward-mode Jacobian under every ``gradient``, runs without.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp

from jaxsand import rollout as ro
from jaxsand.backends import jax_only
from jaxsand.core import errors
from jaxsand.core.diagnostics import flags
from jaxsand.core.params import Params, with_leaf
from jaxsand.core.state import Frame, State
from jaxsand.scene import Scene

REVERSE_MEMORY_MB = 512.0  # the States a run for reverse mode keeps (``frames``), at most [MiB]


def frames(scene: Scene, params: Params, n_steps: int, save_every: int, state: State = None,
           reverse: bool = False):  # fmt: skip
    """The Frames [F, C, ...] of ``n_steps`` steps of ``scene`` with ``params`` (one every
    ``save_every`` steps; F = n_steps/save_every), from ``state`` (default: the scene's).
    ``reverse``: a run for reverse mode, which keeps the States of as many of its last steps as
    fit in ``REVERSE_MEMORY_MB`` (module docstring).

    A run that raised a diagnostics flag (a neighbor list or the wall images out of room, a
    non-finite state, ...: ``jaxsand.core.diagnostics.FLAGS``) returns NaN frames
    (``poisoned``), so that no loss of it, nor any derivative, passes for a number;
    ``check_frames`` says which flag and what to change."""
    cfg = jax_only(scene.cfg)
    start = scene.state if state is None else state
    kept = ro.kept_steps_within(start, n_steps, save_every, REVERSE_MEMORY_MB) if reverse else 0
    s, nbrs, first = ro.initialize(start, params, cfg)
    _, _, out, diags = ro.rollout(s, nbrs, params, cfg, n_steps, save_every, kept)
    return poisoned(out, jnp.any(flags(first) != 0) | jnp.any(flags(diags) != 0))


def check_frames(scene: Scene, params: Params, n_steps: int, save_every: int,
                 state: State = None, where: str = "") -> None:  # fmt: skip
    """Raise ``SimulationError`` with what to change (``jaxsand.core.errors.check``) if the run of
    ``frames`` with these arguments raises a diagnostics flag: why its frames are NaN."""
    cfg = jax_only(scene.cfg)
    start = scene.state if state is None else state
    s, nbrs, first = ro.initialize_jit(start, params, cfg)
    *_, diags = ro.rollout_jit(s, nbrs, params, cfg, n_steps, save_every)
    errors.check(first, cfg, where)
    errors.check(diags, cfg, where)


def poisoned(fr: Frame, raised: jnp.ndarray) -> Frame:
    """``fr`` with every float field times NaN where ``raised`` (a bool scalar), and times 1,
    exactly ``fr`` and its derivatives, where not."""
    factor = jnp.where(raised, jnp.nan, 1.0)
    return Frame(*[a * factor.astype(a.dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a
                   for a in fr])  # fmt: skip


PACKING = 0.25  # the offsets of a disordered packing, in initial spacings


def jittered(state: State, spacing: float, amplitude: float, key) -> State:
    """``state`` with every alive particle moved by a uniform random offset in
    [−amplitude, amplitude]·spacing on each axis: with an amplitude of 1e-3 the starts of a
    robustness check, with ``PACKING`` a disordered packing (``packings``)."""
    dx = jax.random.uniform(key, state.x.shape, state.x.dtype, -amplitude, amplitude) * spacing
    return state._replace(x=jnp.where(state.alive[:, None], state.x + dx, state.x))


def packings(state: State, spacing: float, count: int, seed: int = 0) -> list[State]:
    """``count`` disordered packings of ``state``'s lattice: every alive particle moved by up to
    ``PACKING`` = ±0.25 spacing on each axis (``jittered``; keys split from ``seed``), so no two
    particles come closer than half a spacing and a lattice's particles stay half a spacing
    from the walls they were a spacing from.

    A collapse from the square lattice fails along the lattice's own rows where the slip planes
    come near them, so its deposit changes with φ in steps, at angles that move with the
    resolution; the mean of the profiles from a few such packings changes smoothly (the
    robustness study, docs/validation/sand.md)."""
    keys = jax.random.split(jax.random.PRNGKey(seed), count)
    return [jittered(state, spacing, PACKING, k) for k in keys]


def parameter_loss(
    scene: Scene,
    path: str,
    loss: Callable[[Frame], jnp.ndarray],
    n_steps: int,
    save_every: int,
    starts: Sequence[State] | None = None,
    reverse: bool = False,
) -> Callable:
    """θ -> the mean over ``starts`` (default: the scene's own state) of loss(frames) for the run
    whose Params leaf ``path`` (e.g. ``"sand.cohesion"``) is θ (in the leaf's units: radians,
    Pa). ``loss`` maps the stacked Frames of a run to a scalar. ``reverse``: runs for reverse
    mode (``frames``)."""
    states = [scene.state] if starts is None else list(starts)

    def of(theta):
        params = with_leaf(scene.params, path, theta)
        total = 0.0
        for s in states:
            total = total + loss(frames(scene, params, n_steps, save_every, s, reverse))
        return total / len(states)

    return of
