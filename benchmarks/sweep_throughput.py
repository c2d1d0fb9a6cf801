"""A vmapped sweep of 16 parameter sets against 16 single runs: the same measures (allclose), and
the throughput of each (runs per second, medians after the jit warm-up, in the same process).

The scene is examples/sand_column_fit_2d.toml at ``--spacing`` for ``--duration`` seconds; the
sets are a 4 × 4 grid of φ in [25°, 40°] and c in [0, 200] Pa.

    python benchmarks/sweep_throughput.py --spacing 0.01 --duration 0.2
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from fitting import parameters as fp
from fitting.cli import observables
from fitting.sweep import grid, sweep
from jaxsand import load_scene

EXAMPLE = Path(__file__).parent.parent / "examples" / "sand_column_fit_2d.toml"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--spacing", type=float, default=0.01)
    ap.add_argument("--duration", type=float, default=0.2)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    text = EXAMPLE.read_text().replace("spacing = 0.0043", f"spacing = {args.spacing:g}")
    text = text.replace("duration = 0.4", f"duration = {args.duration:g}")
    text = text.replace("frame_every = 0.1", f"frame_every = {args.duration:g}")
    import tomllib

    scene = load_scene(tomllib.loads(text))
    params = fp.lookup("friction_angle,cohesion")
    sets = grid({"friction_angle": np.linspace(25.0, 40.0, 4), "cohesion": np.linspace(0, 200, 4)})
    values = np.stack([sets["friction_angle"], sets["cohesion"]], axis=1)

    def fn(v):
        return observables(scene, v, params)

    single = jax.jit(fn)

    def singles():
        return [jax.device_get(single(jnp.asarray(v, jnp.float32))) for v in values]

    def batch():
        return sweep(fn, values)

    one, many = singles(), batch()  # warm-up (compiles)
    for k in many:
        np.testing.assert_allclose(many[k], [o[k] for o in one], rtol=1e-5, atol=1e-6)
    t_single, t_batch = [], []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        singles()
        t_single.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        batch()
        t_batch.append(time.perf_counter() - t0)
    n = int(np.sum(np.asarray(scene.state.kind) != 0))
    ts, tb = float(np.median(t_single)), float(np.median(t_batch))
    print(f"{n} particles, {scene.n_frames * scene.steps_per_frame} steps, 16 sets, "
          f"{len(jax.devices())} device(s); vmapped equals singles (rtol 1e-5)")  # fmt: skip
    print("| | wall [s] | runs/s |\n|---|---|---|")
    print(f"| 16 single runs | {ts:.2f} | {16 / ts:.2f} |")
    print(f"| one vmapped sweep | {tb:.2f} | {16 / tb:.2f} |")
    print(f"throughput ratio (sweep / singles): {ts / tb:.2f}")


if __name__ == "__main__":
    main()
