"""Static colliders: a signed distance field on a grid, and the contact that holds particles out.

The field (``core.params.ColliderField``) is built once at the edge (``jaxsand.scene.colliders``)
and read here by multilinear interpolation (bilinear in 2D, trilinear in 3D), which is
differentiable in the particle positions. The contact is a projection after the integrate stage
(thesis chapter 4: the colliders are distance fields, particles are pushed out along their
gradient): a particle closer than the contact distance δ to a collider is put back on φ = δ along
the normal n, loses the velocity it had towards the collider, and, if it is sand, Coulomb
friction (``boundary.friction.coulomb_friction``, μ = tan φ_sand) on its tangential velocity
with the normal impulse that was removed. The tangential velocity friction removes is also taken
off this step's displacement, so the contact acts as if it had come before the position update
and a heap at rest stays where it is. Water slides freely along a collider.
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..core.context import Context, stage
from ..core.diagnostics import MAX, OR, new_flag, set_if
from ..core.params import ColliderField
from ..core.state import SAND
from .friction import coulomb_friction

# a particle more than DEEP · Δx inside a collider after one step went through its contact layer
# faster than the contact can resolve
DEEP = 0.5


def interpolate(grid: jnp.ndarray, origin, cell: float, x: jnp.ndarray) -> jnp.ndarray:
    """Multilinear interpolation of node values grid [n_1, ..., n_d, k] at points x [P, d]
    (origin [d], node spacing ``cell``), held at the boundary values beyond the grid -> [P, k].
    Differentiable in x (the cell index is a discrete choice)."""
    dim = x.shape[-1]
    shape = jnp.asarray(grid.shape[:dim])
    t = jnp.clip((x - jnp.asarray(origin, x.dtype)) / cell, 0.0, (shape - 1).astype(x.dtype))
    i0 = jnp.minimum(jnp.floor(jax.lax.stop_gradient(t)).astype(jnp.int32), shape - 2)
    f = t - i0
    out = 0.0
    for corner in itertools.product((0, 1), repeat=dim):
        c = jnp.asarray(corner)
        weight = jnp.prod(jnp.where(c == 1, f, 1.0 - f), axis=-1)
        out = out + weight[:, None] * grid[tuple((i0 + c).T)]
    return out


def collider_distance(field: ColliderField, x: jnp.ndarray):
    """(φ [P], n [P, d]): the signed distance to the colliders at points x [P, d] and the unit
    outward normal there (the interpolated gradient of φ, normalised)."""
    phi = interpolate(jnp.asarray(field.phi, x.dtype)[..., None], field.origin, field.cell, x)
    g = interpolate(jnp.asarray(field.normal, x.dtype), field.origin, field.cell, x)
    norm = jnp.sqrt(jnp.maximum(jnp.sum(g * g, axis=-1, keepdims=True), 1e-12))
    return phi[:, 0], g / norm


class ColliderReport(NamedTuple):
    """The colliders stage's diagnostics: flags; max_depth, the largest δ − φ of a particle
    before its contact was resolved [m] (0 without contact)."""

    flags: jnp.ndarray
    max_depth: jnp.ndarray

    REDUCE = {"flags": OR, "max_depth": MAX}


THROUGH_COLLIDER = new_flag(
    "through a collider",
    lambda diag, cfg: (
        "a particle moved "
        f"{float(np.max(np.asarray(diag['colliders'].max_depth))) - cfg.colliders.contact:.3g} "
        f"m into a collider in one step (more than {DEEP:g} spacing past its surface), so it "
        f"may have passed through: lower [time] dt (now {cfg.dt:g} s) or make the collider thicker"
    ),
)


@stage("colliders")
def colliders_stage(ctx: Context):
    """Hold the particles out of the static colliders (module docstring); no-op without them."""
    field, cfg = ctx.cfg.colliders, ctx.cfg
    if field is None:
        return ctx, None
    s = ctx.state
    phi, n = collider_distance(field, s.x)
    depth = field.contact - phi
    touch = s.alive & (depth > 0.0)
    jn = jnp.where(touch, jnp.maximum(-jnp.sum(s.v * n, axis=-1), 0.0), 0.0)
    v = s.v + jn[:, None] * n
    vt = v - jnp.sum(v * n, axis=-1, keepdims=True) * n
    friction = jnp.tan(ctx.params.sand.friction_angle)
    dv = jnp.where((touch & (s.kind == SAND))[:, None], coulomb_friction(vt, jn, friction), 0.0)
    x = s.x + jnp.where(touch, depth, 0.0)[:, None] * n + cfg.dt * dv
    max_depth = jax.lax.stop_gradient(jnp.max(jnp.where(touch, depth, 0.0)))
    report = ColliderReport(
        flags=set_if(max_depth > field.contact + DEEP * cfg.spacing, THROUGH_COLLIDER),
        max_depth=max_depth,
    )
    return ctx._replace(state=s._replace(x=x, v=v + dv)), report
