"""Freed memory back to the system after a long compile (jaxsand.core.heap)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import pytest

from jaxsand.core import heap


def test_the_listener_trims_after_long_compiles_only():
    calls = []
    listener = heap.trim_listener(lambda: calls.append(1) or 1, min_seconds=1.0)
    listener(heap.COMPILE_EVENT, 2.5, fun_name="f")
    listener(heap.COMPILE_EVENT, 0.2, fun_name="f")  # short: left alone
    listener("/jax/core/compile/jaxpr_trace_duration", 9.0, fun_name="f")  # not a compile
    assert calls == [1]


def test_jax_reports_its_compiles_to_the_listener():
    """The event name is jax's own: a real compile reaches a listener registered as
    ``release_after_compiles`` registers its own (here with no least duration)."""
    calls = []
    listener = heap.trim_listener(lambda: calls.append(1) or 1, min_seconds=0.0)
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        jax.jit(lambda a: jnp.sin(a) * 3.0 + 1.25).lower(jnp.ones(7)).compile()
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    assert calls, "no backend compile event reached the listener"


def test_importing_jaxsand_registers_the_trim_where_glibc_has_one():
    if heap.malloc_trim() is None:
        pytest.skip("this C library has no malloc_trim")
    assert heap._registered and heap.release_after_compiles() is True
    assert heap.malloc_trim()() in (0, 1)
