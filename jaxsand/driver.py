"""Host driver: run a Scene frame by frame, check diagnostics between chunks, write outputs.

Each frame is one jitted chunk ``jaxsand.rollout.advance`` of ``steps_per_frame`` steps. After
each chunk the diagnostics flags are checked on the host (``jaxsand.core.errors.check``), and the
finished frame (with the surfaces of its materials, in 3D) is written to disk at once, so a run
that fails later keeps every frame it finished; summary.json is written at the end, or with the
error before it is re-raised. The one size a run grows by itself is the rows of wall images
(``NeighborConfig.wall_capacity``), which follow how much of the material is near the walls: a
chunk that needed more is run again from its start with WALL_GROWTH times the rows it needed
(one more compilation).

Long runs: after the initial frame, every ``checkpoint_every`` frames, at the end and when
Ctrl-C stops a run, OUT/checkpoint.npz is written with what the next chunk starts from (the
State, the neighbor list, the wall-image rows, the accumulated diagnostics, the frame times).
``simulate(..., resume=True)`` starts from it: the chunks after it are the same computations as
in a run that never stopped, so their frames are bit for bit the same.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import math
import signal
import sys
import threading
import time
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np
from tqdm import tqdm

from .core import errors
from .core.diagnostics import Diagnostics, merge
from .core.state import SAND, WATER, State
from .io import (
    CHECKPOINT,
    Checkpoint,
    FrameWriter,
    OutputError,
    frame_from_state,
    load_checkpoint,
    load_frames,
    write_checkpoint,
    write_json,
    write_npz,
)
from .physics.water import IMAGE_OVERFLOW
from .render import Solid, View, animation, collider_solid, preview
from .rollout import advance_jit, initialize, initialize_jit
from .scene import Scene
from .surface import material_surfaces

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


class Interrupted(KeyboardInterrupt):
    """Ctrl-C stopped a run after frame ``frame``; OUT/checkpoint.npz holds that frame."""

    def __init__(self, frame: int):
        super().__init__(f"stopped after frame {frame}")
        self.frame = frame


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
    max_collider_depth              the deepest a particle got inside the contact distance of a
                                    collider before the contact put it back [m]; None without
                                    colliders
    porous                          the porous stage's report (``physics.porous``) with porous
                                    sand, else None: water held in sand and in water particles
                                    at the end (kg), drawn in and given out over the run, water
                                    particles released and emitted, the largest saturation,
                                    pore fill and diffusion number, the emissions left unplaced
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
        "max_collider_depth": float(d["colliders"].max_depth) if "colliders" in d else None,
        "porous": _porous_summary(d["porous"]) if "porous" in d else None,
    }


def _porous_summary(report) -> dict:
    """The porous report's fields (``physics.porous.PorousReport``) as numbers, flags left out."""
    return {
        f: (int(v) if np.issubdtype(np.asarray(v).dtype, np.integer) else float(v))
        for f, v in zip(report._fields, report, strict=True)
        if f != "flags"
    }


def more_wall_rows(cfg, diag: Diagnostics):
    """cfg with WALL_GROWTH times the wall-image rows ``diag`` needed, at most the (2^d − 1) per
    slot that can never overflow."""
    rows = math.ceil(WALL_GROWTH * int(diag["densities"].wall_images))
    return cfg.replace(neighbors={"wall_capacity": min(rows, (2**cfg.dim - 1) * cfg.capacity)})


def fingerprint(scene: Scene) -> str:
    """A hash of what the frames of a run follow from: the Config, the Params, the initial State
    and the frame schedule (not the number of frames: a longer run may resume a shorter one)."""
    h = hashlib.sha256(repr((scene.cfg, scene.steps_per_frame, scene.frame_every)).encode())
    for leaf in jax.tree.leaves((scene.params, scene.state)):
        h.update(np.asarray(leaf).tobytes())
    return h.hexdigest()


def read_checkpoint(scene: Scene, out_dir: str | Path) -> Checkpoint:
    """The checkpoint in ``out_dir`` of a run of ``scene``; OutputError when there is none."""
    like = jax.eval_shape(functools.partial(initialize, cfg=scene.cfg), scene.state, scene.params)
    return load_checkpoint(Path(out_dir) / CHECKPOINT, like[2])


