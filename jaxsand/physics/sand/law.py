"""Sand's constitutive law and yield tests (thesis section 3.3, MODEL.md §3.3), tension positive.

Stresses are **tension positive**, σ = −p I + (deviator), and the momentum balance is a = ∇·σ/ρ;
the thesis writes eqs. (8) and (12) with a leading minus sign, the compression-positive convention
of soil mechanics (Zhu & Bridson's). Where this departs from a literal reading of MODEL.md, and
why, is in docs/model_notes.md.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ...core.params import Config, Params
from ...sph.tensor import deviator, eye, safe_norm, trace
from ..water import tait_pressure

# Norm of the frictional stress per unit of sin φ·p (eq. 8: 1/sqrt(1/3)), in 2D and 3D; the yield
# test measures the trial deviator against the same surface, ‖s‖_F < YIELD_NORM (sin φ P + c).
FRICTION_NORM = float(np.sqrt(3.0))
YIELD_NORM = FRICTION_NORM


def strain_rate(grad_v: jnp.ndarray) -> jnp.ndarray:
    """Strain rate D = ½(∇v + ∇vᵀ) (thesis, below eq. 8). [..., d, d] -> [..., d, d]."""
    return 0.5 * (grad_v + jnp.swapaxes(grad_v, -1, -2))


def sand_pressure(rho: jnp.ndarray, params: Params, cfg: Config) -> jnp.ndarray:
    """Thesis eq. (7) for sand (Becker & Teschner 2007): p = B((ρ/ρ_s0)^γ − 1)⁺, B = ρ_s0 c0²/γ.

    ``water.tait_pressure`` with the sand's rest density. rho [C] -> [C].
    """
    return tait_pressure(rho, params.sand.density, params.sound_speed, cfg.gamma)


def frictional_stress(d_rate: jnp.ndarray, p: jnp.ndarray, friction_angle, dim: int) -> jnp.ndarray:
    """Thesis eq. (8) (Zhu & Bridson 2005): the frictional stress of flowing sand, tension positive,

        σ_f = sin φ · p · D' / (sqrt(1/3) ‖D'‖_F),   D' = D − (tr D/d) I,

    in 2D and 3D alike (FRICTION_NORM = sqrt(3)): ‖σ_f‖_F = sqrt(3) sin φ p. The factor is kept in
    2D because a 2D simulation is a plane-strain slice of the 3D model: in simple shear
    (D'_xy = γ̇/2, the flow of a flank or a layer on a floor) both give the shear stress
    τ = sqrt(3/2) sin φ p on the shear plane, where the normal stress is p. An infinite slope of
    flowing sand therefore stops where tan β = sqrt(3/2) sin φ (27.4°, 31.5°, 35.1° for
    φ = 25°, 30°, 35°). (2D's sqrt(1/2), ‖σ_f‖ = sqrt(d) sin φ p, would give τ = sin φ p and stop
    angles of 22.9°, 26.6°, 29.8°: no longer β ≈ φ, REFERENCES.md §4.) In 2D the Mohr circle of
    −pI + σ_f has radius sqrt(3/2) sin φ p around −p.

    Only the deviator of D drives friction (the volumetric part is the pressure's business), so σ_f
    is traceless. The sign is + because stresses are tension positive here: σ_f : D >= 0, friction
    dissipates (the thesis's minus sign is the compression-positive convention). Flowing sand
    carries no cohesion: a cohesive bond that yields is broken (with c in σ_f a vertical cut of
    1.6 H_c stands, against REFERENCES.md §5).
    NaN-safe: σ_f = 0 where D' = 0, with a finite gradient.
    d_rate [..., d, d], p [...], friction_angle [] -> [..., d, d].
    """
    dev = deviator(d_rate)
    norm, pos = safe_norm(jnp.sum(dev * dev, axis=(-2, -1)))
    scale = jnp.sin(friction_angle) * p * FRICTION_NORM / jnp.where(pos, norm, 1.0)
    return jnp.where(pos[..., None, None], scale[..., None, None] * dev, 0.0)


def rigid_stress(d_rate: jnp.ndarray, rho: jnp.ndarray, spacing: float, dt) -> jnp.ndarray:
    """Thesis eq. (12) (Zhu & Bridson 2005): the stress that stops a particle's deformation within
    one step, σ_r = ρ D Δx²/Δt (tension positive, like a viscous stress with ν = Δx²/Δt; the thesis
    writes −ρ D Δx²/Δt compression positive). Its trace makes dilation (tr D > 0) lower the
    confining pressure of the yield test. d_rate [..., d, d], rho [...] -> [..., d, d].
    """
    return (rho * spacing**2 / dt)[..., None, None] * d_rate


# ---------------------------------------------------------------------------------------------
# 5. Mohr–Coulomb yield test (eqs. 10–11)
# ---------------------------------------------------------------------------------------------


def trial_stress(p: jnp.ndarray, sigma_r: jnp.ndarray) -> jnp.ndarray:
    """The trial stress of the yield test, σ = −p I + σ_r (tension positive). [...], [..., d, d]."""
    d = sigma_r.shape[-1]
    return sigma_r - p[..., None, None] * eye(d, sigma_r.dtype)


def mohr_coulomb_margin(sigma: jnp.ndarray, friction_angle, cohesion) -> jnp.ndarray:
    """Thesis eqs. (10)–(11) (Zhu & Bridson 2005): the yield margin of a (tension positive) trial
    stress σ [..., d, d],

        m = sin φ · P + c − ‖s‖_F / YIELD_NORM,   σ_m = tr σ/d,  P = −σ_m,  s = σ − σ_m I;

    the particle stays rigid where m > 0. YIELD_NORM = FRICTION_NORM = sqrt(3): the test asks
    whether the stress that would stop the particle lies inside the surface the frictional stress
    of eq. (8) lives on (‖σ_f‖_F = sqrt(3) sin φ p), which is Zhu & Bridson's reading of the rigid
    test: rigid where friction can stop the motion within the step. In MODEL.md's notation,
    σ̄ = ‖s‖_F/√2, this is sqrt(2/3) σ̄ < sin φ P + c; MODEL.md's sqrt(3) σ̄ < sin φ P + c is
    2.1 times weaker than the stress a flowing particle then receives, so particles whose stopping
    stress lies between the two flow under a friction that overshoots, and cohesive walls fail far
    below the Rankine–Culmann height (a 0.3 H_c cut collapsed). In 2D, where σ̄ is the Mohr circle
    radius, this is σ̄ < sqrt(3/2) (sin φ P + c). At rest (D = 0) m = sin φ p + c > 0 whenever
    p > 0 or c > 0. Returns [...] in Pa. NaN-safe at s = 0.
    """
    d = sigma.shape[-1]
    sigma_m = trace(sigma) / d
    s = sigma - sigma_m[..., None, None] * eye(d, sigma.dtype)
    norm, _ = safe_norm(jnp.sum(s * s, axis=(-2, -1)))
    return jnp.sin(friction_angle) * (-sigma_m) + cohesion - norm / YIELD_NORM


def is_rigid(margin: jnp.ndarray) -> jnp.ndarray:
    """Thesis eq. (10), the hard switch: rigid where the Mohr–Coulomb margin is > 0. [...] bool."""
    return margin > 0.0


def rigid_weight(margin: jnp.ndarray, temperature, smooth: bool) -> jnp.ndarray:
    """How rigid a particle is, in [0, 1] (eq. 10 switch, optionally relaxed).

    smooth=False: 1 where ``is_rigid`` else 0 (no gradient w.r.t. φ or c through the switch).
    smooth=True (SandConfig.smooth_yield): w = sigmoid(m / T), T = params.sand.yield_temperature
    in Pa, the width of the transition: w = 0.5 on the yield surface, 0.73 / 0.27 at m = ±T,
    > 0.99 beyond 4.6 T.
    T → 0 recovers the hard switch; choose T small against the stresses that decide yielding
    (sin φ ρ g H for a pile of height H), e.g. 1–10 % of it. margin [...] -> [...].
    """
    if smooth:
        return jax.nn.sigmoid(margin / temperature)
    return is_rigid(margin).astype(margin.dtype)


def sliding_margin(a_rel, a_support, rho, spacing: float, friction_angle, cohesion):
    """Coulomb's static test of a rigid particle on its support (not in the thesis; see below):

        m = ρ Δx (tan φ · N − |a_t|) + c,   N = max(−(a_rel − a_s)·n, 0),   n = a_s / |a_s|,
        a_t = a_rel − (a_rel·n) n,

    a_s [C, d] the acceleration of the pressure (sand's and the walls') that holds the particle,
    n its direction; a_rel [C, d] the particle's acceleration from all forces relative to its
    cluster's (``cluster_acceleration``); N the rest of the forces pressing it onto its support;
    ρ [C]; rigid where m > 0. For a slope at rest the pressure grows with depth and holds the
    particle along the slope's normal: N = g cos β and a_t = g sin β at every depth, and the test
    is the infinite-slope criterion tan β < tan φ; cohesion holds one particle layer, c/(ρ Δx).
    The rigid test of eq. (12) alone sees only the stress that would stop the particle's motion
    relative to its neighbours (σ_r ∝ Δx² ∇a), which vanishes where a whole slope would slide
    together; without this test rigid heaps held the slopes their last avalanches left (30° for
    φ = 25°, 42° for φ = 35°). Returns [C] in Pa.
    """
    s_norm, held = safe_norm(jnp.sum(a_support * a_support, axis=-1))
    n = jnp.where(held[:, None], a_support / jnp.where(held, s_norm, 1.0)[:, None], 0.0)
    a_t = a_rel - jnp.sum(a_rel * n, axis=-1, keepdims=True) * n
    t_norm, _ = safe_norm(jnp.sum(a_t * a_t, axis=-1))
    pressed = jnp.maximum(-jnp.sum((a_rel - a_support) * n, axis=-1), 0.0)
    return rho * spacing * (jnp.tan(friction_angle) * pressed - t_norm) + cohesion
