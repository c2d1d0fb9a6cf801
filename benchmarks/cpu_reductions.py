"""The "jax" backend's step with and without YNNPACK reductions (``jaxsand.core.xla``).

A 2D box of water (and one of sand) at three spacings, on the "jax" backend, timed in child
processes of this run: one with ``--xla_cpu_experimental_ynn_fusion_type=+reduce`` (jaxlib
0.10.2's default: reductions of some thousands of elements go to YNNPACK), one with jaxsand's
``-reduce``; the "numba" backend beside them for scale. Each child compiles, runs ``--warmup``
steps and prints the median ms per step of ``--chunks`` chunks of ``--chunk`` steps; the ratio
is taken in this run.

    python benchmarks/cpu_reductions.py
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

SPACINGS = (0.01, 0.005, 0.0025)


def box(material: str, spacing: float, backend: str) -> dict:
    return {
        "name": "bench_box_2d",
        "domain": {"dim": 2, "lower": [0.0, 0.0], "upper": [0.6, 0.45], "spacing": spacing},
        "time": {"duration": 1.0, "frame_every": 0.01},
        "neighbors": {"backend": backend},
        "body": [{"material": material, "shape": "box", "lower": [0.0, 0.0], "upper": [0.3, 0.3]}],
        "output": {"formats": [], "preview": False},
    }


def child(material: str, spacing: float, backend: str, chunk: int, chunks: int, warmup: int):
    import numpy as np
    from timing import develop, timed_chunks

    from jaxsand import load_scene

    scene = load_scene(box(material, spacing, backend))
    sim, cfg, _ = develop(scene, chunk, warmup)
    _, ms, _, _ = timed_chunks(sim, scene.params, cfg, chunk, chunks)
    return {"particles": int(np.sum(scene.state.kind != 0)), "ms": ms}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--chunk", type=int, default=50)
    ap.add_argument("--chunks", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=100)
    ap.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        material, spacing, backend = args.child
        out = child(material, float(spacing), backend, args.chunk, args.chunks, args.warmup)
        print(json.dumps(out))
        return
    runs = {"+reduce": "jax", "-reduce": "jax", "numba": "numba"}
    print("| material | particles | jax, YNNPACK reductions [ms] | jax, jaxsand's default [ms] "
          "| ratio | numba [ms] |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for material in ("water", "sand"):
        for spacing in SPACINGS:
            got = {}
            for name, backend in runs.items():
                value = "-reduce" if name == "numba" else name
                env = dict(os.environ, XLA_FLAGS=f"--xla_cpu_experimental_ynn_fusion_type={value}")
                cmd = [sys.executable, __file__, "--child", material, str(spacing), backend,
                       "--chunk", str(args.chunk), "--chunks", str(args.chunks),
                       "--warmup", str(args.warmup)]  # fmt: skip
                proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
                got[name] = json.loads(proc.stdout.strip().splitlines()[-1])
            slow, fast = got["+reduce"]["ms"], got["-reduce"]["ms"]
            print(f"| {material} | {got['numba']['particles']:,} | {slow:.2f} | {fast:.2f} | "
                  f"{slow / fast:.1f}× | {got['numba']['ms']:.2f} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
