"""The vocabulary of pair formulas, and their registry.

A pair formula (the Wendland kernel, the Tait pressure, the pressure force of a pair, ...) is
written once, in the module of its physics, as a function of scalars that uses only arithmetic,
the names defined here and other formulas (called by their bare names). The JAX pair sums call it
on arrays, where these names are jax.numpy's; the compiled loops (``jaxsand.backends.compiled``)
compile the same function with these names rebound to scalar versions. A literal is written
``F(0.5)``: the working precision on either side (a bare 0.5 would make a compiled loop compute
in float64). ``@formula`` registers a function so that the compiled loops can call it.
"""

from __future__ import annotations

import jax.numpy as jnp

sqrt = jnp.sqrt
maximum = jnp.maximum
minimum = jnp.minimum


def F(value):
    """A literal (or an integer) in the working precision: the value itself in JAX code, where
    Python numbers take the precision of the arrays they meet; float32 in the compiled loops."""
    return value


def floor_index(t):
    """The integer part of t >= 0 (an index): int32 arrays in JAX, an integer in the loops."""
    return jnp.floor(t).astype(jnp.int32)


FORMULAS: dict = {}  # name -> function, every registered formula


def formula(fn):
    """Register ``fn`` as a pair formula (its name must be unique across jaxsand)."""
    if fn.__name__ in FORMULAS and FORMULAS[fn.__name__] is not fn:
        raise ValueError(f"a pair formula named {fn.__name__!r} is registered twice")
    FORMULAS[fn.__name__] = fn
    return fn
