"""Diagnostics are data: each stage reports a record of scalars and declares how it reduces.

A step's diagnostics is a dict {stage name: record}. A record is a NamedTuple of scalar arrays
whose class attribute ``REDUCE`` maps each field to how it accumulates over steps (``MAX``,
``SUM``, ``LAST`` or ``OR``); ``merge`` is the one generic accumulation. Conditions a run must not
go on with are bit flags in a record's ``flags`` field: a stage declares each with ``new_flag``
and the message that says what to change, and ``jaxsand.core.errors.check`` turns the raised
flags of any diagnostics into one exception.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

MAX, SUM, LAST, OR = "max", "sum", "last", "or"
_REDUCERS = {
    MAX: jnp.maximum,
    SUM: jnp.add,
    LAST: lambda a, b: b,
    OR: jnp.bitwise_or,
}

Diagnostics = dict  # {stage name: record}


def merge(a: Diagnostics, b: Diagnostics) -> Diagnostics:
    """Accumulate the diagnostics of two spans of steps, b after a, field by field as each
    record's ``REDUCE`` declares."""
    out = {}
    for name, rec in b.items():
        how = type(rec).REDUCE
        out[name] = type(rec)(
            *[_REDUCERS[how[f]](x, y) for f, x, y in zip(rec._fields, a[name], rec, strict=True)]
        )
    return out


def zeros_like(diag_shapes) -> Diagnostics:
    """Diagnostics of zeros shaped like ``diag_shapes`` (e.g. from ``jax.eval_shape``)."""
    return jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), diag_shapes)


def flags(diag: Diagnostics) -> jnp.ndarray:
    """The OR of the ``flags`` fields of every record (int32; batched diagnostics stay batched)."""
    out = jnp.int32(0)
    for rec in diag.values():
        if "flags" in rec._fields:
            out = out | rec.flags
    return out


class Flag:
    """A condition that stops a run: its bit, a name, and ``message(diag, cfg) -> str``."""

    def __init__(self, bit: int, name: str, message: Callable):
        self.bit, self.name, self.message = bit, name, message


FLAGS: list[Flag] = []  # in the order they were declared; messages are joined in this order


def new_flag(name: str, message: Callable) -> int:
    """Declare a flag; returns its bit. ``message(diag, cfg)`` says what to change."""
    for f in FLAGS:
        if f.name == name:
            return f.bit
    bit = 1 << len(FLAGS)
    FLAGS.append(Flag(bit, name, message))
    return bit


def set_if(condition, bit: int) -> jnp.ndarray:
    """``bit`` where ``condition`` holds, else 0 (int32)."""
    return jnp.where(condition, bit, 0).astype(jnp.int32)
