"""What the benchmark scripts share: compile, run the flow until it has developed (growing the
rows of wall images, ``NeighborConfig.wall_capacity``, the way ``jaxsand.simulate`` does, so the
timed steps run with the size the developed flow needs), then time chunks of steps."""

from __future__ import annotations

import time

import jax
import numpy as np

from jaxsand import rollout as ro
from jaxsand.core.errors import check, raised
from jaxsand.driver import more_wall_rows
from jaxsand.physics.water import IMAGE_OVERFLOW


def warm_up(sim, params, cfg, chunk: int, n_chunks: int):
    """``n_chunks`` chunks of ``chunk`` steps from sim = (state, nbrs); a chunk that overflowed
    the wall images is rerun with more rows. Returns (sim, cfg)."""
    for _ in range(n_chunks):
        start = sim
        *sim, diag = ro.advance_jit(*start, params, cfg, chunk)
        while raised(diag) & IMAGE_OVERFLOW:
            cfg = more_wall_rows(cfg, diag)
            *sim, diag = ro.advance_jit(*start, params, cfg, chunk)
    return jax.block_until_ready(tuple(sim)), cfg


def develop(scene, chunk: int, warmup: int):
    """Compile the first chunk of ``scene`` (timed) and warm up to ``warmup`` steps.
    Returns ((state, nbrs), cfg, compile seconds)."""
    cfg, params = scene.cfg, scene.params
    t0 = time.perf_counter()
    state, nbrs, _ = ro.initialize_jit(scene.state, params, cfg)
    *sim, _ = ro.advance_jit(state, nbrs, params, cfg, chunk)
    jax.block_until_ready(sim)
    compile_s = time.perf_counter() - t0
    sim, cfg = warm_up(tuple(sim), params, cfg, chunk, max(warmup // chunk - 1, 0))
    return sim, cfg, compile_s


def timed_chunks(sim, params, cfg, chunk: int, chunks: int):
    """``chunks`` timed chunks of ``chunk`` steps from sim = (state, nbrs), each checked.
    Returns (sim, median ms per step, (min, max) ms per step, the chunks' diagnostics)."""
    times, diags = [], []
    for _ in range(chunks):
        t0 = time.perf_counter()
        *sim, diag = ro.advance_jit(*sim, params, cfg, chunk)
        jax.block_until_ready(sim)
        times.append((time.perf_counter() - t0) / chunk)
        check(diag, cfg)
        diags.append(diag)
    ms = 1e3 * np.array(times)
    return tuple(sim), float(np.median(ms)), (float(ms.min()), float(ms.max())), diags
