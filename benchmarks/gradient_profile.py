"""Where the time of a sand rollout and of its gradient goes, kernel by kind of kernel.

The scene of ``sand_gradient_cost.py`` (a 2D bed-and-column of about ``--particles``
elastoplastic particles, the JAX backend end to end) runs ``--steps`` steps, a Frame every
``--save-every``; the loss is the smooth runout of the last frame. For the forward run and for
its gradient, after the warm-up, the script prints the wall time per step (median of
``--repeat`` calls), the minor page faults per call, and, from one call traced by
``jax.profiler``, the kernels' time per step: by the part of the program they belong to (the
forward sweep, the linearized step, and the transpose, which holds the recomputes that the
checkpoints run inside the backward sweep) and by kind (gathers, scatters, reductions and each
kind of fused loop). Kernel times add up over XLA's threads, so they exceed the wall time.

    python benchmarks/gradient_profile.py --particles 5000 --steps 40 --save-every 20
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import re
import resource
import tempfile
import time
from pathlib import Path

from sand_gradient_cost import runout_loss


def kernel_times(fn, arg, steps: int) -> tuple[collections.Counter, collections.Counter]:
    """(time per step by part, time per step by kind) of the kernels of one call fn(arg), in
    ms, from a ``jax.profiler`` trace and the op names of the compiled program."""
    import jax

    names = {}
    for line in fn.lower(arg).compile().as_text().splitlines():
        m = re.match(r"\s*(?:ROOT )?%([\w.\-]+) = .*?op_name=\"([^\"]*)\"", line)
        if m:
            names[m.group(1)] = m.group(2)
    with tempfile.TemporaryDirectory() as folder:
        with jax.profiler.trace(folder, create_perfetto_trace=True):
            jax.block_until_ready(fn(arg))
        trace = next(Path(folder).rglob("*perfetto_trace.json.gz"))
        events = json.load(gzip.open(trace))
    events = events["traceEvents"] if isinstance(events, dict) else events
    parts, kinds = collections.Counter(), collections.Counter()
    for e in events:
        name = e.get("name", "")
        if e.get("ph") != "X" or name not in names:
            continue
        ms = e.get("dur", 0) / 1000.0 / steps
        op = names[name]
        parts["transpose" if "transpose" in op else "linearized" if "jvp" in op else "forward"] += (
            ms
        )
        kind = re.sub(r"\.\d+$", "", name)
        for word in ("scatter", "gather", "reduce"):
            kind = word if word in kind else kind
        kinds[kind] += ms
    return parts, kinds


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--particles", type=int, default=5000)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--save-every", type=int, default=20)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--kinds", type=int, default=10, help="how many kinds of kernel to list")
    args = ap.parse_args()

    import jax
    import numpy as np

    loss, n = runout_loss(args.particles, args.steps, args.save_every)
    print(f"{n} particles, {args.steps} steps, a frame every {args.save_every}")
    for label, fn in (("forward", jax.jit(loss)), ("gradient", jax.jit(jax.grad(loss)))):
        jax.block_until_ready(fn(100.0))
        faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        times = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(100.0))
            times.append(time.perf_counter() - t0)
        faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults) / args.repeat
        parts, kinds = kernel_times(fn, 100.0, args.steps)
        print(f"\n{label}: {np.median(times) * 1e3 / args.steps:.1f} ms/step (wall), "
              f"{faults:.0f} minor page faults a call; kernels {sum(parts.values()):.1f} ms/step: "
              + ", ".join(f"{p} {t:.1f}" for p, t in parts.most_common()))  # fmt: skip
        print("| kind of kernel | ms/step |\n|---|---:|")
        for kind, ms in kinds.most_common(args.kinds):
            print(f"| {kind} | {ms:.2f} |")


if __name__ == "__main__":
    main()
