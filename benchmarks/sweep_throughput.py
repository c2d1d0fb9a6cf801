"""A sweep of 16 parameter sets against 16 single runs: the same measures (allclose), and the
throughput of each (runs per second), after the jit warm-up.

The scene is examples/sand_column_fit_2d.toml at ``--spacing`` for ``--duration`` seconds; the
sets are a 4 × 4 grid of φ in [25°, 40°] and c in [0, 200] Pa. Two child processes, one after
the other in this run: one on one jax device (as a plain ``python`` session starts), one with a
device per CPU core (``XLA_FLAGS=--xla_force_host_platform_device_count``, as ``jaxsand sweep``
starts). Each times, in ``--repeat`` rounds, the 16 single runs and the sweep with each
device's share vmapped and mapped (``fitting.sweep.batched``), one after another within a round,
so that a drift of the machine's speed reaches all three alike. It prints the medians of the
times, and the medians over the rounds of each sweep's throughput over the single runs of its
round (a single run takes the same time in either process).

    python benchmarks/sweep_throughput.py --spacing 0.01 --duration 0.2
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

EXAMPLE = Path(__file__).parent.parent / "examples" / "sand_column_fit_2d.toml"


def child(spacing: float, duration: float, repeat: int) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np
    import tomllib

    from fitting import parameters as fp
    from fitting.cli import observables
    from fitting.sweep import grid, sweep
    from jaxsand import load_scene

    text = EXAMPLE.read_text().replace("spacing = 0.0043", f"spacing = {spacing:g}")
    text = text.replace("duration = 0.4", f"duration = {duration:g}")
    text = text.replace("frame_every = 0.1", f"frame_every = {duration:g}")
    scene = load_scene(tomllib.loads(text))
    params = fp.lookup("friction_angle,cohesion")
    sets = grid({"friction_angle": np.linspace(25.0, 40.0, 4), "cohesion": np.linspace(0, 200, 4)})
    values = np.stack([sets["friction_angle"], sets["cohesion"]], axis=1)

    def fn(v):
        return observables(scene, v, params)

    single = jax.jit(fn)
    cases = {
        "singles": lambda: [jax.device_get(single(jnp.asarray(v, jnp.float32))) for v in values],
        "vmap": lambda: sweep(fn, values, batch="vmap"),
        "map": lambda: sweep(fn, values, batch="map"),
    }
    out = {"devices": len(jax.devices()), "particles": int(np.sum(scene.state.kind != 0)),
           "steps": scene.n_frames * scene.steps_per_frame}  # fmt: skip
    reference = None
    for name, run in cases.items():
        result = run()  # warm-up (compiles)
        if name == "singles":
            reference = {k: np.array([r[k] for r in result]) for k in result[0]}
        else:
            for k in reference:
                np.testing.assert_allclose(result[k], reference[k], rtol=1e-5, atol=1e-6)
    # rounds of one timing of each case, so that a drift of the machine's speed reaches all
    # cases alike; the ratios are taken within each round
    times = {name: [] for name in cases}
    for _ in range(repeat):
        for name, run in cases.items():
            t0 = time.perf_counter()
            run()
            times[name].append(time.perf_counter() - t0)
    for name in cases:
        out[name] = float(np.median(times[name]))
        out[f"{name}_ratio"] = float(np.median(np.array(times["singles"]) / times[name]))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--spacing", type=float, default=0.01)
    ap.add_argument("--duration", type=float, default=0.2)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args.spacing, args.duration, args.repeat)))
        return
    runs = []
    for count in (1, os.cpu_count() or 1):
        env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={count}")
        cmd = [sys.executable, __file__, "--child", "--spacing", str(args.spacing),
               "--duration", str(args.duration), "--repeat", str(args.repeat)]  # fmt: skip
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
        runs.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    print(f"{runs[0]['particles']} particles, {runs[0]['steps']} steps, 16 sets; the sweeps "
          f"equal the single runs (rtol 1e-5); medians of {args.repeat} rounds")  # fmt: skip
    print(
        "| devices | 16 single runs [s] | sweep, vmap [s] | sweep, map [s] | "
        "throughput, vmap / singles | map / singles |"
    )
    print("|---|---|---|---|---|---|")
    for r in runs:
        print(f"| {r['devices']} | {r['singles']:.2f} | {r['vmap']:.2f} | {r['map']:.2f} | "
              f"{r['vmap_ratio']:.2f}× | {r['map_ratio']:.2f}× |")  # fmt: skip


if __name__ == "__main__":
    main()
