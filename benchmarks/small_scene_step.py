"""A step of a small 2D scene on each backend: where the compiled loops' fixed cost per step shows.

Scenes: "tank", the resting tank of tests/test_water_validation.py (0.3 m wide, water 0.3 m
deep), at ``--spacings`` (0.01 m: 900 particles, 0.005 m: 3,600); "column", the a = 0.5 sand
column of tests/test_sand_plastic_validation.py (0.2 × 0.1 m, elastoplastic, φ = 30°) at 20 and
40 across (200 and 800 particles). For each scene, size and backend: compile, run one frame, then
time ``--repeat`` frames and print the median ms per step with the range.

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


def column(across: int, backend: str):
    dx = 0.2 / across
    return load_scene(
        {
            "domain": {"dim": 2, "lower": [0.0, 0.0], "upper": [0.6, 0.125], "spacing": dx},
            "time": {"duration": 1.0, "frame_every": 0.05},
            "sand": {"friction_angle": 30.0},
            "neighbors": {"backend": backend},
            "body": [{"material": "sand", "shape": "box", "lower": [0, 0], "upper": [0.2, 0.1]}],
            "output": {"formats": [], "preview": False},
        }
    )


def ms_per_step(scene, repeat: int) -> tuple[int, list[float]]:
    """(particles, the ms per step of each timed frame)."""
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
    ap.add_argument("--across", default="20,40")
    args = ap.parse_args()
    cases = [("tank", tank, float(v)) for v in args.spacings.split(",")]
    cases += [("column", column, int(v)) for v in args.across.split(",")]
    print("| scene | particles | backend | ms/step (median) | min–max |\n|---|---|---|---|---|")
    for name, make, size in cases:
        for backend in args.backends.split(","):
            n, t = ms_per_step(make(size, backend), args.repeat)
            print(f"| {name} | {n} | {backend} | {np.median(t):.2f} | {min(t):.2f}–{max(t):.2f} |")


if __name__ == "__main__":
    main()
