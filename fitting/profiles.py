"""Differentiable observables of a deposit and the losses built on them (JAX).

Unlike ``fitting.observables`` (NumPy measures of one deposit, for validation), these are smooth
functions of the particle positions, so that a loss built on them has a gradient with respect to
the parameters of the run that made the deposit. Every function takes arrays of a Frame
(``jaxsand.core.state.Frame``): positions x [C, d], kind [C], mass [C]; free slots and other
materials are masked by ``kind``.

The smoothing is written where it is made: the height profile spreads each particle over a
Gaussian of width ``width`` along the floor (at least two spacings: narrower, a profile
resolves single particles, and its loss jumps as one passes a bin).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from jaxsand.core.state import SAND, WATER


def height_profile(x, kind, mass, material: int, density, bins, width) -> jnp.ndarray:
    """h(x_b): the thickness [m] of the deposit of ``material`` over the points ``bins`` [B] of
    the floor, h(x_b) = Σ_i V_i G_w(x_b − x_i), V_i = m_i/ρ (area per unit depth in 2D), G_w the
    normalised Gaussian of standard deviation ``width`` [m] along axis 0. It is the height of a
    deposit without voids, smoothed over ``width``: the area under it is the material's volume.
    x [C, d] (2D), kind [C], mass [C], density the material's rest density -> [B]."""
    vol = jnp.where(kind == material, mass / density, 0.0)
    z = (bins[None, :] - x[:, :1]) / width
    g = jnp.exp(-0.5 * z * z) / (math.sqrt(2.0 * math.pi) * width)
    return jnp.sum(vol[:, None] * g, axis=0)


def centroid(x, kind, mass, material: int) -> jnp.ndarray:
    """The centre of mass [d] of ``material``'s particles."""
    m = jnp.where(kind == material, mass, 0.0)
    return jnp.sum(m[:, None] * x, axis=0) / jnp.sum(m)


def smooth_runout(x, kind, material: int, width) -> jnp.ndarray:
    """A smooth maximum of the horizontal position of ``material``'s particles,
    w log Σ exp(x_i/w) (within w log n of the largest; w [m] its width)."""
    xs = jnp.where(kind == material, x[:, 0] / width, -jnp.inf)
    return width * jax.scipy.special.logsumexp(xs)


def profile_loss(profiles, target, scale) -> jnp.ndarray:
    """The mean squared difference of height profiles [F, B] against target [F, B], over frames
    and points, in units of ``scale`` [m] squared (e.g. the initial height): dimensionless."""
    return jnp.mean(((profiles - target) / scale) ** 2)


def absorbed_fraction(kind, mass, absorbed) -> jnp.ndarray:
    """The share of the scene's water held in the pores of its sand (thesis 3.4, fig. 3.7):
    Σ_sand m_f / (Σ_sand m_f + Σ_water m), dimensionless, from kind [C], mass [C] and the
    absorbed mass absorbed [C]."""
    held = jnp.sum(jnp.where(kind == SAND, absorbed, 0.0))
    free = jnp.sum(jnp.where(kind == WATER, mass, 0.0))
    return held / (held + free)


def wetting_depth(x, kind, absorbed, face, axis: int = 0, direction: float = 1.0) -> jnp.ndarray:
    """How far the absorbed water has gone into the sand from its wetted face: the centroid of
    the held water, Σ m_f (x_a − face)·direction / Σ m_f [m], along ``axis`` (0: horizontal,
    d − 1: up) from the plane x_a = ``face`` [m], ``direction`` +1 into larger x_a, −1 into
    smaller (downward infiltration from a top face: axis d − 1, direction −1). A smooth measure
    of the wetting front: for a front s0 erfc(ξ/2√(Dt)) it is √(πDt)/2 ≈ 0.89 √(Dt), close to
    where s falls to s0/2 (0.95 √(Dt)), and grows as √t as the front does. x [C, d],
    kind [C], absorbed [C]; 0 while the sand holds no water."""
    held = jnp.where(kind == SAND, absorbed, 0.0)
    total = jnp.sum(held)
    depth = jnp.sum(held * (x[:, axis] - face) * direction)
    return jnp.where(total > 0.0, depth / jnp.where(total > 0.0, total, 1.0), 0.0)
