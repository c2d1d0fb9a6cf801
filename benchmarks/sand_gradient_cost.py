"""Cost of the derivative of a loss through a sand rollout, by reverse mode and by forward mode:
time against the forward run, and peak memory against the number of steps.

A 2D bed-and-column scene of about ``--particles`` elastoplastic sand particles runs ``--steps``
steps (``fitting.runs.frames``, the JAX backend end to end, a Frame every ``--save-every`` steps);
the loss is the smooth runout of the last frame, differentiated in the cohesion c. "gradient" is
reverse mode (``jax.grad``) through a run for reverse mode (``frames(..., reverse=True)``: the
States of as many last steps as fit ``fitting.runs.REVERSE_MEMORY_MB`` kept, the steps before
checkpointed per frame and per step); "checkpointed" is reverse mode through the nested
checkpoints alone (``reverse=False``); "tangent" is forward mode
(``jax.jvp`` with a unit tangent: the same derivative, the way ``calibrate``'s default
``gradient="forward"`` computes its Jacobian, one tangent per parameter). The times come from one
process that, after the warm-up of all four, runs the forward, the two gradients and the tangent
in turn ``--repeat`` times: their medians and the ratios of the medians, measured side by side (the
forward's time moves by up to ±15 % between processes). The peak resident memory (ru_maxrss) of
each comes from a fresh process of its own, which runs it once after its warm-up.

    python benchmarks/sand_gradient_cost.py --particles 5000 --steps 1000,2000,4000
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import subprocess
import sys
import time


def runout_loss(particles: int, steps: int, save_every: int):
    """(loss of the cohesion c [Pa] and ``reverse``, number of sand particles): the smooth runout
    of the last frame of ``steps`` steps (a Frame every ``save_every``) of a 2D bed-and-column
    scene of about ``particles`` elastoplastic particles, on the JAX backend end to end, in a run
    for reverse mode or not (``fitting.runs.frames``)."""
    import numpy as np

    from fitting.profiles import smooth_runout
    from fitting.runs import frames
    from jaxsand import load_scene
    from jaxsand.core.params import with_leaf
    from jaxsand.core.state import SAND

    across = round(math.sqrt(2.0 * particles))  # a column twice as wide as high
    dx = 0.2 / across
    scene = load_scene(
        {
            "domain": {"dim": 2, "lower": [0, 0], "upper": [0.6, 0.125], "spacing": dx},
            "time": {"duration": 1.0, "frame_every": 1.0},
            "sand": {"friction_angle": 30.0, "cohesion": 100.0},
            "body": [{"material": "sand", "shape": "box", "lower": [0, 0], "upper": [0.2, 0.1]}],
        }
    )

    def loss(c, reverse=False):
        params = with_leaf(scene.params, "sand.cohesion", c)
        fr = frames(scene, params, steps, save_every, reverse=reverse)
        return smooth_runout(fr.x[-1], fr.kind[-1], SAND, dx)

    return loss, int(np.sum(np.asarray(scene.state.kind) == SAND))


MODES = ("forward", "gradient", "checkpointed", "tangent")


def measure(particles: int, steps: int, save_every: int, repeat: int, mode: str) -> dict:
    """mode one of ``MODES``: that function's peak memory [MB] after its warm-up and one call;
    "times": the medians [s] of ``repeat`` calls of each, in turn after all the warm-ups."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    loss, n = runout_loss(particles, steps, save_every)
    fns = {
        "forward": jax.jit(loss),
        "gradient": jax.jit(jax.grad(lambda c: loss(c, reverse=True))),
        "checkpointed": jax.jit(jax.grad(loss)),
        "tangent": jax.jit(lambda c: jax.jvp(loss, (c,), (jnp.ones_like(c),))[1]),
    }
    if mode != "times":
        jax.block_until_ready(fns[mode](100.0))
        jax.block_until_ready(fns[mode](100.0))
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        return {"particles": n, "steps": steps, "mode": mode, "mb": rss}
    times = {name: [] for name in fns}
    for fn in fns.values():
        jax.block_until_ready(fn(100.0))
    for _ in range(repeat):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(100.0))
            times[name].append(time.perf_counter() - t0)
    medians = {name: float(np.median(t)) for name, t in times.items()}
    return {"particles": n, "steps": steps, "mode": mode, **medians}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--particles", type=int, default=5000)
    ap.add_argument("--steps", default="1000,2000,4000")
    ap.add_argument("--times", default=None, help="the step counts to time (default: --steps)")
    ap.add_argument("--save-every", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--modes", default=",".join(MODES),
                    help="the modes whose peak memory to measure (default: all)")  # fmt: skip
    ap.add_argument("--one", nargs=2, metavar=("STEPS", "MODE"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        steps, mode = int(args.one[0]), args.one[1]
        print(json.dumps(measure(args.particles, steps, args.save_every, args.repeat, mode)))
        return
    rows = []
    timed = {int(s) for s in (args.times or args.steps).split(",")}
    for steps in (int(s) for s in args.steps.split(",")):
        peaks = args.modes.split(",")
        for mode in ("times", *peaks) if steps in timed else peaks:
            cmd = [sys.executable, __file__, "--particles", str(args.particles),
                   "--save-every", str(args.save_every), "--repeat", str(args.repeat),
                   "--one", str(steps), mode]  # fmt: skip
            out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
            rows.append(json.loads(out.strip().splitlines()[-1]))
            print(rows[-1], flush=True)
    print("\n| steps | mode | time [s] | / forward | peak RSS [MB] |")
    print("|---|---|---:|---:|---:|")
    for steps in sorted({r["steps"] for r in rows}):
        of = {r["mode"]: r for r in rows if r["steps"] == steps}
        t = of.get("times", {k: math.nan for k in MODES})
        for mode in MODES:
            mb = of.get(mode, {"mb": math.nan})["mb"]
            print(f"| {steps} | {mode} | {t[mode]:.2f} | {t[mode] / t['forward']:.2f} | "
                  f"{mb:.0f} |")  # fmt: skip
    print(f"({rows[0]['particles']} particles)")


if __name__ == "__main__":
    main()