def _resume_from(scene: Scene, out: Path, scene_hash: str) -> tuple[Checkpoint, list[dict]]:
    """OUT's checkpoint and the frames 0..its frame read back from OUT; raises OutputError when
    either is missing or the checkpoint is not of the scene of ``scene_hash`` (``fingerprint``)."""
    ckpt = read_checkpoint(scene, out)
    if ckpt.fingerprint != scene_hash:
        raise OutputError(
            f"{out / CHECKPOINT} is of another scene (its Config, Params, bodies or frame "
            "schedule differ); run without --resume to start afresh"
        )
    frames = load_frames(out)[: ckpt.frame + 1]
    if len(frames) < ckpt.frame + 1:
        raise OutputError(
            f"{out} holds {len(frames)} of the frames 0..{ckpt.frame} that its checkpoint "
            'follows; resuming needs them all (formats "npz" or "vtk")'
        )
    return ckpt, frames


@contextlib.contextmanager
def _stop_on_ctrl_c():
    """Within, the first Ctrl-C (SIGINT) sets the yielded Event, for the run to stop after the
    chunk it is in; a second one raises KeyboardInterrupt at once. Off the main thread, where no
    signal handler can be set, Ctrl-C keeps its default."""
    stop = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return
    previous = signal.getsignal(signal.SIGINT)

    def handler(signum, frame):
        stop.set()
        signal.signal(signal.SIGINT, previous)
        print("\nstopping after this frame (Ctrl-C again to stop at once)", file=sys.stderr)

    signal.signal(signal.SIGINT, handler)
    try:
        yield stop
    finally:
        signal.signal(signal.SIGINT, previous)


