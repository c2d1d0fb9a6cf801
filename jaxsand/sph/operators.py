"""Generic SPH operators over the neighbor lists, with the kernel-gradient correction.

    corrected gradient     (∇f)_i = (Σ_j V_j (f_j − f_i) ⊗ ∇W̄_ij) L_i       (Bonet & Lok 1999)
    symmetric divergence   (∇·A)_i = Σ_j m_j (A_i + A_j) ∇W̄_ij                (Monaghan 1992)

The pair weights are formulas (``gradient_weight``, ``divergence_weight``); the tensor products
around them are the operators' own.
"""

from __future__ import annotations

import jax.numpy as jnp

from ..core.formula import formula
from ..core.params import Config
from .pairs import geometric_sum
from .tensor import det, eye, trace

# Fallback of the kernel-gradient correction: the corrected gradient uses L = B⁻¹ only where
# B = Σ_j V_j x_ji ⊗ ∇W̄_ij is well conditioned. B is symmetric positive semi-definite
# (∇W̄_ij = F̄ x_ij with F̄ <= 0), B ≈ I under a full support and ≈ I/2 at a flat free surface.
CORRECTION_MIN_TRACE = 0.1  # tr(B)/d below this: too few neighbors, keep L = I
CORRECTION_MIN_RATIO = 0.05  # det(B)/(tr(B)/d)^d below this: degenerate (e.g. a chain), L = I


@formula
def gradient_weight(vol_j, f):
    """V_j F̄_ij: the pair weight of the SPH gradient, V_j ∇W̄_ij = V_j F̄_ij x_ij."""
    return vol_j * f


@formula
def divergence_weight(m_j, f):
    """m_j F̄_ij: the pair weight of the symmetric divergence, m_j ∇W̄_ij = m_j F̄_ij x_ij."""
    return m_j * f


def correction_matrix(b: jnp.ndarray) -> jnp.ndarray:
    """Kernel-gradient correction L_i = B_i⁻¹ (Bonet & Lok 1999).

    b [C, d, d] is B_i = Σ_j V_j x_ji ⊗ ∇W̄_ij (x_ji = x_j − x_i). With it the corrected gradient
    is exact for linear fields wherever B is invertible, also at free surfaces and corners. Where
    B is ill-conditioned (tr B/d < CORRECTION_MIN_TRACE: few neighbors; det B/(tr B/d)^d <
    CORRECTION_MIN_RATIO: neighbors along a line or a plane) the correction falls back to L = I,
    the plain SPH gradient (zero for an isolated particle). Returns [C, d, d].
    """
    d = b.shape[-1]
    one = eye(d, b.dtype)
    scale = trace(b) / d
    ratio = det(b) / jnp.where(scale > 0, scale, 1.0) ** d
    ok = (scale > CORRECTION_MIN_TRACE) & (ratio > CORRECTION_MIN_RATIO)
    b_safe = jnp.where(ok[..., None, None], b, one)
    return jnp.where(ok[..., None, None], jnp.linalg.inv(b_safe), one)


def gradient_pair(g, f_i, f_j, vol_j):
    """One pair's shares of ``corrected_gradient``: V_j (f_j − f_i) ⊗ ∇W̄_ij and
    V_j x_ji ⊗ ∇W̄_ij (the pair's share of B), for g a ``pairs.Pair``; f [.., m] -> ([.., m, d],
    [.., d, d])."""
    grad = gradient_weight(vol_j, g.f)[..., None] * g.x_ij  # V_j ∇W̄_ij
    df = f_j - f_i
    return df[..., :, None] * grad[..., None, :], (-g.x_ij)[..., :, None] * grad[..., None, :]


def gradient_sums(x, field, h, vol, nbr, cfg: Config):
    """(Σ_j V_j (f_j − f_i) ⊗ ∇W̄_ij [C, m, d], B_i [C, d, d]) over the neighbor lists, the two
    sums of ``corrected_gradient`` (``gradient_pair``)."""

    def term(g, f_i, other_j):
        f_j, vol_j = other_j
        return gradient_pair(g, f_i, f_j, vol_j)

    return geometric_sum(term, x, h, field, (field, vol), nbr, cfg)


def corrected_gradient(x, field, h, vol, nbr, cfg: Config) -> jnp.ndarray:
    """(∇f)_i = (Σ_j V_j (f_j − f_i) ⊗ ∇W̄_ij) L_i, (∇f)_ab = ∂f_a/∂x_b, L_i from
    ``correction_matrix``. x [C, d]; field [C, m]; h, vol [C] (V_j = 0 leaves j out);
    nbr [C, K]. Returns [C, m, d]."""
    g_raw, b = gradient_sums(x, field, h, vol, nbr, cfg)
    return g_raw @ correction_matrix(b)


def symmetric_divergence(x, h, a, mass, nbr, cfg: Config) -> jnp.ndarray:
    """(∇·A)_i = Σ_j m_j (A_i + A_j) ∇W̄_ij, antisymmetric pair by pair. x [C, d]; h, mass [C]
    (m_j = 0 leaves j out); a [C, d, d] (e.g. σ/ρ²); nbr [C, K]. Returns [C, d]."""

    def term(g, a_i, other_j):
        m_j, a_j = other_j
        grad = divergence_weight(m_j, g.f)[..., None] * g.x_ij
        return jnp.einsum("...ab,...b->...a", a_i + a_j, grad)

    return geometric_sum(term, x, h, a, (mass, a), nbr, cfg)
