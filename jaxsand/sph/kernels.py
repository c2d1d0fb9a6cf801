"""Smoothing kernels (thesis section 3.1).

jaxsand uses the Wendland C2 kernel (Wendland 1995; Dehnen & Aly 2012) in place of the Müller
et al. (2003) poly6/spiky pair: it is positive, has no pairing instability, and one kernel serves
density, pressure and viscosity, so the shooting–gathering average of thesis eqs. (4)–(6) is a
single symmetric expression. ``h`` is always the *support radius*: W(r, h) = 0 for r >= h.

    W(r, h) = σ_d / h^d · (1 − q)^4 (1 + 4q),  q = r / h,  σ_2 = 7/π,  σ_3 = 21/(2π)
    ∇W(x, h) = −20 σ_d / h^(d+2) · (1 − q)^3 · x

The gradient form has no 1/r, so it is finite (zero) at r = 0.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np

from ..core.formula import F, formula, maximum, sqrt

SIGMA = {2: 7.0 / np.pi, 3: 21.0 / (2.0 * np.pi)}
ETA2 = 0.01  # regulariser of 1/r² terms, in units of the smoothing length h/2 squared
R2_FLOOR = 1e-20  # added to r² under the square root, so that r = 0 has a finite derivative


def factors(h, dim: int):
    """(σ_d/h^d, −20 σ_d/h^(d+2)): the per-particle factors of ``wendland``. h [any] or a float."""
    c_w = SIGMA[dim] / h**dim
    return c_w, -20.0 * SIGMA[dim] / h ** (dim + 2)


@formula
def pair_distance(r2):
    """r = sqrt(r² + R2_FLOOR): a pair's distance, with a finite derivative at r = 0."""
    return sqrt(r2 + F(R2_FLOOR))


@formula
def wendland(r, h, c_w, c_f):
    """Thesis eq. (1) weights, the Wendland C2 kernel and its gradient factor: (W(r, h), F) with
    ∇W = F x, sharing the powers of (1 − q), q = r/h; c_w, c_f from ``factors``."""
    q = r / h
    om = maximum(F(1.0) - q, F(0.0))
    om3 = om * om * om
    return c_w * om3 * om * (F(1.0) + F(4.0) * q), c_f * om3


@formula
def pair_kernel(r, h_i, cw_i, cf_i, h_j, cw_j, cf_j, uniform):
    """(W̄_ij, F̄_ij, h̄_ij) of a pair at distance r: the kernel of the one support under
    ``uniform`` (Config.uniform_support; the j side is then not read), else the shooting–gathering
    averages W̄ = ½(W(r, h_i) + W(r, h_j)), F̄ likewise (Desbrun & Cani 1996), h̄ = ½(h_i + h_j)."""
    w_i, f_i = wendland(r, h_i, cw_i, cf_i)
    if uniform:
        return w_i, f_i, h_i
    w_j, f_j = wendland(r, h_j, cw_j, cf_j)
    return F(0.5) * (w_i + w_j), F(0.5) * (f_i + f_j), F(0.5) * (h_i + h_j)


def w(r: jnp.ndarray, h, dim: int) -> jnp.ndarray:
    """Kernel value W(r, h) [any shape] (``wendland``)."""
    return wendland(r, h, *factors(h, dim))[0]


def grad_w_factor(r: jnp.ndarray, h, dim: int) -> jnp.ndarray:
    """Scalar F with ∇_i W(x_ij, h) = F · x_ij  [any shape]; F <= 0 (``wendland``)."""
    return wendland(r, h, *factors(h, dim))[1]


def _plane_integral(q: np.ndarray, dim: int, weight) -> np.ndarray:
    """h · ∫ (1 − r/h)^3 · weight(q, r/h) dA over a plane (a line in 2D) at distance q·h from the
    kernel centre: a plane sum of a radial function of the Wendland kernel's gradient; [n]."""
    qa = np.minimum(np.abs(q), 1.0)[:, None]
    s = np.linspace(0.0, 1.0, 1001)[None, :] * np.sqrt(1.0 - qa * qa)  # [n, m]
    rr = np.sqrt(qa * qa + s * s)
    shape = np.clip(1.0 - rr, 0.0, None) ** 3 * weight(qa, rr)
    if dim == 2:
        return 2.0 * SIGMA[2] * np.trapezoid(shape, s, axis=1)
    return 2.0 * np.pi * SIGMA[3] * np.trapezoid(s * shape, s, axis=1)


@functools.cache
def wall_tables(dim: int, delta: float, n: int = 1025) -> tuple[np.ndarray, ...]:
    """Artificial-viscosity sums over the wall side of a flat wall (``boundary.py``).

    The wall side is filled with fixed layers of the material's own lattice at rest, each a
    continuum in the directions along the wall, at depths (k + ½)Δx behind it (δ = Δx/h). For a
    particle at distance d = q·h in front of the wall:
      vn(q) = Σ_k δ · h² ∫_plane 20 σ_d/h^(d+2) (1 − r/h)^3 · z²/(r² + 0.01 (h/2)²) dA
      vt(q) = the same with z² replaced by the mean square of one tangential component over the
              half of the plane a particle moves towards (¼ s² in 3D, ½ s² in 2D; s in-plane)
    with z = q + z_k, z_k = (k + ½)δ: the normal and tangential parts of Monaghan's artificial
    viscosity against the layers (``boundary.wall_viscous_acceleration``).
    Returns (q [n] on [−δ/2, 1], vn [n], vt [n]).
    """
    q = np.linspace(-0.5 * delta, 1.0, n)
    layers = (np.arange(int(np.ceil(1.0 / delta)) + 2) + 0.5) * delta
    vn, vt = np.zeros(n), np.zeros(n)
    share = 0.5 if dim == 2 else 0.25
    for z in layers:
        dist = q + z
        vn += (
            delta
            * 20.0
            * _plane_integral(dist, dim, weight=lambda qk, rr: qk * qk / (rr * rr + 0.0025))
        )
        vt += (
            delta
            * 20.0
            * _plane_integral(
                dist, dim, weight=lambda qk, rr: share * (rr * rr - qk * qk) / (rr * rr + 0.0025)
            )
        )
    return q, vn, vt
