"""Batches of runs under jax.vmap: the name of their axis, branch predicates shared over it, and
the neighbor gather that stays a plain gather in a batch.

Under ``jax.vmap`` a ``lax.cond`` on a batched predicate becomes a select that runs both
branches for every member. The stages that skip work with a cond (a neighbor rebuild, a material
that is absent) share their predicate over the batch with ``shared_over_sweep``, so that a vmapped
batch of runs (``fitting.sweep``, the secant gradients of ``fitting.calibrate``) still skips it.

Under ``jax.vmap`` a gather ``a[idx]`` of batched rows by batched indices becomes a gather with
batching dimensions, which XLA:CPU runs about three times slower than the same rows read as one
plain gather from the batch laid end to end (docs/fitting.md, the sweep's throughput);
``take_rows`` is that gather.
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


@jax.custom_batching.custom_vmap
def _gather(a: jnp.ndarray, idx: jnp.ndarray) -> jnp.ndarray:
    return a[idx]


@_gather.def_vmap
def _gather_batched(axis_size: int, in_batched, a, idx):
    """The batch of gathers a[b][idx[b]] as one: the rows of a [B, N, ...] end to end, read at
    idx + b N."""
    a_batched, idx_batched = in_batched
    if not a_batched:
        return a[idx], True
    if not idx_batched:
        return jnp.take(a, idx, axis=1), True
    n = a.shape[1]
    offset = (jnp.arange(axis_size, dtype=idx.dtype) * n).reshape((-1,) + (1,) * (idx.ndim - 1))
    return a.reshape((axis_size * n,) + a.shape[2:])[idx + offset], True


@jax.custom_jvp
def _gather_differentiable(a: jnp.ndarray, idx: jnp.ndarray) -> jnp.ndarray:
    return _gather(a, idx)


@_gather_differentiable.defjvp
def _gather_jvp(primals, tangents):
    # the tangent is a plain gather, which reverse mode transposes into a scatter-add
    a, idx = primals
    return _gather(a, idx), tangents[0][idx]


def in_sweep() -> bool:
    """Whether this is traced inside a vmapped batch of runs (the axis SWEEP_AXIS is bound)."""
    try:
        jax.lax.axis_size(SWEEP_AXIS)
    except NameError:
        return False
    return True


def take_rows(a: jnp.ndarray, idx: jnp.ndarray) -> jnp.ndarray:
    """a[idx]: rows of a [N, ...] at integer indices idx [...] -> [..., ...]. Inside a vmapped
    batch of runs (``in_sweep``), one plain gather from the rows of the batch laid end to end
    instead of XLA's batched gather, differentiable in a (forward and reverse mode) as a[idx]
    is; outside one, a[idx] itself, so that a single run and its gradients are not changed."""
    if not in_sweep():
        return a[idx]
    if jnp.issubdtype(a.dtype, jnp.inexact):
        return _gather_differentiable(a, idx)
    return _gather(a, idx)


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
