"""Errors inside jit are data: a bit flag per condition, ORed over steps; the host raises.

``Diagnostics`` is what a step reports; ``check`` turns a (possibly accumulated) Diagnostics into
an exception that says what to change.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

NEIGHBOR_OVERFLOW = 1
CELL_OVERFLOW = 2
POOL_EXHAUSTED = 4
NOT_FINITE = 8
UNSTABLE_DT = 16
IMAGE_OVERFLOW = 32
SAND_LEFT_OUT = 64


class SimulationError(RuntimeError):
    """A run stopped because a diagnostics flag was raised; the message says what to change."""


class Diagnostics(NamedTuple):
    """Per-step (or accumulated) health of a run; all leaves are scalars.

    flags             OR of the bit flags above
    max_neighbors     most neighbors one particle needed (for ``neighbor_capacity``)
    max_occupancy     most particles one search cell needed (for ``cell_capacity``)
    max_speed         largest particle speed [m/s]
    max_compression   largest ρ/ρ0 − 1 of a water particle
    kinetic_energy    Σ ½ m v² [J]
    rebuilds          neighbor list rebuilds
    pool_requests     largest number of slots requested from the free pool in one step
    n_rigid           rigid sand particles (thesis eq. 10) in the last step
    n_clusters        rigid clusters in the last step
    cluster_rounds    most label-propagation rounds one step's cluster search took
    wall_images       most wall-image rows one step needed (for ``wall_capacity``)
    """

    flags: jnp.ndarray
    max_neighbors: jnp.ndarray
    max_occupancy: jnp.ndarray
    max_speed: jnp.ndarray
    max_compression: jnp.ndarray
    kinetic_energy: jnp.ndarray
    rebuilds: jnp.ndarray
    pool_requests: jnp.ndarray
    n_rigid: jnp.ndarray
    n_clusters: jnp.ndarray
    cluster_rounds: jnp.ndarray
    wall_images: jnp.ndarray


def merge(a: Diagnostics, b: Diagnostics) -> Diagnostics:
    """Accumulate two diagnostics: flags ORed, maxima kept, energy and the rigid / cluster counts
    from the later, rebuilds added."""
    return Diagnostics(
        flags=a.flags | b.flags,
        max_neighbors=jnp.maximum(a.max_neighbors, b.max_neighbors),
        max_occupancy=jnp.maximum(a.max_occupancy, b.max_occupancy),
        max_speed=jnp.maximum(a.max_speed, b.max_speed),
        max_compression=jnp.maximum(a.max_compression, b.max_compression),
        kinetic_energy=b.kinetic_energy,
        rebuilds=a.rebuilds + b.rebuilds,
        pool_requests=jnp.maximum(a.pool_requests, b.pool_requests),
        n_rigid=b.n_rigid,
        n_clusters=b.n_clusters,
        cluster_rounds=jnp.maximum(a.cluster_rounds, b.cluster_rounds),
        wall_images=jnp.maximum(a.wall_images, b.wall_images),
    )


def check(diag: Diagnostics, cfg, capacity: int | None = None, where: str = "") -> None:
    """Raise SimulationError naming the setting to change if any flag of ``diag`` is set."""
    flags = int(np.bitwise_or.reduce(np.atleast_1d(np.asarray(diag.flags))))
    if not flags:
        return
    at = f" ({where})" if where else ""
    msgs = []
    if flags & NOT_FINITE:
        msgs.append(
            "a particle position or velocity became NaN or infinite: the time step is too large "
            f"for the forces (dt = {cfg.dt:g} s); lower [time] dt, or raise [water] "
            "artificial_viscosity"
        )
    if flags & UNSTABLE_DT:
        speed = float(np.max(np.asarray(diag.max_speed)))
        msgs.append(
            f"the flow reached {speed:.3g} m/s, beyond what dt = {cfg.dt:g} s resolves (CFL); "
            "lower [time] dt or raise [water] speed_of_sound"
        )
    if flags & SAND_LEFT_OUT:
        msgs.append(
            "the state holds sand but its Config was built without the sand stage "
            "(Config.sand = False, as load_scene sets for scenes without sand bodies); "
            "build the Config with sand=True"
        )
    sizes = (
        (NEIGHBOR_OVERFLOW, diag.max_neighbors, "capacity", cfg.neighbor_capacity,
         "neighbor list overflow: a particle has {} neighbors"),
        (CELL_OVERFLOW, diag.max_occupancy, "cell_capacity", cfg.cell_capacity,
         "search cell overflow: a cell holds {} particles"),
        (IMAGE_OVERFLOW, diag.wall_images, "wall_capacity", cfg.image_rows,
         "wall image overflow: {} particle-wall images were needed"),
    )  # fmt: skip
    for flag, needed, key, have, problem in sizes:
        if flags & flag:
            need = int(np.max(np.asarray(needed)))
            msgs.append(
                f"{problem.format(need)} but neighbors.{key} is {have}; raise [neighbors] {key} "
                f"to at least {need}"
            )
    if flags & POOL_EXHAUSTED:
        need = int(np.max(np.asarray(diag.pool_requests)))
        msgs.append(
            f"the free particle pool is exhausted ({need} slots requested in one step, capacity "
            f"{capacity if capacity is not None else cfg.capacity}); raise [domain] capacity"
        )
    raise SimulationError("simulation stopped" + at + ": " + "; ".join(msgs))
