"""Rigid-body motion of the clusters (thesis eqs. 12–18, Baraff 1997)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ...sph.pairs import pad
from ...sph.tensor import cross, det, eye, omega_cross, rotate, trace


def segment_sum(values, seg, n):
    return jax.ops.segment_sum(values, seg, num_segments=n)


# 3D inertia tensors with det(I) < INERTIA_MIN_RATIO (tr I/3)³ (collinear clusters) are regularised.
INERTIA_MIN_RATIO = 1.0e-6


class ClusterFrame(NamedTuple):
    """Per-cluster sums, [C + 1, ...] (row C collects the non-rigid slots and is never used).

    seg [C] segment of each slot; mass M [C+1]; com X [C+1, d]; r [C, d] = x_i − X_k (0 off
    clusters);
    momentum P [C+1, d]; force F [C+1, d]; torque τ and angular momentum L [C+1] (2D) / [C+1, 3];
    point [C+1] bool: clusters without rotational inertia (one particle), which move as points.
    """

    seg: jnp.ndarray
    mass: jnp.ndarray
    com: jnp.ndarray
    r: jnp.ndarray
    momentum: jnp.ndarray
    force: jnp.ndarray
    torque: jnp.ndarray
    angular_momentum: jnp.ndarray
    point: jnp.ndarray


def cluster_acceleration(acc, mass, labels, rigid_mask) -> jnp.ndarray:
    """[C, d] the mean acceleration Σ m_i a_i / Σ m_i of each rigid particle's cluster (thesis
    eq. 13 over M_k), zero off clusters. acc [C, d], mass [C], labels [C], rigid_mask [C]."""
    c = acc.shape[0]
    seg = jnp.where(rigid_mask, labels, c).astype(jnp.int32)
    m = jnp.where(rigid_mask, mass, 0.0)
    m_k = segment_sum(m, seg, c + 1)
    f_k = segment_sum(m[:, None] * acc, seg, c + 1)
    a_k = f_k / jnp.where(m_k > 0, m_k, 1.0)[:, None]
    return jnp.where(rigid_mask[:, None], a_k[seg], 0.0)


def cluster_inertia(mass, r, seg, n, dim: int) -> jnp.ndarray:
    """Thesis eq. (17) (Baraff 1997): I_k = Σ m_i ((r_i·r_i) 1 − r_i ⊗ r_i); in 2D the scalar
    Σ m_i r_i·r_i. mass [C], r [C, d], seg [C] -> [n] (2D) or [n, 3, 3] (3D)."""
    r2 = jnp.sum(r * r, axis=-1)
    if dim == 2:
        return segment_sum(mass * r2, seg, n)
    one = eye(3, r.dtype)
    per = mass[:, None, None] * (r2[:, None, None] * one - r[:, :, None] * r[:, None, :])
    return segment_sum(per, seg, n)


def cluster_frame(x, v, mass, force, labels, rigid_mask, dim: int) -> ClusterFrame:
    """Thesis eqs. (12)–(14) (Baraff 1997) per cluster k, with jax.ops.segment_sum:
    M_k = Σ m_i, X_k = Σ m_i x_i / M_k, P_k = Σ m_i v_i, F_k = Σ F_i, r_i = x_i − X_k,
    τ_k = Σ r_i × F_i, L_k = Σ m_i r_i × v_i. Shapes in ``ClusterFrame``. Labels are slot indices
    (as ``rigid_clusters`` gives); the slot a label names serves only as the origin of the sums."""
    c = x.shape[0]
    n = c + 1
    seg = jnp.where(rigid_mask, labels, c).astype(jnp.int32)
    m = jnp.where(rigid_mask, mass, 0.0)
    m_k = segment_sum(m, seg, n)
    count = segment_sum(rigid_mask.astype(jnp.int32), seg, n)
    m_safe = jnp.where(m_k > 0, m_k, 1.0)
    # sums relative to a reference point of each cluster (the slot named by its label), and L from
    # v − P/M: identical in exact arithmetic, but in float32 they keep the rounding of X (of the
    # size of the positions) from leaking into r and, through (Σ m r) × P, into L
    anchor = pad(x, 0.0)[seg]
    dx = jnp.where(rigid_mask[:, None], x - anchor, 0.0)
    com_rel = segment_sum(m[:, None] * dx, seg, n) / m_safe[:, None]
    com = pad(x, 0.0) + com_rel
    r = jnp.where(rigid_mask[:, None], dx - com_rel[seg], 0.0)
    f = jnp.where(rigid_mask[:, None], force, 0.0)
    momentum = segment_sum(m[:, None] * v, seg, n)
    v_rel = v - (momentum / m_safe[:, None])[seg]
    return ClusterFrame(
        seg=seg,
        mass=m_k,
        com=com,
        r=r,
        momentum=momentum,
        force=segment_sum(f, seg, n),
        torque=segment_sum(cross(r, f), seg, n),
        angular_momentum=segment_sum(m.reshape((-1,) + (1,) * (dim - 2)) * cross(r, v_rel), seg, n),
        point=count < 2,
    )


def angular_velocity(inertia, ang_mom, point, dim: int) -> jnp.ndarray:
    """Thesis eqs. (15)–(16): ω_k = I_k⁻¹ L_k, with a safe inverse.

    Clusters without rotational inertia (``point``: one particle, or all particles coincident)
    get ω = 0 and move as points. In 3D a (near-)collinear cluster has a singular I (no inertia
    about its own axis, where L has no component either); there I + 1e-6 tr(I)/3 · 1 is inverted
    and two steps of iterative refinement remove the regulariser's bias off the axis (to 1e-18),
    so I ω = L off the axis and ω × r_i is unaffected along it. Otherwise the inverse is exact,
    so L = I ω holds to rounding.
    inertia [n] / [n, 3, 3], ang_mom [n] / [n, 3], point [n] -> ω [n] (2D) / [n, 3] (3D).
    """
    if dim == 2:
        point = point | (inertia <= 0.0)
        return jnp.where(point, 0.0, ang_mom / jnp.where(point, 1.0, inertia))
    tr = trace(inertia)
    point = point | (tr <= 0.0)
    one = eye(3, inertia.dtype)
    scale = jnp.where(point, 1.0, tr / 3.0)
    degenerate = det(inertia) < INERTIA_MIN_RATIO * scale**3
    reg = jnp.where(degenerate, 1.0e-6 * scale, 0.0)
    i_safe = jnp.where(point[:, None, None], one, inertia + reg[:, None, None] * one)
    i_inv = jnp.linalg.inv(i_safe)
    omega = jnp.einsum("kab,kb->ka", i_inv, ang_mom)
    for _ in range(2):  # iterative refinement: removes the regulariser's bias off the null axis
        residual = ang_mom - jnp.einsum("kab,kb->ka", inertia, omega)
        omega = omega + jnp.einsum("kab,kb->ka", i_inv, residual)
    return jnp.where(point[:, None], 0.0, omega)


def rigid_body_update(x, v, mass, force, labels, rigid_mask, dt, dim: int) -> jnp.ndarray:
    """Thesis eqs. (12)–(18) (Baraff 1997): one explicit rigid-body step of every cluster,

        V_k ← (P_k + Δt F_k)/M_k,   ω_k ← I_k⁻¹ (L_k + Δt τ_k),   v_i ← V_k + ω_k × r_i,

    evaluated at the current positions. x, v, force [C, d] (force in N), mass [C], labels [C] from
    ``rigid_clusters``, rigid_mask [C] bool -> new velocities [C, d]; rows off clusters keep v.
    Conserves P_k and L_k exactly under zero force (Σ m r = 0 and I ω = L). Moving the particles
    afterwards by x += Δt v keeps L exactly ((ω×r)×(ω×r) = 0) but stretches every distance by
    sqrt(1 + (Δt ω⊥)²) per step; ``rigid_body_motion`` rotates positions exactly instead.
    Differentiable w.r.t. x, v, mass and force.
    """
    fr = cluster_frame(x, v, mass, force, labels, rigid_mask, dim)
    n = x.shape[0] + 1
    m_safe = jnp.where(fr.mass > 0, fr.mass, 1.0)
    vel = (fr.momentum + dt * fr.force) / m_safe[:, None]
    inertia = cluster_inertia(jnp.where(rigid_mask, mass, 0.0), fr.r, fr.seg, n, dim)
    omega = angular_velocity(inertia, fr.angular_momentum + dt * fr.torque, fr.point, dim)
    v_new = vel[fr.seg] + omega_cross(omega[fr.seg], fr.r)
    return jnp.where(rigid_mask[:, None], v_new, v)


class RigidMotion(NamedTuple):
    """The outcome of ``rigid_body_motion``: positions x [C, d] and velocities v [C, d] at the end
    of the step (rows off clusters unchanged), and per cluster ([C + 1, ...]) V and ω after it."""

    x: jnp.ndarray
    v: jnp.ndarray
    velocity: jnp.ndarray
    omega: jnp.ndarray


def rigid_body_motion(x, v, mass, force, labels, rigid_mask, dt, dim: int) -> RigidMotion:
    """Eqs. (12)–(18) with the positions moved as a rigid body (Baraff 1997's X, R, P, L update):

        P_k ← P_k + Δt F_k,  L_k ← L_k + Δt τ_k,  ω_k = I_k⁻¹ L_k,
        X_k ← X_k + Δt P_k/M_k,  r_i ← R(Δt ω_k) r_i (exact rotation),
        v_i = V_k + ω'_k × r_i  with  ω'_k = I'_k⁻¹ L_k from the rotated offsets,

    so pair distances inside a cluster are kept to rounding, and the velocities handed to the next
    step carry exactly the cluster's P_k and L_k (in 3D I changes as the body turns; ω' makes
    I' ω' = L). Single-particle clusters move as points: x ← x + Δt (v + Δt F/m). Same arguments as
    ``rigid_body_update``; returns RigidMotion.
    """
    fr = cluster_frame(x, v, mass, force, labels, rigid_mask, dim)
    n = x.shape[0] + 1
    m_rig = jnp.where(rigid_mask, mass, 0.0)
    m_safe = jnp.where(fr.mass > 0, fr.mass, 1.0)
    vel = (fr.momentum + dt * fr.force) / m_safe[:, None]
    ang = fr.angular_momentum + dt * fr.torque
    inertia = cluster_inertia(m_rig, fr.r, fr.seg, n, dim)
    omega = angular_velocity(inertia, ang, fr.point, dim)
    r_new = rotate(fr.r, dt * omega[fr.seg])
    inertia_new = cluster_inertia(m_rig, r_new, fr.seg, n, dim)
    omega_new = angular_velocity(inertia_new, ang, fr.point, dim)
    point_i = fr.point[fr.seg][:, None]
    # x ← X + Δt V + R r, written as x + (Δt V + (R r − r)): one rounding at the size of x
    x_body = x + (dt * vel[fr.seg] + jnp.where(point_i, 0.0, r_new - fr.r))
    v_body = vel[fr.seg] + omega_cross(omega_new[fr.seg], r_new)
    mask = rigid_mask[:, None]
    return RigidMotion(
        x=jnp.where(mask, x_body, x),
        v=jnp.where(mask, v_body, v),
        velocity=vel,
        omega=omega_new,
    )
