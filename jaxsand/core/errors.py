"""The host side of the diagnostics: raised flags become one exception that says what to change."""

from __future__ import annotations

import numpy as np

from .diagnostics import FLAGS, Diagnostics, flags


class SimulationError(RuntimeError):
    """A run stopped because a diagnostics flag was raised; the message says what to change."""


def raised(diag: Diagnostics) -> int:
    """The flags raised anywhere in ``diag`` (batched diagnostics are ORed over the batch)."""
    return int(np.bitwise_or.reduce(np.atleast_1d(np.asarray(flags(diag)))))


def needed(value) -> int:
    """The largest of a (possibly batched) diagnostics count, as an int."""
    return int(np.max(np.asarray(value)))


def check(diag: Diagnostics, cfg, where: str = "") -> None:
    """Raise SimulationError, with the message of every raised flag, if any flag is raised."""
    bits = raised(diag)
    if not bits:
        return
    at = f" ({where})" if where else ""
    msgs = [f.message(diag, cfg) for f in FLAGS if bits & f.bit]
    raise SimulationError("simulation stopped" + at + ": " + "; ".join(msgs))
