"""The per-particle equations of porous and wet sand (thesis sections 3.4–3.5, after Lenaerts,
Adams & Dutré 2008): porosity (eq. 24), pore capacity and fill, saturation (eq. 21), capillary
potential (eqs. 22–23), pore pressure (eq. 25), the flow potential of Darcy's law (eqs. 26–27),
and what water does to sand: wet cohesion (MODEL.md 3.4), wet density (eq. 31), effective stress
(eq. 32). ``physics.porous`` (the stage) and ``physics.sand.elastoplastic`` (the law) read them.
Shapes: [C] per particle unless stated.
"""

from __future__ import annotations

import jax.numpy as jnp

PORE_GAMMA = 7.0  # the Tait-like exponent of the pore pressure (eq. 25)


def porosity(rho_sand, rest_density, initial_porosity):
    """Thesis eq. (24), reconstructed: φ = 1 − (1 − φ0) ρ/ρ_s0, the void share of sand whose
    grains are packed to the local density ρ (the sand-only summation density); ρ is capped at
    ρ_s0, so a particle at the lattice packing has φ0 and one at a free surface, whose support is
    partly empty, more. rho_sand [C] -> [C]."""
    return 1.0 - (1.0 - initial_porosity) * jnp.minimum(rho_sand / rest_density, 1.0)


def pore_capacity(water_density, phi, volume):
    """The water mass that fills a particle's pores, ρ_w φ V (the denominator of eq. 21) [kg]."""
    return water_density * phi * volume


def pore_fill(absorbed, capacity):
    """The density of the pore water over ρ_w, s* = m_f/(ρ_w φ V) with capacity = ρ_w φ V
    (``pore_capacity``) and φ the packing's porosity (eq. 24); above 1 where the packing closed
    on pores that were full (compaction of saturated sand); 0 where there are no pores. [C]"""
    safe = jnp.where(capacity > 0, capacity, 1.0)
    return jnp.where(capacity > 0, absorbed / safe, 0.0)


def saturation(fill):
    """Thesis eq. (21), s = m_f/(ρ_w φ V) in [0, 1], from the pore fill s* (``pore_fill``):
    s = min(s*, 1). Water is incompressible next to the grains, so full pores that the packing
    squeezes keep their volume, φ = max(φ_24, m_f/(ρ_w V)), and stay full (s = 1) while the
    squeeze raises their pore pressure (eq. 25) instead. [C]"""
    return jnp.minimum(fill, 1.0)


def capillary_potential(s, capillary_pressure):
    """Thesis eqs. (22)–(23) (Lenaerts et al. 2008): the capillary potential Ψ = k_c (1 − s),
    which falls as the pores fill (the exponent n = 1 of MODEL.md, the thesis sentence) [Pa]."""
    return capillary_pressure * (1.0 - s)


def pore_pressure(fill, pore_modulus):
    """Thesis eq. (25), reconstructed, Tait's law (eq. 7) for the pore water: p = k_p (s*^γ − 1),
    γ = 7, with s* the pore water's density over ρ_w (``pore_fill``), clamped at 0 below full
    saturation (no tension: suction is the capillary potential's): the pressure of water
    squeezed in pores that the packing closed [Pa]."""
    return pore_modulus * (jnp.maximum(fill, 1.0) ** PORE_GAMMA - 1.0)


def flow_potential(p, psi, water_density, gravity, z):
    """The flow potential of Darcy's law with gravity (thesis eqs. 26–27, MODEL.md 28–30):
    Φ = p − Ψ + ρ_w g z, so that q = −(κ/μ)∇Φ = −(κ/μ)(∇(p − Ψ) − ρ_w g) with g along −z.
    Free water at ambient pressure has Φ = ρ_w g z (case B) [Pa]."""
    return p - psi + water_density * gravity * z


def wet_cohesion(s, dry_cohesion, capillary_cohesion, peak_saturation):
    """MODEL.md 3.4, wet cohesion (reconstructed): c(s) = c_dry + c_cap (s/s_p) e^(1 − s/s_p),
    zero capillary share when dry, c_cap at the peak saturation s_p (damp sand, Pakpour et al.
    2012: strongest near 1 % liquid by volume) and almost none saturated (e^(1 − 1/s_p)/s_p,
    1e-7 for s_p = 0.05). Smooth in s, c_cap and s_p. [Pa]"""
    u = s / peak_saturation
    return dry_cohesion + capillary_cohesion * u * jnp.exp(1.0 - u)


def wet_density(rest_density, absorbed, volume):
    """Thesis eq. (31): the rest density of wet sand, ρ0 = ρ_s0 + m_f/V [kg/m³]."""
    return rest_density + absorbed / volume


def effective_stress_total(stress, p, beta):
    """Thesis eq. (32) read as Terzaghi's effective stress (tension positive): the skeleton
    carries σ' = σ + β p I, so the total stress the momentum balance divides is
    σ = σ' − β p I. stress [..., 3, 3], p [...] -> [..., 3, 3]."""
    return stress - (beta * p)[..., None, None] * jnp.eye(3, dtype=stress.dtype)
