"""Giving a long compile's freed memory back to the system (importing jaxsand does it).

XLA's CPU compiler works in its own threads' malloc arenas and frees most of that memory when it
is done, but glibc keeps freed memory in the arenas rather than returning it, and the buffers of
the first run are then allocated on top. A reverse-mode gradient through a 1,000-step rollout of
5,000 sand particles (``benchmarks/sand_gradient_cost.py``) held 1,482 MB after its compile,
1,913 MB at the peak of its run; with the freed memory returned after the compile, 656 MB and
1,155 MB (docs/benchmarks.md). ``release_after_compiles`` therefore has ``malloc_trim(0)``
called after every compile that took at least ``MIN_COMPILE_S`` (short compiles free little, and
a trim walks the whole heap), through JAX's monitoring events. Where the C library has no
``malloc_trim`` (not glibc), nothing is registered.
"""

from __future__ import annotations

import ctypes
import ctypes.util
from collections.abc import Callable

import jax

COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"  # jax._src.dispatch's name
MIN_COMPILE_S = 1.0  # [s] compiles shorter than this are left alone

_registered: list[Callable] = []


def malloc_trim() -> Callable[[], int] | None:
    """The C library's ``malloc_trim(0)`` as a function of no arguments (it returns 1 where memory
    went back to the system), or None where there is none."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        trim = libc.malloc_trim
    except (OSError, AttributeError, TypeError):
        return None
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return lambda: trim(0)


def trim_listener(trim: Callable[[], int], min_seconds: float = MIN_COMPILE_S) -> Callable:
    """A listener of JAX's event durations that calls ``trim`` after a backend compile of at least
    ``min_seconds``."""

    def listener(event: str, duration: float, **_) -> None:
        if event == COMPILE_EVENT and duration >= min_seconds:
            trim()

    return listener


def release_after_compiles(min_seconds: float = MIN_COMPILE_S) -> bool:
    """Register ``trim_listener`` once per process; returns whether one is registered."""
    if not _registered:
        trim = malloc_trim()
        if trim is None:
            return False
        listener = trim_listener(trim, min_seconds)
        jax.monitoring.register_event_duration_secs_listener(listener)
        _registered.append(listener)
    return True