def simulate(
    scene: Scene, out_dir: str | Path | None = None, progress: bool = True, resume: bool = False
) -> Result:
    """Run ``scene`` for its n_frames chunks of steps_per_frame steps.

    With ``out_dir``, writes frames and surfaces (scene.output["formats"]), preview.png and
    animation.gif (if scene.output["preview"]), checkpoint.npz and summary.json there. With
    ``resume``, continues from out_dir's checkpoint, keeping the frames up to it. Raises
    SimulationError when a diagnostics flag is raised (the message says what to change),
    OutputError when there is nothing to resume, and Interrupted after Ctrl-C.
    """
    cfg, params, spf = scene.cfg, scene.params, scene.steps_per_frame
    out = Path(out_dir) if out_dir is not None else None
    if resume and out is None:
        raise OutputError("resume needs the output folder of the run to continue")
    scene_hash = fingerprint(scene)
    ckpt, frames = _resume_from(scene, out, scene_hash) if resume else (None, [])
    times = [float(t) for t in ckpt.times] if ckpt else []
    formats, every = scene.output["formats"], scene.output["checkpoint_every"]
    writer = FrameWriter(out, formats, times) if out is not None else None
    if out is not None:
        _write_solid(out, cfg)
    summary = {
        "scene": scene.name,
        "dim": cfg.dim,
        "domain": {"lower": list(cfg.lower), "upper": list(cfg.upper), "spacing": cfg.spacing},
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
    # host counters a checkpoint carries over; max_clusters: most rigid clusters of a frame
    counters = dict(steps=0, max_clusters=0, run_s=0.0, compile_s=0.0, wall_s=0.0)
    counters.update(ckpt.counters if ckpt else {})
    wall0 = time.perf_counter() - counters["wall_s"]
    total = ckpt.diagnostics if ckpt else None

    def finish(error: str | None) -> dict:
        steps = counters["steps"]
        summary.update(
            steps=steps,
            frames=len(times),
            t=times[-1] if times else 0.0,
            wall_time_s=time.perf_counter() - wall0,
            compile_s=counters["compile_s"],
            ms_per_step=1e3 * counters["run_s"] / steps if steps else None,
            diagnostics=(
                _diagnostics(total, scene, cfg, counters["max_clusters"])
                if total is not None
                else None
            ),
            error=error,
        )
        if out is not None:
            write_json(out / "summary.json", summary)
        return summary

    def save(k: int, frame: dict) -> None:
        """Record frame k: keep it, write it (with its surfaces in 3D)."""
        times.append(float(frame["t"]))
        frames.append(frame)
        if writer is not None:
            surfaces = (
                material_surfaces(frame, cfg.spacing, cfg.lower, cfg.upper)
                if cfg.dim == 3 and "surface" in formats
                else None
            )
            writer.write(k, frame, surfaces)

    def checkpoint(k: int, state: State, nbrs) -> None:
        if out is None:
            return
        counters["wall_s"] = time.perf_counter() - wall0
        write_checkpoint(
            out / CHECKPOINT,
            Checkpoint(
                state, nbrs, total, k, np.array(times), cfg.image_rows, scene_hash, counters
            ),
        )

    try:
        if ckpt is None:
            state, nbrs, total = initialize_jit(scene.state, params, cfg)
            while errors.raised(total) & IMAGE_OVERFLOW:
                cfg = more_wall_rows(cfg, total)
                state, nbrs, total = initialize_jit(scene.state, params, cfg)
            errors.check(total, cfg, where="initial state")
            save(0, frame_from_state(state, 0.0))
            checkpoint(0, state, nbrs)
            k0 = 0
        else:
            state, nbrs, k0 = ckpt.state, ckpt.nbrs, ckpt.frame
            cfg = cfg.replace(neighbors={"wall_capacity": ckpt.wall_capacity})
        if progress:
            print(f"compiling {spf} steps per frame ...", file=sys.stderr, flush=True)
        compile_start = time.perf_counter()
        advance = advance_jit.lower(state, nbrs, params, cfg, spf).compile()
        counters["compile_s"] += time.perf_counter() - compile_start
        t_end = scene.n_frames * scene.frame_every
        bar = tqdm(
            total=scene.n_frames * spf,
            initial=min(k0, scene.n_frames) * spf,
            unit="step",
            desc=scene.name,
            disable=not progress,
        )
        with bar, _stop_on_ctrl_c() as stop:
            for k in range(k0 + 1, scene.n_frames + 1):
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
                counters["compile_s"] += recompile_s
                counters["run_s"] += time.perf_counter() - r0 - recompile_s
                counters["steps"] += spf
                total = merge(total, diag)
                counters["max_clusters"] = max(
                    counters["max_clusters"], int(getattr(diag["sand"], "n_clusters", 0))
                )
                errors.check(diag, cfg, where=f"frame {k}, t = {t:.4g} s")
                save(k, frame_from_state(state, t))
                if k % every == 0 or k == scene.n_frames or stop.is_set():
                    checkpoint(k, state, nbrs)
                bar.set_postfix_str(f"t = {t:.3f} of {t_end:.3f} s", refresh=False)
                bar.update(spf)
                if stop.is_set():
                    raise Interrupted(k)
        summary["particles_final"] = _counts(frames[-1]["kind"])
        if out is not None and scene.output["preview"]:
            view = View(cfg.lower, cfg.upper, cfg.spacing, _solid(out))
            preview(frames, out / "preview.png", view)
            animation(frames, out / "animation.gif", view)
    except BaseException as e:
        finish(str(e) if isinstance(e, errors.SimulationError) else f"{type(e).__name__}: {e}")
        raise
    return Result(state, frames, finish(None))


def redraw(out_dir: str | Path) -> list[Path]:
    """Draw OUT/preview.png and OUT/animation.gif again from the frames saved in OUT (npz, or
    else vtu) and the domain in OUT/summary.json; returns the two paths. Raises OutputError
    when OUT holds no frames or no summary."""
    out = Path(out_dir)
    frames = load_frames(out)
    if not frames:
        raise OutputError(
            f"no frames in {out} (neither {out / 'frames'}/frame_*.npz nor "
            f"{out / 'vtk'}/frame_*.vtu); run `jaxsand run SCENE -o {out}` first"
        )
    try:
        domain = json.loads((out / "summary.json").read_text())["domain"]
    except (OSError, ValueError, KeyError) as e:
        raise OutputError(
            f"cannot read the domain of the run from {out / 'summary.json'}: {e}"
        ) from None
    view = View(
        tuple(domain["lower"]), tuple(domain["upper"]), float(domain["spacing"]), _solid(out)
    )
    paths = [out / "preview.png", out / "animation.gif"]
    preview(frames, paths[0], view)
    animation(frames, paths[1], view)
    return paths


COLLIDERS_FILE = "colliders.npz"  # OUT/colliders.npz: the Solid the previews draw


def _write_solid(out: Path, cfg) -> None:
    """Write OUT/colliders.npz, the colliders as the previews draw them, for a run with any."""
    if cfg.colliders is not None:
        out.mkdir(parents=True, exist_ok=True)
        write_npz(out / COLLIDERS_FILE, collider_solid(cfg.colliders)._asdict())


def _solid(out: Path) -> Solid | None:
    """The Solid of OUT/colliders.npz, or None when the run had no colliders."""
    path = out / COLLIDERS_FILE
    if not path.is_file():
        return None
    with np.load(path) as data:
        return Solid(data["origin"], float(data["cell"]), data["inside"])
