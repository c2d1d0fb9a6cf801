"""The stable time step of weakly compressible SPH."""

from __future__ import annotations

CFL_NUMBER = 0.4  # dt <= CFL_NUMBER · Δx / (c0 + |v|max); the run-time check allows 1.5 times this


def stable_dt(
    spacing: float, sound_speed: float, max_speed: float, viscosity: float, density: float
) -> float:
    """Largest stable fixed time step: the CFL limit CFL_NUMBER·Δx/(c0 + v_max) and the viscous
    limit 0.125 Δx² ρ0/μ (Monaghan 1992; Morris et al. 1997)."""
    cfl = CFL_NUMBER * spacing / (sound_speed + max_speed)
    visc = 0.125 * spacing**2 * density / viscosity if viscosity > 0 else float("inf")
    return min(cfl, visc)
