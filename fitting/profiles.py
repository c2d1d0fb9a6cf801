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
