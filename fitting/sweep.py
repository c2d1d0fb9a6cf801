"""``sweep``: a function of the parameters evaluated over a batch of parameter sets, as one vmapped
jit, sharded across the jax devices when there are several, in chunks that bound the memory.

The vmapped axis is named ``jaxsand.core.sweep.SWEEP_AXIS``: the runs of a batch then share
the decision to rebuild their neighbor lists (``shared_over_sweep``), which keeps the rebuild a
branch instead of running it at every step of every run.

Sharding is JAX's own SPMD: the batch axis of the values is laid over a one-axis device mesh
(``jax.sharding.NamedSharding``), and the jitted vmap runs each device's share of the batch
there. On a CPU, ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` (set before jax is
imported) makes N devices of the host's cores.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxsand.core.sweep import SWEEP_AXIS


def grid(axes: dict[str, Sequence[float]]) -> dict[str, np.ndarray]:
    """The full grid of the values in ``axes`` {name: values}: {name: [prod of sizes]}, the
    last axis running fastest."""
    names = list(axes)
    rows = list(itertools.product(*[list(axes[n]) for n in names]))
    return {n: np.array([r[i] for r in rows], np.float64) for i, n in enumerate(names)}


def parse_range(text: str) -> tuple[str, np.ndarray]:
    """``"name=lo:hi:n"`` -> (name, n values evenly spaced from lo to hi); a bad range is a
    ValueError that shows the form."""
    name, sep, spec = text.partition("=")
    parts = spec.split(":")
    try:
        if not sep or len(parts) != 3:
            raise ValueError
        lo, hi, n = float(parts[0]), float(parts[1]), int(parts[2])
    except ValueError:
        raise ValueError(
            f"bad grid {text!r}: write NAME=LOW:HIGH:COUNT, e.g. cohesion=0:500:4"
        ) from None
    if n < 1 or (n > 1 and not hi > lo):
        raise ValueError(f"bad grid {text!r}: COUNT must be >= 1 and HIGH > LOW")
    return name.strip(), np.linspace(lo, hi, n)


def sweep(
    fn: Callable,
    values: np.ndarray,
    chunk: int | None = None,
    devices: Sequence | None = None,
    progress: Callable | None = None,
):
    """fn(values[b]) for every row b of ``values`` [B, P]: one jitted ``jax.vmap(fn)`` over rows,
    ``chunk`` rows at a time (default all; rounded up to a multiple of the devices), the rows of
    a chunk sharded over ``devices`` (default ``jax.devices()``). The last chunk is padded with
    copies of its last row, and the padding dropped. Returns fn's outputs stacked over B (a
    pytree of [B, ...] NumPy arrays). ``progress(done, total)`` is called after each chunk."""
    values = np.asarray(values, np.float32)
    if values.ndim != 2 or len(values) == 0:
        raise ValueError("values must be a non-empty [B, P] array of parameter sets")
    devices = list(devices or jax.devices())
    n_dev = len(devices)
    b = len(values)
    chunk = b if chunk is None else max(1, min(chunk, b))
    chunk = n_dev * math.ceil(chunk / n_dev)
    mesh = Mesh(np.array(devices), ("batch",))
    sharding = NamedSharding(mesh, PartitionSpec("batch"))
    batched = jax.jit(jax.vmap(fn, axis_name=SWEEP_AXIS), in_shardings=sharding)
    out = []
    for start in range(0, b, chunk):
        rows = values[start : start + chunk]
        pad = chunk - len(rows)
        rows = np.concatenate([rows, np.repeat(rows[-1:], pad, axis=0)]) if pad else rows
        result = jax.device_get(batched(jax.device_put(jnp.asarray(rows), sharding)))
        keep = chunk - pad
        out.append(jax.tree.map(lambda a, k=keep: np.asarray(a)[:k], result))
        if progress is not None:
            progress(min(start + chunk, b), b)
    return jax.tree.map(lambda *a: np.concatenate(a), *out)
