"""Generic SPH operators over the neighbor lists, with the kernel-gradient correction.

    corrected gradient     (∇f)_i = (Σ_j V_j (f_j − f_i) ⊗ ∇W̄_ij) L_i       (Bonet & Lok 1999)
    symmetric divergence   (∇·A)_i = Σ_j m_j (A_i + A_j) ∇W̄_ij                (Monaghan 1992)

Their pair shares are formulas of the component form (``gradient_pair``, ``divergence_pair``), so
both backends run them (``jaxsand.sph.pairs.pair_pass``); the wall images of the gradient carry the
mirrored field R f_j. Tensors travel as components: a vector field as (f0, f1, f2), a symmetric
tensor as (xx, yy, zz, xy, xz, yz), the third axis zero in 2D.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from ..backends import PassInputs, PassLists, Term
from ..core.formula import F, formula
from ..core.params import Config
from .pairs import components, pair_pass, reflect
from .tensor import det, eye, inverse, matmul, trace

# Fallback of the kernel-gradient correction: the corrected gradient uses L = B⁻¹ only where
# B = Σ_j V_j x_ji ⊗ ∇W̄_ij is well conditioned. B is symmetric positive semi-definite
# (∇W̄_ij = F̄ x_ij with F̄ <= 0), B ≈ I under a full support and ≈ I/2 at a flat free surface.
CORRECTION_MIN_TRACE = 0.1  # tr(B)/d below this: too few neighbors, keep L = I
CORRECTION_MIN_RATIO = 0.05  # det(B)/(tr(B)/d)^d below this: degenerate (e.g. a chain), L = I

GRADIENT_WIDTH = 15  # the 9 components of Σ V_j (f_j − f_i) ⊗ ∇W̄, then the 6 of B
SYMMETRIC = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))  # the components of a symmetric tensor


@formula
def gradient_weight(vol_j, f):
    """V_j F̄_ij: the pair weight of the SPH gradient, V_j ∇W̄_ij = V_j F̄_ij x_ij."""
    return vol_j * f


@formula
def divergence_weight(m_j, f):
    """m_j F̄_ij: the pair weight of the symmetric divergence, m_j ∇W̄_ij = m_j F̄_ij x_ij."""
    return m_j * f


@formula
def gradient_pair(x0, x1, x2, f, vol_j, d0, d1, d2):
    """One pair's shares of the corrected gradient (Bonet & Lok 1999): V_j d ⊗ ∇W̄_ij, d = f_j − f_i
    (9 components, row-major), and V_j x_ji ⊗ ∇W̄_ij, the pair's share of B (6, symmetric)."""
    c = gradient_weight(vol_j, f)
    g0, g1, g2 = c * x0, c * x1, c * x2
    return (d0 * g0, d0 * g1, d0 * g2, d1 * g0, d1 * g1, d1 * g2, d2 * g0, d2 * g1, d2 * g2,
            -x0 * g0, -x1 * g1, -x2 * g2, -x0 * g1, -x0 * g2, -x1 * g2)  # fmt: skip


@formula
def divergence_pair(c, a_xx, a_yy, a_zz, a_xy, a_xz, a_yz, x0, x1, x2):
    """One pair of the symmetric divergence (Monaghan 1992): c (A_i + A_j) x_ij with c = m_j F̄_ij
    and A_i + A_j given by its six components. Returns its three components."""
    return (c * (a_xx * x0 + a_xy * x1 + a_xz * x2),
            c * (a_xy * x0 + a_yy * x1 + a_yz * x2),
            c * (a_xz * x0 + a_yz * x1 + a_zz * x2))  # fmt: skip


class GradientSide(NamedTuple):
    """Per-particle scalars of the corrected gradient, [C] each: the field's components f0, f1, f2
    and the volume vol (V_j = 0 leaves j out)."""

    f0: jnp.ndarray
    f1: jnp.ndarray
    f2: jnp.ndarray
    vol: jnp.ndarray


class DivergenceSide(NamedTuple):
    """Per-particle scalars of the symmetric divergence, [C] each: the mass (m_j = 0 leaves j out)
    and the components of A."""

    mass: jnp.ndarray
    a_xx: jnp.ndarray
    a_yy: jnp.ndarray
    a_zz: jnp.ndarray
    a_xy: jnp.ndarray
    a_xz: jnp.ndarray
    a_yz: jnp.ndarray


@formula
def gradient_term(i, j, x0, x1, x2, r2, w, f, hbar, side, coef):
    """``gradient_pair`` of neighbor j of i."""
    d0, d1, d2 = side.f0[j] - side.f0[i], side.f1[j] - side.f1[i], side.f2[j] - side.f2[i]
    return gradient_pair(x0, x1, x2, f, side.vol[j], d0, d1, d2)


