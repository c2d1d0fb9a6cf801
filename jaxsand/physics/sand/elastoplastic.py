"""Elastoplastic sand, the calibration model (MODEL.md §3.3b; Bui et al. 2008, Nguyen et al. 2017).

Every sand particle carries a Cauchy stress σ (tension positive; 3 × 3, in 2D the plane-strain
slice with σ_zz tracked). One step:

  1. the momentum balance a_i = Σ_j m_j (σ_i/ρ_i² + σ_j/ρ_j² − Π_ij I) ∇W̄_ij over the sand
     neighbors and the wall images (``stress_acceleration``), plus every other acceleration the
     particle feels (gravity, damping, water), and Coulomb friction on the box faces;
  2. the velocity gradient L of the new velocities (``operators.corrected_gradient``) drives the
     elastic predictor with the Jaumann rate (``jaumann_update``);
  3. the return map onto the Drucker–Prager cone matched to Mohr–Coulomb (``return_map``).

Statics and flow come from this one continuous law: no switch, no clusters, so the outcome of a
collapse is a smooth function of φ and c, and so is its gradient. Zhu & Bridson's rate-independent
friction (the thesis's model, ``physics.sand.stage`` with SandConfig.model = "clusters") is its
rigid-plastic limit E → ∞. Density: the volumes are those of the rest density, V_i = m_i/ρ_s0
(zero-dilatancy plasticity and elastic strains of |tr ε| ≤ p/K, below 1 %), so the free surface has
no summation-density deficit. The choices beyond MODEL.md are in docs/model_notes.md.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ...backends import PassInputs, PassLists, Term
from ...boundary.friction import floor_friction
from ...boundary.images import Images
from ...core.diagnostics import LAST, OR
from ...core.formula import F, formula
from ...core.params import Config, Params
from ...core.state import SAND, State
from ...sph.operators import (
    DivergenceSide,
    corrected_gradient,
    divergence_pair,
    divergence_weight,
    symmetric_components,
)
from ...sph.pairs import components, pair_pass, reflect
from ...sph.tensor import matmul, safe_norm, trace
from ..pores import effective_stress_total, wet_cohesion, wet_density
from ..water import artificial_viscosity_acceleration, inverse_r2


def elastic_moduli(youngs_modulus, poisson_ratio):
    """MODEL.md 3.3b: the bulk and shear moduli K = E/(3(1 − 2ν)), G = E/(2(1 + ν)) [Pa]."""
    k = youngs_modulus / (3.0 * (1.0 - 2.0 * poisson_ratio))
    g = youngs_modulus / (2.0 * (1.0 + poisson_ratio))
    return k, g


def wave_speed(youngs_modulus, poisson_ratio, density):
    """MODEL.md 3.3b: the elastic P-wave speed √((K + 4G/3)/ρ) [m/s] that the time step resolves
    and that scales the sand's artificial viscosity."""
    k, g = elastic_moduli(youngs_modulus, poisson_ratio)
    return jnp.sqrt((k + 4.0 * g / 3.0) / density)


def youngs_modulus_for(wave_speed_target: float, poisson_ratio: float, density: float) -> float:
    """The E whose P-wave speed (``wave_speed``) is ``wave_speed_target``:
    E = ρ c² (1 + ν)(1 − 2ν)/(1 − ν)."""
    nu = poisson_ratio
    return density * wave_speed_target**2 * (1.0 + nu) * (1.0 - 2.0 * nu) / (1.0 - nu)


def drucker_prager(friction_angle, cohesion):
    """MODEL.md 3.3b: the Drucker–Prager cone f = √J2 + α I1 − k matched to Mohr–Coulomb in the
    plane-strain flow of this law, α = sin φ/3, k = c cos φ.

    With zero dilatancy the plastic strain rate is along the deviator s, so a steady plane-strain
    flow (ε̇_zz = 0) has s_zz = 0: σ_zz is the mean of the in-plane stresses, √J2 is the radius
    R of the in-plane Mohr circle and I1/3 its centre m, and f = 0 is R = c cos φ − m sin φ,
    the Mohr–Coulomb criterion τ = c + σ_n tan φ on the planes of failure. φ and c then mean
    what they mean in a soil lab (repose at φ, Rankine's cut height). Bui et al. 2008's
    α = tan φ/√(9 + 12 tan² φ), k = 3c/√(9 + 12 tan² φ) (MODEL.md's formula) is the match for an
    associated flow rule; with this law's zero dilatancy it would shift φ by 1° at 30° and c by
    4 % (docs/model_notes.md). 3D uses the same cone, exact for the plane-strain flows of slopes
    and cuts; it lies between the inner and outer cones of the Mohr–Coulomb pyramid."""
    return jnp.sin(friction_angle) / 3.0, cohesion * jnp.cos(friction_angle)


