"""Small tensor algebra on [..., d, d] and [..., d] arrays, d = 2 or 3, NaN-safe."""

from __future__ import annotations

import jax.numpy as jnp

TINY = 1.0e-24  # squared norms below this count as zero (double-where guard of sqrt and 1/x)


def eye(dim: int, dtype) -> jnp.ndarray:
    return jnp.eye(dim, dtype=dtype)


def trace(a: jnp.ndarray) -> jnp.ndarray:
    return jnp.trace(a, axis1=-2, axis2=-1)


def det(a: jnp.ndarray) -> jnp.ndarray:
    """Determinant of [..., d, d] (d = 2, 3) as a polynomial: finite gradient where singular."""
    if a.shape[-1] == 2:
        return a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
    return (
        a[..., 0, 0] * (a[..., 1, 1] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 1])
        - a[..., 0, 1] * (a[..., 1, 0] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 0])
        + a[..., 0, 2] * (a[..., 1, 0] * a[..., 2, 1] - a[..., 1, 1] * a[..., 2, 0])
    )


def matmul(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """a @ b for [..., n, m] and [..., m, p] as a sum of products, which XLA fuses with what
    surrounds it (its batched dot of small matrices runs as a loop of tiny products on the CPU)."""
    return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


def inverse(a: jnp.ndarray) -> jnp.ndarray:
    """a⁻¹ of [..., d, d] (d = 2, 3) by the adjugate over the determinant (``det``); the caller
    keeps a away from singular."""
    if a.shape[-1] == 2:
        adj = jnp.stack(
            [jnp.stack([a[..., 1, 1], -a[..., 0, 1]], -1),
             jnp.stack([-a[..., 1, 0], a[..., 0, 0]], -1)], -2,
        )  # fmt: skip
        return adj / det(a)[..., None, None]
    rows = []
    for r in range(3):
        row = []
        for c in range(3):  # adj[r, c] = cofactor of a[c, r]
            i0, i1 = [k for k in range(3) if k != c]
            j0, j1 = [k for k in range(3) if k != r]
            minor = a[..., i0, j0] * a[..., i1, j1] - a[..., i0, j1] * a[..., i1, j0]
            row.append(minor if (r + c) % 2 == 0 else -minor)
        rows.append(jnp.stack(row, -1))
    return jnp.stack(rows, -2) / det(a)[..., None, None]


def safe_norm(sq: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(sqrt(sq), sq > TINY) with a double where, so that the gradient at sq = 0 is finite (0)."""
    pos = sq > TINY
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0), pos


def cross(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """a × b: [..., 3] in 3D; in 2D the scalar a_x b_y − a_y b_x [...]."""
    if a.shape[-1] == 2:
        return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return jnp.cross(a, b)


def omega_cross(omega: jnp.ndarray, r: jnp.ndarray) -> jnp.ndarray:
    """ω × r: ω, r [..., 3] in 3D; in 2D ω is a scalar [...] and ω × r = ω (−r_y, r_x)."""
    if r.shape[-1] == 2:
        return omega[..., None] * jnp.stack([-r[..., 1], r[..., 0]], axis=-1)
    return jnp.cross(omega, r)


def deviator(a: jnp.ndarray) -> jnp.ndarray:
    """Deviatoric part a − (tr a / d) I of [..., d, d]."""
    d = a.shape[-1]
    return a - (trace(a) / d)[..., None, None] * eye(d, a.dtype)


def rotate(r: jnp.ndarray, rotation: jnp.ndarray) -> jnp.ndarray:
    """Rotate r [..., d] by the rotation vector θ = ω Δt ([...] in 2D, [..., 3] in 3D), exactly
    (Rodrigues: r + (sin θ/θ) θ×r + (2 sin²(θ/2)/θ²) θ×(θ×r)), NaN-safe at θ = 0."""
    if r.shape[-1] == 2:
        c, s = jnp.cos(rotation), jnp.sin(rotation)
        return jnp.stack([c * r[..., 0] - s * r[..., 1], s * r[..., 0] + c * r[..., 1]], axis=-1)
    t2 = jnp.sum(rotation * rotation, axis=-1)
    small = t2 < 1.0e-8
    t = jnp.sqrt(jnp.where(small, 1.0, t2))
    a = jnp.where(small, 1.0 - t2 / 6.0, jnp.sin(t) / t)
    b = jnp.where(small, 0.5 - t2 / 24.0, 2.0 * jnp.sin(0.5 * t) ** 2 / (t * t))
    wr = jnp.cross(rotation, r)
    return r + a[..., None] * wr + b[..., None] * jnp.cross(rotation, wr)
