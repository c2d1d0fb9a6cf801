"""What the benchmark scripts share: compile, run the flow until it has developed (growing the rows
of wall images, ``Config.wall_capacity``, the way ``jaxsand.simulate`` does, so the timed steps
run with the size the developed flow needs), then time chunks of steps."""

from __future__ import annotations

import time

import jax
import numpy as np

from jaxsand import step as st
from jaxsand.driver import more_wall_rows
from jaxsand.errors import IMAGE_OVERFLOW, check


def warm_up(state, params, cfg, chunk: int, n_chunks: int):
    """``n_chunks`` chunks of ``chunk`` steps; a chunk that overflowed the wall images is rerun
    with more rows. Returns (state, cfg)."""
    for _ in range(n_chunks):
        start = state
        state, diag = st.advance_jit(start, params, cfg, chunk)
        while int(diag.flags) & IMAGE_OVERFLOW:
            cfg = more_wall_rows(cfg, diag)
            state, diag = st.advance_jit(start, params, cfg, chunk)
    return jax.block_until_ready(state), cfg


def develop(scene, chunk: int, warmup: int):
    """Compile the first chunk of ``scene`` (timed) and warm up to ``warmup`` steps.
    Returns (state, cfg, compile seconds)."""
    cfg, params = scene.cfg, scene.params
    t0 = time.perf_counter()
    state, _ = st.initialize_jit(scene.state, params, cfg)
    state, _ = st.advance_jit(state, params, cfg, chunk)
    jax.block_until_ready(state)
    compile_s = time.perf_counter() - t0
    state, cfg = warm_up(state, params, cfg, chunk, max(warmup // chunk - 1, 0))
    return state, cfg, compile_s


def timed_chunks(state, params, cfg, chunk: int, chunks: int):
    """``chunks`` timed chunks of ``chunk`` steps, each checked. Returns (state, median ms per
    step, (min, max) ms per step, the chunks' diagnostics)."""
    times, diags = [], []
    for _ in range(chunks):
        t0 = time.perf_counter()
        state, diag = st.advance_jit(state, params, cfg, chunk)
        jax.block_until_ready(state)
        times.append((time.perf_counter() - t0) / chunk)
        check(diag, cfg)
        diags.append(diag)
    ms = 1e3 * np.array(times)
    return state, float(np.median(ms)), (float(ms.min()), float(ms.max())), diags
