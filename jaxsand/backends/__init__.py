"""The one place that decides where the pair passes run, and how they differentiate.

Two backends compute the same pair formulas (``jaxsand.core.formula``):

  "jax"    the JAX loops of ``jaxsand.sph.pairs``: any platform and precision; value and gradient
           come from the same arithmetic;
  "numba"  the compiled parallel loops of ``jaxsand.backends.compiled``, called from jitted code
           through ``jax.pure_callback`` (``compiled.callback``): CPU and float32 only. A
           pass's value comes from the compiled loop and its gradient from the vjp of the JAX
           loop over the same formulas (``jax.custom_vjp``); ``jax.vmap`` runs the loop once
           per batch member, ``jax.jvp`` is not available.

The gradient contract. Under "numba" a value and its gradient agree to rounding (2e-6 of the
scale of a pass), not bit for bit, and a discrete decision of the dynamics (a neighbor list
rebuild, the sand yield switch) taken on a value that sits on a threshold can go one way in the
compiled forward run and the other in the JAX code. Where a rollout's value and its gradient must
come from one arithmetic end to end, run it with ``jax_only(cfg)`` (Config.backend = "jax"): every
pass is then JAX code, forward and backward, and ``jax.value_and_grad`` returns the value at which
its gradient linearises (XLA compiles that program with other fusions than a forward run, so the
two values agree to rounding too).

``resolve`` settles the backend of a Config once, at the edge (``load_scene``, the driver), and
warns when "numba" falls back to "jax" (float64 under ``jax_enable_x64``, or a GPU/TPU backend);
``compiled_pass`` makes a pass that follows the resolved backend (``jaxsand.sph.pairs.pair_pass``
builds the passes of pair terms on it).
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..core.params import Config


def fallback_reason(dtype=None) -> str | None:
    """Why the compiled loops cannot serve arrays of ``dtype`` here, or None if they can."""
    dtype = jnp.dtype(jnp.float32 if dtype is None else dtype)
    if jax.default_backend() != "cpu":
        return f"JAX runs on {jax.default_backend()!r}, the compiled loops on the CPU only"
    if dtype != jnp.float32:
        return f"the arrays are {dtype.name}, the compiled loops float32 only"
    return None


@functools.cache
def _warn(reason: str) -> None:
    warnings.warn(f"backend 'numba' falls back to 'jax': {reason}", stacklevel=3)


def resolve(cfg: Config, dtype=None) -> Config:
    """``cfg`` with the backend that will run: "numba" becomes "jax" (with a warning) where the
    compiled loops do not apply (``fallback_reason``; dtype defaults to JAX's default float)."""
    if cfg.backend != "numba":
        return cfg
    if dtype is None:
        dtype = jnp.float64 if jax.config.read("jax_enable_x64") else jnp.float32
    reason = fallback_reason(dtype)
    if reason is None:
        return cfg
    _warn(reason)
    return cfg.replace(backend="jax")


def jax_only(cfg: Config) -> Config:
    """``cfg`` on the JAX backend: value and gradient of a rollout from the same arithmetic.

    Its pair sums gather all neighbor slots at once (Config.pair_sum "dense"): reverse mode
    through the loop over slots ("scan") stacks every slot's residuals and costs 2.4× as much
    for one checkpointed step, 1.7× over a 1,000-step rollout (docs/benchmarks.md, the
    gradient through a 2D sand rollout). Its stages run the materials its switches name without
    a cond on their presence (Config.skip_absent False): reverse mode through those conds
    copied every residual of the branch out of it and filled a zero for each in the other."""
    return cfg.replace(backend="jax", pair_sum="dense", skip_absent=False)


def runs_compiled(cfg: Config, x) -> bool:
    """Whether a pass over arrays like ``x`` runs the compiled loops (Config.backend "numba",
    resolved for x's dtype)."""
    return resolve(cfg, x.dtype).backend == "numba"


def compiled_pass(reference, forward):
    """A pass ``f(inputs, lists, cfg)`` that runs ``forward`` (compiled loops) under the "numba"
    backend, with the gradient of ``reference`` (its JAX code), and ``reference`` itself under
    "jax".

    inputs: a NamedTuple of the differentiable float arrays (and traced coefficients); lists: a
    NamedTuple of what is not differentiated (neighbor lists, wall images); cfg: the Config.
    """

    def fwd(inputs, lists, cfg):
        return forward(inputs, lists, cfg), (inputs, lists)

    def bwd(cfg, res, cotangent):
        inputs, lists = res
        dense = cfg.replace(pair_sum="dense")  # its reverse mode is the cheaper (``jax_only``)
        _, vjp = jax.vjp(lambda d: reference(d, lists, dense), inputs)
        return vjp(cotangent)[0], None

    with_reference_vjp = jax.custom_vjp(
        lambda inputs, lists, cfg: forward(inputs, lists, cfg), nondiff_argnums=(2,)
    )
    with_reference_vjp.defvjp(fwd, bwd)

    def call(inputs, lists, cfg: Config):
        if not runs_compiled(cfg, jax.tree.leaves(inputs)[0]):
            return reference(inputs, lists, cfg)
        return with_reference_vjp(inputs, lists, cfg)

    return call


class Term(NamedTuple):
    """One sum of a pass: a term (a pair formula of the index form, ``jaxsand.sph.pairs``) and the
    loop that sums it.

    loop          "neighbors" (each particle's list), "images" (the wall-image rows) or
                  "walls" (each particle and axis, ``pairs.wall_sum``)
    fn            the term
    vector        the term gives a vector contribution (else a scalar)
    include_self  "neighbors" only: add the term of j = i at r = 0
    width         > 0: a tensor term of the component form (``jaxsand.sph.pairs``), which
                  reads the pair vector by its components and gives ``width`` scalars
    """

    loop: str
    fn: Callable
    vector: bool = False
    include_self: bool = False
    width: int = 0


class PassInputs(NamedTuple):
    """The differentiable inputs of a pass. x [C, d]; v [C, d] or None; h [C] supports
    (``safe_support``); side a NamedTuple of [C] arrays; coef a NamedTuple of scalars."""

    x: jnp.ndarray
    v: jnp.ndarray | None
    h: jnp.ndarray
    side: NamedTuple
    coef: NamedTuple


class PassLists(NamedTuple):
    """What a pass reads and does not differentiate: nbr [C, K], the wall images (or None), the
    walls' geometry (or None) and rows [C] bool, the particles whose sums are wanted (None: all;
    the others' rows are zero, and the compiled loops skip them)."""

    nbr: jnp.ndarray
    images: NamedTuple | None = None
    walls: NamedTuple | None = None
    rows: jnp.ndarray | None = None
