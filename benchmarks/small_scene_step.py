"""A step of a small 2D scene on each backend: where the compiled loops' fixed cost per step shows.

Scene: the resting tank of tests/test_water_validation.py (0.3 m wide, water 0.3 m deep, 2D),
at ``--spacings`` (0.01 m: 900 particles, 0.005 m: 3,600). For each spacing and backend: compile,
run one frame, then time ``--repeat`` frames and print the median ms per step with the range.

    python benchmarks/small_scene_step.py
    python benchmarks/small_scene_step.py --spacings 0.01,0.005,0.0025 --repeat 5
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from jaxsand import load_scene
from jaxsand import rollout as ro
from jaxsand.core.params import BACKENDS


def tank(spacing: float, backend: str):
    return load_scene(
        {
            "domain": {"dim": 2, "lower": [0.0, 0.0], "upper": [0.3, 0.45], "spacing": spacing},
            "time": {"duration": 1.0, "frame_every": 0.05},
            "water": {"artificial_viscosity": 0.1},
            "neighbors": {"backend": backend},
            "body": [
                {"material": "water", "shape": "box", "lower": [0.0, 0.0], "upper": [0.3, 0.3]}
            ],
            "output": {"formats": [], "preview": False},
        }
    )


def ms_per_step(spacing: float, backend: str, repeat: int) -> tuple[int, list[float]]:
    """(particles, the ms per step of each timed frame)."""
    scene = tank(spacing, backend)
    cfg, params, n = scene.cfg, scene.params, scene.steps_per_frame
    s, nbrs, _ = ro.initialize_jit(scene.state, params, cfg)
    s, nbrs, _ = ro.advance_jit(s, nbrs, params, cfg, n)  # compiles
    jax.block_until_ready(s.x)
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        s, nbrs, _ = ro.advance_jit(s, nbrs, params, cfg, n)
        jax.block_until_ready(s.x)
        times.append(1e3 * (time.perf_counter() - t0) / n)
    return int(np.asarray(scene.state.alive).sum()), times


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--spacings", default="0.01,0.005")
    ap.add_argument("--backends", default=",".join(BACKENDS))
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    print("| particles | backend | ms/step (median) | min–max |\n|---|---|---|---|")
    for spacing in (float(v) for v in args.spacings.split(",")):
        for backend in args.backends.split(","):
            n, t = ms_per_step(spacing, backend, args.repeat)
            print(f"| {n} | {backend} | {np.median(t):.2f} | {min(t):.2f}–{max(t):.2f} |")


if __name__ == "__main__":
    main()
