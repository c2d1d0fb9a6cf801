"""``sweep``: a function of the parameters evaluated over a batch of parameter sets in one jit,
sharded across the jax devices when there are several, in chunks that bound the memory.

Sharding is JAX's own SPMD: the batch axis of the values is laid over a one-axis device mesh and
``jax.shard_map`` runs each device's share of the batch there. Within a device the share runs
``batch``-wise (``batched``):

- ``"vmap"``, one vectorised run of the whole share (the choice on a GPU). The vmapped axis is
  named ``jaxsand.core.sweep.SWEEP_AXIS``: the runs of a batch then share the decision to
  rebuild their neighbor lists (``shared_over_sweep``), which keeps the rebuild a branch
  instead of running it at every step of every run.
- ``"map"``, the runs one after another (``jax.lax.map``; the choice on a CPU). XLA:CPU's
  batched gathers and scatters make one vmapped step of 16 runs cost twice 16 single steps
  (docs/fitting.md), so on a CPU a sweep gains its speed from devices, not from vectorising.

On a CPU, ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` (set before jax starts; the
``jaxsand sweep`` and ``jaxsand fit`` commands set it to the number of cores unless it is set)
makes N devices of the host's cores, each running its share on its own core.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxsand.core.sweep import SWEEP_AXIS

BATCHES = ("vmap", "map")


def default_batch() -> str:
    """How a device runs a batch by default: "map" on a CPU, "vmap" on an accelerator."""
    return "map" if jax.default_backend() == "cpu" else "vmap"


def batched(fn: Callable, batch: str | None = None) -> Callable:
    """rows [B, ...] -> fn(rows[b]) stacked over b: ``jax.vmap`` over the axis SWEEP_AXIS
    ("vmap") or ``jax.lax.map`` ("map"); default ``default_batch()``."""
    batch = batch or default_batch()
    if batch == "vmap":
        return jax.vmap(fn, axis_name=SWEEP_AXIS)
    if batch == "map":
        return lambda rows: jax.lax.map(fn, rows)
    raise ValueError(f"batch must be one of {list(BATCHES)}, got {batch!r}")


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


def over_devices(fn: Callable, batch: str | None = None, devices: Sequence | None = None):
    """rows [B, ...] -> fn(rows[b]) stacked over b, the rows split over ``devices`` (default
    ``jax.devices()``) with ``jax.shard_map`` and each device's share run ``batch``-wise
    (``batched``); B is padded to a multiple of the devices with copies of the last row, and
    the padding dropped. Jittable (a sweep's chunks, the secants of ``fitting.calibrate``)."""
    devices = tuple(devices or jax.devices())
    inner = batched(fn, batch)
    if len(devices) == 1:
        return inner
    spec = PartitionSpec("batch")
    mesh = Mesh(np.array(devices), ("batch",))
    # check_vma off: the stages' pmax over the vmapped SWEEP_AXIS (shared_over_sweep) is not
    # an axis of the mesh, which the varying-axes check of shard_map refuses
    sharded = jax.shard_map(inner, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)

    def run(rows):
        b = rows.shape[0]
        pad = (-b) % len(devices)
        if pad:
            rows = jnp.concatenate([rows, jnp.repeat(rows[-1:], pad, axis=0)])
        return jax.tree.map(lambda a: a[:b], sharded(rows))

    return run


@functools.lru_cache(maxsize=8)
def _runner(fn: Callable, batch: str, devices: tuple):
    """(the jitted ``over_devices`` of ``fn``, the rows' sharding over ``devices``), kept for the
    next sweep of the same ``fn`` (compiled once, as a jitted single run is)."""
    mesh = Mesh(np.array(devices), ("batch",))
    return jax.jit(over_devices(fn, batch, devices)), NamedSharding(mesh, PartitionSpec("batch"))


def sweep(
    fn: Callable,
    values: np.ndarray,
    chunk: int | None = None,
    devices: Sequence | None = None,
    progress: Callable | None = None,
    batch: str | None = None,
):
    """fn(values[b]) for every row b of ``values`` [B, P]: one jit over rows, ``chunk`` rows at a
    time (default all; rounded up to a multiple of the devices), the rows of a chunk sharded over
    ``devices`` (default ``jax.devices()``), each device's rows run ``batch``-wise (``batched``).
    The last chunk is padded with copies of its last row, and the padding dropped. Returns fn's
    outputs stacked over B (a pytree of [B, ...] NumPy arrays). ``progress(done, total)`` is
    called after each chunk."""
    values = np.asarray(values, np.float32)
    if values.ndim != 2 or len(values) == 0:
        raise ValueError("values must be a non-empty [B, P] array of parameter sets")
    devices = list(devices or jax.devices())
    n_dev = len(devices)
    b = len(values)
    chunk = b if chunk is None else max(1, min(chunk, b))
    chunk = n_dev * math.ceil(chunk / n_dev)
    run, sharding = _runner(fn, batch or default_batch(), tuple(devices))
    out = []
    for start in range(0, b, chunk):
        rows = values[start : start + chunk]
        pad = chunk - len(rows)
        rows = np.concatenate([rows, np.repeat(rows[-1:], pad, axis=0)]) if pad else rows
        result = jax.device_get(run(jax.device_put(jnp.asarray(rows), sharding)))
        keep = chunk - pad
        out.append(jax.tree.map(lambda a, k=keep: np.asarray(a)[:k], result))
        if progress is not None:
            progress(min(start + chunk, b), b)
    return jax.tree.map(lambda *a: np.concatenate(a), *out)
