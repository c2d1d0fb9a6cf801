"""Batches of runs under jax.vmap: the name of their axis, and branch predicates shared over it.

Under ``jax.vmap`` a ``lax.cond`` on a batched predicate becomes a select that runs both
branches for every member. The stages that skip work with a cond (a neighbor rebuild, a material
that is absent) share their predicate over the batch with ``shared_over_sweep``, so that a vmapped
batch of runs (``fitting.sweep``, the secant gradients of ``fitting.calibrate``) still skips it.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

SWEEP_AXIS = "sweep"  # the name of the jax.vmap axis of a batch of runs (fitting.sweep)


def shared_over_sweep(flag: jnp.ndarray) -> jnp.ndarray:
    """``flag`` ORed over the members of a batch of runs vmapped with axis_name SWEEP_AXIS, or
    ``flag`` itself outside such a vmap. Under jax.vmap a lax.cond on a batched predicate runs
    both branches for every member; with the predicate shared it stays a branch, so a batch of
    runs rebuilds its neighbor lists together, when one of them needs it, not at every step."""
    try:
        return jax.lax.pmax(flag.astype(jnp.int32), SWEEP_AXIS) > 0
    except NameError:  # no vmapped axis of that name is bound
        return flag


def if_present(present: jnp.ndarray, run: Callable, skip: Callable, cfg):
    """``run()`` where ``present`` (a material is in the state), else ``skip()`` (the same
    structure): a lax.cond on ``present`` shared over a sweep under Config.skip_absent, ``run()``
    alone without it.

    Reverse mode through the cond costs more than running the branch: the cond's forward returns
    the taken branch's residuals, copied out of it, and the other branch fills a zero for each.
    One step of a 2D sand column of 5,000 particles had 1,003 copies in its reverse-mode
    program with the materials' conds and 130 without them (docs/benchmarks.md, the gradient
    through a 2D sand rollout)."""
    if not cfg.skip_absent:
        return run()
    return jax.lax.cond(shared_over_sweep(present), run, skip)