@formula
def image_gradient_term(i, j, x0, x1, x2, r2, w, f, hbar, z_j, z_image, fl0, fl1, fl2, side,
                        coef):  # fmt: skip
    """``gradient_pair`` of the wall image R x_j of j, which carries the mirrored field R f_j
    (``pairs.reflect`` across a face at 0: the reflected components change sign)."""
    zero = F(0.0)
    d0 = reflect(side.f0[j], fl0, zero) - side.f0[i]
    d1 = reflect(side.f1[j], fl1, zero) - side.f1[i]
    d2 = reflect(side.f2[j], fl2, zero) - side.f2[i]
    return gradient_pair(x0, x1, x2, f, side.vol[j], d0, d1, d2)


@formula
def divergence_term(i, j, x0, x1, x2, r2, w, f, hbar, side, coef):
    """``divergence_pair`` of neighbor j of i."""
    return divergence_pair(
        divergence_weight(side.mass[j], f),
        side.a_xx[i] + side.a_xx[j],
        side.a_yy[i] + side.a_yy[j],
        side.a_zz[i] + side.a_zz[j],
        side.a_xy[i] + side.a_xy[j],
        side.a_xz[i] + side.a_xz[j],
        side.a_yz[i] + side.a_yz[j],
        x0, x1, x2,
    )  # fmt: skip


gradient_pass = pair_pass(Term("neighbors", gradient_term, width=GRADIENT_WIDTH))
gradient_images_pass = pair_pass(
    Term("neighbors", gradient_term, width=GRADIENT_WIDTH),
    Term("images", image_gradient_term, width=GRADIENT_WIDTH),
)
divergence_pass = pair_pass(Term("neighbors", divergence_term, width=3))


def symmetric_components(a: jnp.ndarray) -> tuple:
    """The six components (xx, yy, zz, xy, xz, yz) of symmetric tensors a [C, d, d] or [C, 3, 3]
    (zeros past d)."""
    zero = jnp.zeros_like(a[:, 0, 0])
    n = a.shape[-1]
    return tuple(a[:, p, q] if max(p, q) < n else zero for p, q in SYMMETRIC)


def symmetric_tensor(cols: jnp.ndarray, dim: int) -> jnp.ndarray:
    """[C, 6] components (``SYMMETRIC``) -> [C, dim, dim]. Stacked, not scattered: a chain of
    indexed writes cost more than the rest of the corrected gradient under reverse mode."""
    k = {pq: n for n, pq in enumerate(SYMMETRIC)}
    rows = [[cols[:, k.get((p, q), k.get((q, p)))] for q in range(dim)] for p in range(dim)]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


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
    return jnp.where(ok[..., None, None], inverse(b_safe), one)


def corrected_gradient(x, field, h, vol, nbr, cfg: Config, images=None, rows=None):
    """(∇f)_i = (Σ_j V_j (f_j − f_i) ⊗ ∇W̄_ij) L_i, (∇f)_ab = ∂f_a/∂x_b, L_i from
    ``correction_matrix``; with ``images`` (``boundary.images.Images``) the sums run over the wall
    images j' = R x_j too, which carry R f_j. x [C, d]; field [C, d] a vector field; h, vol [C]
    (``safe_support``; V_j = 0 leaves j out); nbr [C, K]; rows [C] bool, the particles whose
    gradient is wanted (None: all). Returns [C, d, d] (the plain gradient, zero, off rows)."""
    d = cfg.dim
    inputs = PassInputs(x, None, h, GradientSide(*components(field), vol), ())
    if images is None:
        cols = gradient_pass(inputs, PassLists(nbr, rows=rows), cfg)
    else:
        cols = gradient_images_pass(inputs, PassLists(nbr, images, rows=rows), cfg)
    g_raw = cols[:, :9].reshape(-1, 3, 3)[:, :d, :d]
    return matmul(g_raw, correction_matrix(symmetric_tensor(cols[:, 9:], d)))


def symmetric_divergence(x, h, a, mass, nbr, cfg: Config, rows=None) -> jnp.ndarray:
    """(∇·A)_i = Σ_j m_j (A_i + A_j) ∇W̄_ij, antisymmetric pair by pair. x [C, d]; h, mass [C]
    (m_j = 0 leaves j out); a [C, d, d] symmetric (e.g. σ/ρ²); nbr [C, K]; rows [C] bool, the
    particles whose divergence is wanted (None: all; zero elsewhere). Returns [C, d]."""
    inputs = PassInputs(x, None, h, DivergenceSide(mass, *symmetric_components(a)), ())
    return divergence_pass(inputs, PassLists(nbr, rows=rows), cfg)[:, : cfg.dim]
