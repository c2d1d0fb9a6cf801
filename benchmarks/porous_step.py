"""Porous step benchmark: the cost of the porous stage (thesis 3.4–3.5) in a mixed scene, the same
scene with its sand porous and not.

Scene (3D by default): box 0.9 × 0.3 × 0.4 m, a water column 0.3 × 0.3 × 0.26 m against the x = 0
wall and a damp sand bed (saturation 0.1) 0.6 × 0.3 × 0.06 m beside it, ``--spacing`` 0.01 m
(23,400 water and 10,800 sand particles: the thesis's mixed scene has 23,000 and 11,000). For
each of porous on and off: compile, run ``--warmup`` steps, then time ``--chunks`` chunks of
``--chunk`` steps and print the median ms per step.

    python benchmarks/porous_step.py                  # the default backend (compiled loops)
    python benchmarks/porous_step.py --spacing 0.02   # ~5,600 particles, a quick look
    python benchmarks/porous_step.py --dim 2 --spacing 0.005 --backend jax
"""

from __future__ import annotations

import argparse

import jax.numpy as jnp
from timing import develop, timed_chunks

from jaxsand import load_scene
from jaxsand.core.params import BACKENDS
from jaxsand.core.state import SAND, WATER


def mixed_scene(dim: int, spacing: float, backend: str, porous: bool) -> dict:
    box = [0.9, 0.3, 0.4] if dim == 3 else [0.9, 0.4]
    column = [0.3, 0.3, 0.26] if dim == 3 else [0.3, 0.26]
    bed_lo = [0.3, 0.0, 0.0] if dim == 3 else [0.3, 0.0]
    bed_hi = [0.9, 0.3, 0.06] if dim == 3 else [0.9, 0.06]
    sand = {"cohesion": 200.0}
    bed = {"material": "sand", "shape": "box", "lower": bed_lo, "upper": bed_hi}
    if porous:
        sand.update(porosity=0.4, permeability=1e-10)
        bed["saturation"] = 0.1
    return {
        "name": f"bench_porous_{dim}d",
        "domain": {"dim": dim, "lower": [0.0] * dim, "upper": box, "spacing": spacing},
        "time": {"duration": 1.0, "frame_every": 0.1},
        "sand": sand,
        "neighbors": {"backend": backend},
        "body": [
            {"material": "water", "shape": "box", "lower": [0.0] * dim, "upper": column},
            bed,
        ],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dim", type=int, default=3)
    ap.add_argument("--spacing", type=float, default=0.01)
    ap.add_argument("--backend", choices=BACKENDS, default="numba")
    ap.add_argument("--warmup", type=int, default=100)
    ap.add_argument("--chunk", type=int, default=20)
    ap.add_argument("--chunks", type=int, default=5)
    args = ap.parse_args()
    for porous in (False, True):
        scene = load_scene(mixed_scene(args.dim, args.spacing, args.backend, porous))
        kind = scene.state.kind
        n_w, n_s = int(jnp.sum(kind == WATER)), int(jnp.sum(kind == SAND))
        sim, cfg, compile_s = develop(scene, args.chunk, args.warmup)
        _, ms, (lo, hi), _ = timed_chunks(sim, scene.params, cfg, args.chunk, args.chunks)
        label = "on " if porous else "off"
        print(f"porous {label}: {n_w} water + {n_s} sand, {args.backend}: {ms:.1f} ms/step "
              f"(min {lo:.1f}, max {hi:.1f}), compile {compile_s:.0f} s")  # fmt: skip


if __name__ == "__main__":
    main()
