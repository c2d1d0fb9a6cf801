"""What a host callback costs inside a jitted loop, by its number of operands: ``jax.pure_callback``
as it is, and ``jaxsand.backends.compiled.callback`` (one flat buffer per dtype).

A ``lax.fori_loop`` of ``--steps`` steps calls a host function that returns its first operand;
the other operands ride along unchanged. Prints the median µs per call over ``--repeat`` runs
after the compiling one, and the same loop without the callback.

    python benchmarks/callback_cost.py
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxsand.backends.compiled import callback


def per_call_us(call, operands: int, shape: tuple, steps: int, repeat: int) -> float:
    def host(*xs):
        return xs[0]

    def body(_, xs):
        out = jax.ShapeDtypeStruct(xs[0].shape, xs[0].dtype)
        y = xs[0] if call is None else call(host, out, *xs)
        return (y * 1.0001 + 1e-6,) + xs[1:]

    f = jax.jit(lambda xs: jax.lax.fori_loop(0, steps, body, xs))
    xs = tuple(jnp.ones(shape, jnp.float32) for _ in range(operands))
    jax.block_until_ready(f(xs))
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(f(xs))
        times.append(1e6 * (time.perf_counter() - t0) / steps)
    return float(np.median(times))


def pure(host, out, *xs):
    return jax.pure_callback(host, out, *xs, vmap_method="sequential")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    print("| operands | shape | no callback [µs] | pure_callback [µs] | compiled.callback [µs] |")
    print("|---:|---|---:|---:|---:|")
    for operands, shape in [(1, (900, 3)), (5, (900, 3)), (20, (900, 3)), (10, (18000, 3)),
                            (10, (2,))]:  # fmt: skip
        row = [per_call_us(c, operands, shape, args.steps, args.repeat)
               for c in (None, pure, callback)]  # fmt: skip
        print(f"| {operands} | {shape} | " + " | ".join(f"{t:.1f}" for t in row) + " |")


if __name__ == "__main__":
    main()
