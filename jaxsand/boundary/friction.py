"""Coulomb friction of sand against the box faces and the colliders (Zhu & Bridson 2005's boundary
friction)."""

from __future__ import annotations

import jax.numpy as jnp

from ..core.params import Config
from ..sph.tensor import safe_norm

# A particle within WALL_CONTACT · Δx of a face feels Coulomb friction from it (``floor_friction``).
WALL_CONTACT = 1.0


def floor_friction(x, v, wall_acc, dt, friction, cfg: Config, reach=None) -> jnp.ndarray:
    """Coulomb friction of sand against the box faces (Zhu & Bridson 2005's boundary friction).

    For each face (cfg.lower / cfg.upper of every axis, inward normal n) and each particle within
    ``reach`` [m] of it (default WALL_CONTACT · Δx; the support h reaches every particle the wall
    images push, SandConfig.wall_friction = "load"), the normal impulse per unit mass this step is
        j_n = Δt · max(a_wall·n, 0) + max(−v·n, 0) · [x + Δt v crosses the face],
    the push of the wall images' pressure (``boundary.image_pressure_acceleration``) plus the
    approach velocity the wall will remove from a particle that would cross it. The tangential
    velocity v_t = v − (v·n) n then loses ``coulomb_friction`` (μ = ``friction``, traced, e.g.
    tan φ), so sand at rest on a floor stays at rest. Faces are applied one
    after another (edges, corners).
    x, v (the velocity after all other accelerations), wall_acc [C, d] -> Δv [C, d].
    """
    lo = jnp.asarray(cfg.lower, x.dtype)
    hi = jnp.asarray(cfg.upper, x.dtype)
    reach = WALL_CONTACT * cfg.spacing if reach is None else reach
    out = v
    tangential = 1.0 - jnp.eye(cfg.dim, dtype=v.dtype)  # row a: the velocity off axis a
    for a in range(cfg.dim):
        for sign, face in ((1.0, lo[a]), (-1.0, hi[a])):
            dist = sign * (x[:, a] - face)
            vn = sign * out[:, a]
            crossing = dist + dt * vn < 0.0
            jn = dt * jnp.maximum(sign * wall_acc[:, a], 0.0)
            jn = jn + jnp.where(crossing, jnp.maximum(-vn, 0.0), 0.0)
            jn = jnp.where(dist < reach, jn, 0.0)
            out = out + coulomb_friction(out * tangential[a], jn, friction)
    return out - v


def coulomb_friction(vt, jn, friction) -> jnp.ndarray:
    """Coulomb's law of friction over one step (Zhu & Bridson 2005, boundary friction): the
    tangential velocity vt [C, d] loses min(|v_t|, μ j_n) along −v_t/|v_t|, j_n [C] ≥ 0 the normal
    impulse per unit mass of the step and μ = ``friction`` (traced, e.g. tan φ). Kinetic friction
    μ N while sliding; static friction that stops but never reverses the motion. -> Δv [C, d]."""
    speed, moving = safe_norm(jnp.sum(vt * vt, axis=-1))
    cut = jnp.minimum(speed, friction * jn)
    factor = jnp.where(moving, cut / jnp.where(moving, speed, 1.0), 0.0)
    return -factor[:, None] * vt