def embed3(a: jnp.ndarray) -> jnp.ndarray:
    """[..., d, d] -> [..., 3, 3]: a 2D tensor as the in-plane block of a plane-strain one."""
    if a.shape[-1] == 3:
        return a
    return jnp.pad(a, [(0, 0)] * (a.ndim - 2) + [(0, 1), (0, 1)])


def _eye3(like: jnp.ndarray) -> jnp.ndarray:
    return jnp.eye(3, dtype=like.dtype)


def jaumann_update(sigma, grad_v, bulk, shear, dt):
    """MODEL.md 3.3b, the elastic predictor with the Jaumann rate:
    σ* = σ + Δt (2G ε̇' + K tr(ε̇) I + ω σ − σ ω), ε̇ = ½(L + Lᵀ), ε̇' its deviator (3D),
    ω = ½(L − Lᵀ), L_ab = ∂v_a/∂x_b. sigma, grad_v [..., 3, 3] -> [..., 3, 3]."""
    eps = 0.5 * (grad_v + jnp.swapaxes(grad_v, -1, -2))
    omega = 0.5 * (grad_v - jnp.swapaxes(grad_v, -1, -2))
    vol = trace(eps)[..., None, None] * _eye3(sigma)
    rate = 2.0 * shear * (eps - vol / 3.0) + bulk * vol
    rate = rate + matmul(omega, sigma) - matmul(sigma, omega)
    return sigma + dt * rate


def return_map(sigma, alpha, k):
    """MODEL.md 3.3b, the return onto the Drucker–Prager cone (Bui et al. 2008, §3.3):

      tension cut: where I1 = tr σ exceeds the apex k/α, σ ← σ − (I1 − k/α)/3 I;
      radial return: where √J2 > k − α I1, s ← s (k − α I1)/√J2 (zero dilatancy),

    with s = σ − I1/3 I, J2 = ½ s:s. Continuous and piecewise smooth in σ, φ and c.
    sigma [..., 3, 3] -> (σ [..., 3, 3], yielding [...] bool: the cone was reached)."""
    one = _eye3(sigma)
    apex = k / alpha
    i1 = jnp.minimum(trace(sigma), apex)
    s = sigma - (trace(sigma) / 3.0)[..., None, None] * one
    sqrt_j2, _ = safe_norm(0.5 * jnp.sum(s * s, axis=(-2, -1)))
    limit = jnp.maximum(k - alpha * i1, 0.0)  # >= 0 also where rounding puts I1 past the apex
    over = sqrt_j2 > limit
    scale = jnp.where(over, limit / jnp.where(over, sqrt_j2, 1.0), 1.0)
    return scale[..., None, None] * s + (i1 / 3.0)[..., None, None] * one, over


