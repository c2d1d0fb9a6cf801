"""The warm-up shared by the benchmark scripts: run the flow until it has developed, growing the
rows of wall images (``Config.wall_capacity``) the way ``jaxsand.simulate`` does, so the timed
steps run with the size the developed flow needs."""

from __future__ import annotations

import jax

from jaxsand import step as st
from jaxsand.driver import more_wall_rows
from jaxsand.errors import IMAGE_OVERFLOW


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
