"""Water step benchmark: the 3D dam break of ~35,000 particles, and a scaling run.

Scene: tank 3.22 × 1 × 1 m, water 1.228 × 1 × 0.55 m at one end, spacing 0.0268 m, float32.
For each size: compile, run `--warmup` steps so the flow develops, then time `--chunks` chunks of
`--chunk` steps (neighbor rebuilds included, as they fall) and print the median ms per step,
the mean neighbors per particle, the rebuilds and the peak memory of the process.

    python benchmarks/water_step.py                  # the 35k scene, compiled pair loops
    python benchmarks/water_step.py --scaling        # also ~4k, 16k and 64k particles
    python benchmarks/water_step.py --compare jax    # and the 35k scene on the JAX pair sums

The peak memory is read before the ``--compare`` run, so it is that of the first configuration.
"""

from __future__ import annotations

import argparse
import resource

import jax
import numpy as np
from timing import develop, timed_chunks

from jaxsand import load_scene
from jaxsand.core.params import BACKENDS


def dam_break_scene(spacing: float, support: float, backend: str = "numba") -> dict:
    return {
        "name": "bench_dam_break_3d",
        "domain": {
            "dim": 3,
            "lower": [0.0, 0.0, 0.0],
            "upper": [3.22, 1.0, 1.0],
            "spacing": spacing,
            "support": support,
        },
        "time": {"duration": 1.0, "frame_every": 0.1},
        "water": {"density": 1000.0, "viscosity": 1.0e-3},
        "body": [
            {
                "material": "water",
                "shape": "box",
                "lower": [0.0, 0.0, 0.0],
                "upper": [1.228, 1.0, 0.55],
            }
        ],
        "neighbors": {"backend": backend},
        "output": {"formats": [], "preview": False},
    }


def measure(
    spacing: float, support: float, warmup: int, chunk: int, chunks: int, backend: str
) -> dict:
    scene = load_scene(dam_break_scene(spacing, support, backend))
    params = scene.params
    n = int(np.sum(np.asarray(scene.state.alive)))
    sim, cfg, compile_s = develop(scene, chunk, warmup)
    (state, nbrs), ms, spread, diags = timed_chunks(sim, params, cfg, chunk, chunks)
    rebuilds = sum(int(d["neighbors"].rebuilds) for d in diags)
    nbr = np.asarray(nbrs.nbr)[np.asarray(state.alive)]
    return {
        "particles": n,
        "capacity": cfg.capacity,
        "K": cfg.neighbors.capacity,
        "wall_rows": cfg.image_rows,
        "ms_per_step": ms,
        "ms_spread": spread,
        "neighbors_per_particle": float(np.mean(np.sum(nbr < cfg.capacity, axis=1))),
        "rebuild_every": chunk * chunks / max(rebuilds, 1),
        "dt": cfg.dt,
        "compile_s": compile_s,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--support", type=float, default=2.0, help="kernel support in spacings")
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--chunk", type=int, default=20)
    ap.add_argument("--chunks", type=int, default=10)
    ap.add_argument("--scaling", action="store_true", help="also run ~4k, 16k and 64k particles")
    ap.add_argument("--backend", choices=BACKENDS, default="numba")
    ap.add_argument("--compare", choices=BACKENDS, help="also time the 35k scene with this")
    args = ap.parse_args()
    spacings = [0.0268]
    if args.scaling:
        spacings = [0.0268 * (35742 / n) ** (1 / 3) for n in (4000, 16000)] + spacings
        spacings.append(0.0268 * (35742 / 64000) ** (1 / 3))
    print(
        f"jax {jax.__version__} on {jax.devices()[0].platform}, float32, support "
        f"{args.support} spacings"
    )
    print(
        "| backend | particles | ms/step (median) | min–max | µs/particle/step | neighbors | "
        "rebuild every | wall-image rows | peak RSS MB |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    runs = [(dx, args.backend) for dx in spacings]
    if args.compare:
        runs.append((0.0268, args.compare))
    medians = {}
    for dx, loop in runs:
        r = measure(dx, args.support, args.warmup, args.chunk, args.chunks, loop)
        medians[(r["particles"], loop)] = r["ms_per_step"]
        print(
            f"| {loop} | {r['particles']} | {r['ms_per_step']:.1f} | {r['ms_spread'][0]:.1f}–"
            f"{r['ms_spread'][1]:.1f} | {1e3 * r['ms_per_step'] / r['particles']:.2f} | "
            f"{r['neighbors_per_particle']:.1f} | {r['rebuild_every']:.1f} steps | "
            f"{r['wall_rows']} | {r['peak_rss_mb']:.0f} |",
            flush=True,
        )
    if args.compare:
        n = max(p for p, loop in medians if loop == args.compare)
        ratio = medians[(n, args.compare)] / medians[(n, args.backend)]
        print(f"\n{args.compare} / {args.backend} at {n} particles: {ratio:.2f}x")


if __name__ == "__main__":
    main()