def geostatic_stress(state: State, params: Params, cfg: Config) -> jnp.ndarray:
    """The stress of sand at rest under its own weight: σ_v = −ρ g z_d along gravity and
    K0 σ_v across it, with Jaky's K0 = 1 − sin φ (the earth pressure at rest); z_d the depth
    below the top of the sand in the particle's column (cells of one spacing across), plus half a
    spacing; ρ the particle's wet density ρ_s0 + m_f/V (eq. 31, ρ_s0 when dry). Zero off sand.
    [C, 3, 3]."""
    sand = state.kind == SAND
    up, dx = cfg.dim - 1, cfg.spacing
    lo = jnp.asarray(cfg.lower, state.x.dtype)
    cells = [int(-(-(cfg.upper[a] - cfg.lower[a]) // dx)) + 1 for a in range(up)]
    index = jnp.zeros(state.capacity, jnp.int32)
    for a in range(up):
        col = jnp.clip(jnp.floor((state.x[:, a] - lo[a]) / dx), 0, cells[a] - 1)
        index = index * cells[a] + col.astype(jnp.int32)
    z = state.x[:, up]
    n = 1
    for c in cells:
        n *= c
    top = jax.ops.segment_max(jnp.where(sand, z, -jnp.inf), index, num_segments=n)
    depth = jnp.maximum(top[index] - z, 0.0) + 0.5 * dx
    vol = jnp.where(sand, state.mass / params.sand.density, 1.0)
    rho = wet_density(params.sand.density, jnp.where(sand, state.absorbed, 0.0), vol)
    sigma_v = -rho * params.gravity * depth
    k0 = 1.0 - jnp.sin(params.sand.friction_angle)
    axis = 2 if cfg.dim == 3 else 1  # the vertical of the 3 × 3 stress
    diag = jnp.full(3, k0).at[axis].set(1.0)
    sigma = sigma_v[:, None, None] * jnp.diag(diag)
    return jnp.where(sand[:, None, None], sigma, 0.0)


@formula
def plastic_pair(i, j, x0, x1, x2, r2, f, hbar, a_xx, a_yy, a_zz, a_xy, a_xz, a_yz, u0, u1, u2,
                 side, coef):  # fmt: skip
    """MODEL.md 3.3b momentum, one pair: a_ij = m_j (A_i + A_j − Π_ij I) ∇W̄_ij with A = σ/ρ²
    (``operators.divergence_pair``) and Π_ij Monaghan's artificial viscosity with the sand's α and
    its elastic wave speed (``water.artificial_viscosity_acceleration``). j's tensor A_j (six
    components) and velocity u come in as arguments, so that a wall image passes its mirrored
    ones. Returns the three components of a_ij."""
    m_j = side.mass[j]
    vx = (side.v0[i] - u0) * x0 + (side.v1[i] - u1) * x1 + (side.v2[i] - u2) * x2
    inv_r2 = inverse_r2(r2, hbar)
    av = artificial_viscosity_acceleration(
        f, hbar, vx, inv_r2, m_j, side.inv_rho[i], side.inv_rho[j], coef.alpha, coef.wave_speed
    )
    s0, s1, s2 = divergence_pair(
        divergence_weight(m_j, f),
        side.a_xx[i] + a_xx,
        side.a_yy[i] + a_yy,
        side.a_zz[i] + a_zz,
        side.a_xy[i] + a_xy,
        side.a_xz[i] + a_xz,
        side.a_yz[i] + a_yz,
        x0, x1, x2,
    )  # fmt: skip
    return s0 + av * x0, s1 + av * x1, s2 + av * x2


@formula
def stress_term(i, j, x0, x1, x2, r2, w, f, hbar, side, coef):
    """``plastic_pair`` of sand neighbor j of i."""
    return plastic_pair(
        i, j, x0, x1, x2, r2, f, hbar,
        side.a_xx[j], side.a_yy[j], side.a_zz[j], side.a_xy[j], side.a_xz[j], side.a_yz[j],
        side.v0[j], side.v1[j], side.v2[j], side, coef,
    )  # fmt: skip


@formula
def image_stress_term(i, j, x0, x1, x2, r2, w, f, hbar, z_j, z_image, fl0, fl1, fl2, side,
                      coef):  # fmt: skip
    """``plastic_pair`` of the wall image j' = R x_j of sand neighbor j: the image carries the
    mirrored tensor R A_j R, continued hydrostatically to where it sits, + g (z' − z_j)/ρ_j I
    (free-slip walls that hold a column at rest right down to the floor, as
    ``boundary.walls.image_pressure`` does for water), and the mirrored velocity R v_j
    (R = diag(1 − 2 fl))."""
    zero = F(0.0)
    lift = coef.gravity * (z_image - z_j) * side.inv_rho[j]
    s0, s1, s2 = F(1.0) - F(2.0) * fl0, F(1.0) - F(2.0) * fl1, F(1.0) - F(2.0) * fl2
    return plastic_pair(
        i, j, x0, x1, x2, r2, f, hbar,
        side.a_xx[j] + lift, side.a_yy[j] + lift, side.a_zz[j] + lift,
        s0 * s1 * side.a_xy[j], s0 * s2 * side.a_xz[j], s1 * s2 * side.a_yz[j],
        reflect(side.v0[j], fl0, zero), reflect(side.v1[j], fl1, zero),
        reflect(side.v2[j], fl2, zero), side, coef,
    )  # fmt: skip


StressSide = NamedTuple(
    "StressSide",
    [*DivergenceSide.__annotations__.items()]
    + [(name, jnp.ndarray) for name in ("v0", "v1", "v2", "inv_rho")],
)
StressSide.__doc__ = """Per-particle scalars of the momentum balance, [C] each: those of the
symmetric divergence (``operators.DivergenceSide``: the wet mass and the components of A = σ/ρ²,
zero off sand), the velocity v0, v1, v2 and inv_rho = 1/ρ."""


class StressCoefficients(NamedTuple):
    """The traced constants of the momentum balance: the sand's artificial viscosity α, its
    elastic wave speed (``wave_speed``) and gravity g."""

    alpha: jnp.ndarray
    wave_speed: jnp.ndarray
    gravity: jnp.ndarray


stress_pass = pair_pass(Term("neighbors", stress_term, width=3))
image_stress_pass = pair_pass(Term("images", image_stress_term, width=3))


class StressTerms(NamedTuple):
    """``stress_acceleration``'s outcome [C, d]: from the sand neighbors, and from the wall
    images (the walls' push, which also sets their Coulomb friction)."""

    neighbors: jnp.ndarray
    walls: jnp.ndarray


def stress_acceleration(state: State, nbr, images: Images, stress, params: Params, cfg: Config):
    """MODEL.md 3.3b momentum, a_i = Σ_j m_j (σ_i/ρ_i² + σ_j/ρ_j² − Π_ij I) ∇W̄_ij over the sand
    neighbors j of each sand particle i (``stress_term``; ρ = ρ_s0) and over their wall images
    (``image_stress_term``). Each pair force is antisymmetric: momentum is conserved.
    stress [C, 3, 3] symmetric -> StressTerms.

    Wet sand (thesis eq. 31, ``pores.wet_density``): a particle carries its absorbed water,
    mass m + m_f and density ρ_s0 + m_f/V with V = m/ρ_s0 (ρ_s0 and m when dry)."""
    d = cfg.dim
    sand = state.kind == SAND
    rho_s = params.sand.density
    vol = jnp.where(sand, state.mass / rho_s, 1.0)
    inv_rho = 1.0 / jnp.where(sand, wet_density(rho_s, state.absorbed, vol), rho_s)
    a = jnp.where(sand[:, None, None], stress[:, :d, :d] * (inv_rho**2)[:, None, None], 0.0)
    m = jnp.where(sand, state.mass + state.absorbed, 0.0)
    sp = params.sand
    side = StressSide(m, *symmetric_components(a), *components(state.v), inv_rho)
    coef = StressCoefficients(
        sp.artificial_viscosity,
        wave_speed(sp.youngs_modulus, sp.poisson_ratio, rho_s),
        jnp.asarray(params.gravity, state.x.dtype),
    )
    inputs = PassInputs(state.x, None, jnp.where(state.alive, state.h, 1.0), side, coef)
    acc = stress_pass(inputs, PassLists(nbr, rows=sand), cfg)[:, :d]
    wall = image_stress_pass(inputs, PassLists(nbr, images, rows=sand), cfg)[:, :d]
    keep = sand[:, None]
    return StressTerms(jnp.where(keep, acc, 0.0), jnp.where(keep, wall, 0.0))


def velocity_gradient(state: State, nbr, images: Images, v, params: Params, cfg: Config):
    """L_i = ∂v/∂x at the sand particles, the corrected gradient (``operators.corrected_gradient``,
    V_j = m_j/ρ_s0) over the sand neighbors and their wall images, which carry the mirrored
    velocity R v_j, as in ``stress_acceleration``: the mirrored material is the same on both
    sides, so a particle that moves away from a wall stretches towards its image as it
    compresses towards its neighbors. Without the images the one-sided gradient sees only the
    compression, and the image's stress, which mirrors the particle's own, pushes it further
    from the wall (an instability that grows within 0.1 s in a bed at rest). v [C, d] ->
    [C, d, d], zero off sand."""
    sand = state.kind == SAND
    vol = jnp.where(sand, state.mass / params.sand.density, 0.0)
    h = jnp.where(state.alive, state.h, 1.0)
    grad = corrected_gradient(state.x, v, h, vol, nbr, cfg, images, rows=sand)
    return jnp.where(sand[:, None, None], grad, 0.0)


class PlasticForces(NamedTuple):
    """``elastoplastic_forces``'s outcome (zero off sand): acceleration [C, d] of every sand
    particle (all forces), stress [C, 3, 3] at the end of the step, yielding [C] bool."""

    acceleration: jnp.ndarray
    stress: jnp.ndarray
    yielding: jnp.ndarray


class PlasticReport(NamedTuple):
    """The sand stage's diagnostics under the elastoplastic law: flags; n_yielding, the sand
    particles on the yield cone, and n_sand, both of the last step."""

    flags: jnp.ndarray
    n_yielding: jnp.ndarray
    n_sand: jnp.ndarray

    REDUCE = {"flags": OR, "n_yielding": LAST, "n_sand": LAST}


def elastoplastic_forces(
    state: State, nbr, images: Images, a_other, params: Params, cfg: Config, pore=None
):
    """One step of the elastoplastic law (module docstring): nbr [C, K]; images the wall images;
    a_other [C, d] the accelerations that are not the sand's stress (gravity, damping, water;
    sand rows read). Coulomb friction on the faces (μ = tan φ, ``boundary.friction``; on the
    first layer or on every particle the wall images push, SandConfig.wall_friction) acts on the
    velocity the forces predict, and the stress is updated with the velocity gradient of the
    velocity the step ends with. Returns (PlasticForces, PlasticReport).

    Wet sand (thesis 3.4, ``physics.porous``): the state's stress is the skeleton's effective
    stress σ', the momentum balance divides the total stress σ' − β p I with the pore pressure
    pore [C] (eq. 32; None without porous flow), the masses and densities carry the absorbed
    water (eq. 31, ``stress_acceleration``), and the cone's cohesion is the saturation's,
    c(s) = c_dry + c_cap (s/s_p) e^(1 − s/s_p) (``pores.wet_cohesion``)."""
    dt = cfg.dt
    sand = state.kind == SAND
    sp = params.sand
    total = state.stress
    if pore is not None:
        total = effective_stress_total(state.stress, pore, sp.effective_stress)
    terms = stress_acceleration(state, nbr, images, total, params, cfg)
    acc = jnp.where(sand[:, None], a_other, 0.0) + terms.neighbors + terms.walls
    friction = jnp.tan(sp.friction_angle)
    reach = cfg.support if cfg.sand.wall_friction == "load" else None
    v_pred = state.v + dt * acc
    acc = acc + floor_friction(state.x, v_pred, terms.walls, dt, friction, cfg, reach) / dt
    acc = jnp.where(sand[:, None], acc, 0.0)

    grad_v = velocity_gradient(state, nbr, images, state.v + dt * acc, params, cfg)
    bulk, shear = elastic_moduli(sp.youngs_modulus, sp.poisson_ratio)
    trial = jaumann_update(state.stress, embed3(grad_v), bulk, shear, dt)
    cohesion = wet_cohesion(
        state.saturation, sp.cohesion, sp.capillary_cohesion, sp.peak_saturation
    )
    alpha, k = drucker_prager(sp.friction_angle, cohesion)
    stress, yielding = return_map(trial, alpha, k)
    stress = jnp.where(sand[:, None, None], stress, 0.0)
    yielding = sand & yielding
    report = PlasticReport(
        flags=jnp.int32(0),
        n_yielding=jnp.sum(yielding).astype(jnp.int32),
        n_sand=jnp.sum(sand).astype(jnp.int32),
    )
    return PlasticForces(acc, stress, yielding), report


def no_plastic(state: State) -> tuple[PlasticForces, PlasticReport]:
    """The outcome of the stage for a state without sand."""
    zero = jnp.int32(0)
    forces = PlasticForces(jnp.zeros_like(state.x), state.stress, jnp.zeros(state.capacity, bool))
    return forces, PlasticReport(zero, zero, zero)
