"""Host driver: run a Scene frame by frame, check diagnostics between chunks, write outputs.

Each frame is one jitted chunk ``jaxsand.rollout.advance`` of ``steps_per_frame`` steps. After
each chunk the diagnostics flags are checked on the host (``jaxsand.core.errors.check``), and the
finished frame is written to disk at once, so a run that fails later keeps every frame it
finished; summary.json is written at the end, or with the error before it is re-raised. The one
size a run grows by itself is the rows of wall images (``NeighborConfig.wall_capacity``), which
follow how much of the material is near the walls: a chunk that needed more is run again from
its start with WALL_GROWTH times the rows it needed (one more compilation).
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np
from tqdm import tqdm

from .core import errors
from .core.diagnostics import Diagnostics, merge
from .core.state import SAND, WATER, State
from .io import FrameWriter, frame_from_state, write_json
from .physics.water import IMAGE_OVERFLOW
from .render import preview
from .rollout import advance_jit, initialize_jit
from .scene import Scene

WALL_GROWTH = 1.5  # a chunk that overflowed the wall images is rerun with this x the rows needed


class Result(NamedTuple):
    """What ``simulate`` returns.

    state    the final State (all C slots)
    frames   frame dicts (see jaxsand.io), the initial state first, then one per chunk
    summary  the dict written to summary.json
    """

    state: State
    frames: list[dict]
    summary: dict


def _counts(kind: np.ndarray) -> dict:
    water, sand = int(np.sum(kind == WATER)), int(np.sum(kind == SAND))
    return {"water": water, "sand": sand, "total": water + sand}


def _diagnostics(diag: Diagnostics, scene: Scene, cfg, max_clusters: int) -> dict:
    """The summary's diagnostics of the accumulated ``diag``; ``sand`` is None without sand.

    sand                            the sand stage's report (``physics.sand``): the counts of
                                    the last step (n_sand, n_yielding; with the clusters model
                                    n_rigid, n_clusters, cluster_rounds the most
                                    label-propagation rounds of a step, and max_n_clusters the
                                    most rigid clusters at the end of any frame)
    """
    d = jax.device_get(diag)
    nb, dens, sd, health = d["neighbors"], d["densities"], d["sand"], d["boundaries"]
    has_sand = bool(np.any(np.asarray(scene.state.kind) == SAND))
    sand = {f: int(getattr(sd, f)) for f in sd._fields if f != "flags"}
    if "n_clusters" in sand:
        sand["max_n_clusters"] = max(max_clusters, sand["n_clusters"])
    return {
        "max_neighbors": int(nb.max_neighbors),
        "neighbor_capacity": cfg.neighbors.capacity,
        "wall_images": int(dens.wall_images),
        "wall_capacity": cfg.image_rows,
        "max_occupancy": int(nb.max_occupancy),
        "cell_capacity": cfg.neighbors.cell_capacity,
        "max_speed": float(health.max_speed),
        "max_compression": float(dens.max_compression),
        "rebuilds": int(nb.rebuilds),
        "kinetic_energy": float(health.kinetic_energy),
        "sand": sand if has_sand else None,
    }


def more_wall_rows(cfg, diag: Diagnostics):
    """cfg with WALL_GROWTH times the wall-image rows ``diag`` needed, at most the (2^d − 1) per
    slot that can never overflow."""
    rows = math.ceil(WALL_GROWTH * int(diag["densities"].wall_images))
    return cfg.replace(neighbors={"wall_capacity": min(rows, (2**cfg.dim - 1) * cfg.capacity)})


def simulate(scene: Scene, out_dir: str | Path | None = None, progress: bool = True) -> Result:
    """Run ``scene`` for its n_frames chunks of steps_per_frame steps.

    With ``out_dir``, writes frames (scene.output["formats"]), preview.png (if
    scene.output["preview"]) and summary.json there. Raises SimulationError when a diagnostics
    flag is raised; the message says what to change.
    """
    cfg, params, spf = scene.cfg, scene.params, scene.steps_per_frame
    out = Path(out_dir) if out_dir is not None else None
    writer = FrameWriter(out, scene.output["formats"]) if out is not None else None
    summary = {
        "scene": scene.name,
        "dim": cfg.dim,
        "particles": _counts(np.asarray(scene.state.kind)),
        "particles_final": None,
        "capacity": cfg.capacity,
        "dt": cfg.dt,
        "steps_per_frame": spf,
        "backend": cfg.backend,
        "steps": 0,
        "frames": 0,
        "t": 0.0,
        "error": None,
    }
    frames: list[dict] = []
    wall0 = time.perf_counter()
    run_s, compile_s = 0.0, 0.0
    total = None
    max_clusters = 0  # most rigid clusters at the end of a frame

    def finish(error: str | None) -> dict:
        summary.update(
            frames=len(frames),
            t=float(frames[-1]["t"]) if frames else 0.0,
            wall_time_s=time.perf_counter() - wall0,
            compile_s=compile_s,
            ms_per_step=1e3 * run_s / summary["steps"] if summary["steps"] else None,
            diagnostics=(
                _diagnostics(total, scene, cfg, max_clusters) if total is not None else None
            ),
            error=error,
        )
        if out is not None:
            write_json(out / "summary.json", summary)
        return summary

    try:
        state, nbrs, total = initialize_jit(scene.state, params, cfg)
        while errors.raised(total) & IMAGE_OVERFLOW:
            cfg = more_wall_rows(cfg, total)
            state, nbrs, total = initialize_jit(scene.state, params, cfg)
        errors.check(total, cfg, where="initial state")
        frames.append(frame_from_state(state, 0.0))
        if writer is not None:
            writer.write(0, frames[-1])
        if progress:
            print(f"compiling {spf} steps per frame ...", file=sys.stderr, flush=True)
        compile_start = time.perf_counter()
        advance = advance_jit.lower(state, nbrs, params, cfg, spf).compile()
        compile_s = time.perf_counter() - compile_start
        bar = tqdm(total=scene.n_frames * spf, unit="step", desc=scene.name, disable=not progress)
        with bar:
            for k in range(1, scene.n_frames + 1):
                t = k * scene.frame_every
                r0 = time.perf_counter()
                start, recompile_s = (state, nbrs), 0.0
                state, nbrs, diag = jax.block_until_ready(advance(*start, params))
                while errors.raised(diag) & IMAGE_OVERFLOW:
                    cfg = more_wall_rows(cfg, diag)
                    bar.write(f"frame {k}: [neighbors] wall_capacity raised to {cfg.image_rows}")
                    c0 = time.perf_counter()
                    advance = advance_jit.lower(*start, params, cfg, spf).compile()
                    recompile_s += time.perf_counter() - c0
                    state, nbrs, diag = jax.block_until_ready(advance(*start, params))
                compile_s += recompile_s
                run_s += time.perf_counter() - r0 - recompile_s
                summary["steps"] += spf
                total = merge(total, diag)
                max_clusters = max(max_clusters, int(getattr(diag["sand"], "n_clusters", 0)))
                errors.check(diag, cfg, where=f"frame {k}, t = {t:.4g} s")
                frames.append(frame_from_state(state, t))
                if writer is not None:
                    writer.write(k, frames[-1])
                bar.set_postfix_str(f"t = {t:.3f} s", refresh=False)
                bar.update(spf)
        summary["particles_final"] = _counts(frames[-1]["kind"])
        if out is not None and scene.output["preview"]:
            preview(frames, out / "preview.png", cfg)
    except BaseException as e:
        finish(str(e) if isinstance(e, errors.SimulationError) else f"{type(e).__name__}: {e}")
        raise
    return Result(state, frames, finish(None))
