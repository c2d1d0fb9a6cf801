"""Sand as a frictional continuum with rigid clusters (thesis section 3.3).

After Zhu & Bridson 2005 ("Animating sand as a fluid"), moved onto SPH particles as in the thesis:
every sand particle is either *flowing* (it yields; the frictional stress of eq. 8 acts on it) or
*rigid* (the stress that would stop its deformation within one step is admissible, eqs. 10–12).
Rigid particles that touch form clusters that move as rigid bodies (eqs. 12–18, Baraff 1997).
Equation numbers follow docs/MODEL.md §3.3; ``sand_stage`` composes one step.

Sign convention: stresses are **tension positive** throughout this module, σ = −p I + (deviator),
and the momentum balance is a = ∇·σ / ρ (eqs. 19–20 with σ = −pI gives the usual pressure
acceleration −∇p/ρ). The thesis writes eqs. (8) and (12) with a leading minus sign, which is the
compression-positive convention of soil mechanics (Zhu & Bridson's): taken literally in the
tension-positive balance above, both would act as a *negative* viscosity and accelerate shear.
Here σ_f = +sin φ p D̂ √3 and σ_r = +ρ D Δx²/Δt; test_sand.py checks that the frictional stress
dissipates kinetic energy and that dilation lowers the confining pressure.

Where this module departs from a literal reading of MODEL.md, and why (each was measured against
../shared/validation/REFERENCES.md, see docs/validation/sand.md):
  * eq. (8) keeps the thesis's factor sqrt(1/3) in 2D as well, so that a 2D (plane-strain) flow
    carries the same stress as the 3D model in the same flow: in simple shear the shear stress on
    the shear plane is sqrt(3/2) sin φ p in both (``frictional_stress``);
  * the yield test (eqs. 10–11) uses the yield surface the frictional stress lives on,
    ‖s‖_F < sqrt(3) (sin φ P + c), instead of MODEL.md's sqrt(3) σ̄ < sin φ P + c, which is
    2.1 times weaker than the stress eq. (8) applies to a flowing particle
    (``mohr_coulomb_margin``); with MODEL.md's constant a vertical cut of 0.3 H_c collapses;
  * the strain rate of the test is that of the intermediate velocity v* = v + Δt a_p after the
    pressure forces and gravity (the thesis: the pressure makes "the intermediate velocity field
    nearly incompressible"; Zhu & Bridson test after the pressure projection), so a column at rest
    is rigid but its unsupported face is not;
  * the pressure that confines the yield test and the friction is the Shepard average of the sand
    pressure over the kernel (``pressure_acceleration``): the summation density of the outer layer
    of a pile (within one support of the free surface) is deficient, its Tait pressure clamps to
    zero, and without it that layer has neither friction nor strength and drains off the pile.

Shapes: C slots, K neighbor slots, d = cfg.dim. Only sand particles (kind == 2) take part, and only
their sand neighbors count (the water's share enters through ``water_force_on_sand``); non-sand rows
of every per-particle output are zero (or unchanged velocities / positions). All functions are pure
and jit-safe; the friction angle φ (radians) and the cohesion c (Pa) always come in as traced
arrays. Discrete decisions (the yield switch, cluster membership, the correction fallback) are made
on stop_gradient'ed or boolean values; where a fit needs a gradient through the switch,
Config.smooth_yield turns it into a sigmoid (see ``rigid_weight``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import fluid, kernels
from .boundary import image_pressure_acceleration
from .fluid import pair_geometry, tait_pressure
from .neighbors import FAR, pad, pair_sum
from .params import Config, Params
from .state import SAND, WATER, State

_TINY = 1.0e-24  # squared norms below this count as zero (double-where guard of sqrt and 1/x)

# Fallback of the kernel-gradient correction (eq. 9): the corrected gradient uses L = B⁻¹ only
# where B = Σ_j V_j x_ji ⊗ ∇W̄_ij is well conditioned. B is symmetric positive semi-definite
# (∇W̄_ij = F̄ x_ij with F̄ <= 0), B ≈ I under a full support and ≈ I/2 at a flat free surface.
CORRECTION_MIN_TRACE = 0.1  # tr(B)/d below this: too few neighbors, keep L = I
CORRECTION_MIN_RATIO = 0.05  # det(B)/(tr(B)/d)^d below this: degenerate (e.g. a chain), L = I

# A particle within WALL_CONTACT · Δx of a face feels Coulomb friction from it (``floor_friction``).
WALL_CONTACT = 1.0

# 3D inertia tensors with det(I) < INERTIA_MIN_RATIO (tr I/3)³ (collinear clusters) are regularised.
INERTIA_MIN_RATIO = 1.0e-6

# Norm of the frictional stress per unit of sin φ·p (eq. 8: 1/sqrt(1/3)), in 2D and 3D; the yield
# test measures the trial deviator against the same surface, ‖s‖_F < YIELD_NORM (sin φ P + c).
FRICTION_NORM = float(np.sqrt(3.0))
YIELD_NORM = FRICTION_NORM


# ---------------------------------------------------------------------------------------------
# small tensor helpers
# ---------------------------------------------------------------------------------------------


def _uniform(cfg: Config) -> float | None:
    """The constant support of Config.uniform_support for ``pair_geometry`` (None: per pair)."""
    return cfg.support if cfg.uniform_support else None


def _eye(dim: int, dtype) -> jnp.ndarray:
    return jnp.eye(dim, dtype=dtype)


def _trace(a: jnp.ndarray) -> jnp.ndarray:
    return jnp.trace(a, axis1=-2, axis2=-1)


def _det(a: jnp.ndarray) -> jnp.ndarray:
    """Determinant of [..., d, d] (d = 2, 3) as a polynomial: finite gradient where singular."""
    if a.shape[-1] == 2:
        return a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
    return (
        a[..., 0, 0] * (a[..., 1, 1] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 1])
        - a[..., 0, 1] * (a[..., 1, 0] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 0])
        + a[..., 0, 2] * (a[..., 1, 0] * a[..., 2, 1] - a[..., 1, 1] * a[..., 2, 0])
    )


def _safe_norm(sq: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(sqrt(sq), sq > _TINY) with a double where, so that the gradient at sq = 0 is finite (0)."""
    pos = sq > _TINY
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0), pos


def cross(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """a × b: [..., 3] in 3D; in 2D the scalar a_x b_y − a_y b_x [...]."""
    if a.shape[-1] == 2:
        return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return jnp.cross(a, b)


def omega_cross(omega: jnp.ndarray, r: jnp.ndarray) -> jnp.ndarray:
    """ω × r: ω, r [..., 3] in 3D; in 2D ω is a scalar [...] and ω × r = ω (−r_y, r_x)."""
    if r.shape[-1] == 2:
        return omega[..., None] * jnp.stack([-r[..., 1], r[..., 0]], axis=-1)
    return jnp.cross(omega, r)


# ---------------------------------------------------------------------------------------------
# 1. velocity gradient and strain rate (eq. 9 form)
# ---------------------------------------------------------------------------------------------


def correction_matrix(b: jnp.ndarray) -> jnp.ndarray:
    """Kernel-gradient correction L_i = B_i⁻¹ of the eq. (9) gradient (Bonet & Lok 1999).

    b [C, d, d] is B_i = Σ_j V_j x_ji ⊗ ∇W̄_ij (x_ji = x_j − x_i). With it the corrected gradient
    (Σ_j V_j (f_j − f_i) ⊗ ∇W̄_ij) L_i is exact for linear fields f wherever B is invertible, also
    at free surfaces and corners. Where B is ill-conditioned (tr B/d < CORRECTION_MIN_TRACE: few
    neighbors; det B/(tr B/d)^d < CORRECTION_MIN_RATIO: neighbors along a line or a plane) the
    correction falls back to L = I, the plain SPH gradient (zero for an isolated particle).
    Returns [C, d, d].
    """
    d = b.shape[-1]
    eye = _eye(d, b.dtype)
    scale = _trace(b) / d
    ratio = _det(b) / jnp.where(scale > 0, scale, 1.0) ** d
    ok = (scale > CORRECTION_MIN_TRACE) & (ratio > CORRECTION_MIN_RATIO)
    b_safe = jnp.where(ok[..., None, None], b, eye)
    return jnp.where(ok[..., None, None], jnp.linalg.inv(b_safe), eye)


def velocity_gradient(state: State, rho: jnp.ndarray, cfg: Config) -> jnp.ndarray:
    """Thesis eq. (9) form (Solenthaler et al. 2007), with the kernel-gradient correction:

        ∇v_i = (Σ_j V_j (v_j − v_i) ⊗ ∇W̄_ij) L_i,   (∇v)_ab = ∂v_a/∂x_b,   V_j = m_j/ρ_j,

    summed over the sand neighbors j of sand particles i; L_i from ``correction_matrix``.
    state.x, state.v [C, d], rho [C] -> [C, d, d], zero on non-sand rows.
    """
    sand = state.kind == SAND
    vol = jnp.where(sand, state.mass / jnp.where(sand & (rho > 0), rho, 1.0), 0.0)
    own = (state.x, state.v, state.h)
    other = (pad(state.x, FAR), pad(state.v, 0.0), pad(state.h, 1.0), pad(vol, 0.0))

    def term(o, t):
        x_i, v_i, h_i = o
        x_j, v_j, h_j, vol_j = t
        g = pair_geometry(x_i, x_j, h_i, h_j, cfg.dim, _uniform(cfg))
        grad = (vol_j * g.f)[..., None] * g.x_ij  # V_j ∇W̄_ij
        dv = v_j - v_i
        return dv[..., :, None] * grad[..., None, :], (-g.x_ij)[..., :, None] * grad[..., None, :]

    g_raw, b = pair_sum(term, state.nbr, own, other, cfg.pair_loop)
    grad_v = g_raw @ correction_matrix(b)
    return jnp.where(sand[:, None, None], grad_v, 0.0)


def strain_rate(grad_v: jnp.ndarray) -> jnp.ndarray:
    """Strain rate D = ½(∇v + ∇vᵀ) (thesis, below eq. 8). [..., d, d] -> [..., d, d]."""
    return 0.5 * (grad_v + jnp.swapaxes(grad_v, -1, -2))


def deviator(a: jnp.ndarray) -> jnp.ndarray:
    """Deviatoric part a − (tr a / d) I of [..., d, d]."""
    d = a.shape[-1]
    return a - (_trace(a) / d)[..., None, None] * _eye(d, a.dtype)


# ---------------------------------------------------------------------------------------------
# 2.–4. pressure, frictional stress, rigid stress (eqs. 7, 8, 12)
# ---------------------------------------------------------------------------------------------


def sand_pressure(rho: jnp.ndarray, params: Params, cfg: Config) -> jnp.ndarray:
    """Thesis eq. (7) for sand (Becker & Teschner 2007): p = B((ρ/ρ_s0)^γ − 1)⁺, B = ρ_s0 c0²/γ.

    ``fluid.tait_pressure`` with params.sand_density as the rest density. rho [C] -> [C].
    """
    return tait_pressure(rho, params.sand_density, params.sound_speed, cfg.gamma)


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
    norm, pos = _safe_norm(jnp.sum(dev * dev, axis=(-2, -1)))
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
    return sigma_r - p[..., None, None] * _eye(d, sigma_r.dtype)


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
    sigma_m = _trace(sigma) / d
    s = sigma - sigma_m[..., None, None] * _eye(d, sigma.dtype)
    norm, _ = _safe_norm(jnp.sum(s * s, axis=(-2, -1)))
    return jnp.sin(friction_angle) * (-sigma_m) + cohesion - norm / YIELD_NORM


def is_rigid(margin: jnp.ndarray) -> jnp.ndarray:
    """Thesis eq. (10), the hard switch: rigid where the Mohr–Coulomb margin is > 0. [...] bool."""
    return margin > 0.0


def rigid_weight(margin: jnp.ndarray, temperature, smooth: bool) -> jnp.ndarray:
    """How rigid a particle is, in [0, 1] (eq. 10 switch, optionally relaxed).

    smooth=False: 1 where ``is_rigid`` else 0 (no gradient w.r.t. φ or c through the switch).
    smooth=True (Config.smooth_yield): w = sigmoid(m / T), T = params.yield_temperature in Pa, the
    width of the transition: w = 0.5 on the yield surface, 0.73 / 0.27 at m = ±T, > 0.99 beyond
    4.6 T.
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
    s_norm, held = _safe_norm(jnp.sum(a_support * a_support, axis=-1))
    n = jnp.where(held[:, None], a_support / jnp.where(held, s_norm, 1.0)[:, None], 0.0)
    a_t = a_rel - jnp.sum(a_rel * n, axis=-1, keepdims=True) * n
    t_norm, _ = _safe_norm(jnp.sum(a_t * a_t, axis=-1))
    pressed = jnp.maximum(-jnp.sum((a_rel - a_support) * n, axis=-1), 0.0)
    return rho * spacing * (jnp.tan(friction_angle) * pressed - t_norm) + cohesion


# ---------------------------------------------------------------------------------------------
# 6. rigid clusters (connected components)
# ---------------------------------------------------------------------------------------------


class Clusters(NamedTuple):
    """Rigid clusters.

    labels  [C] int32, the smallest slot index of the particle's cluster for rigid sand particles,
            C (the empty marker) for every other slot
    count   []  int32, number of clusters
    rounds  []  int32, propagation rounds the while_loop took (converged when < capacity + 1)
    """

    labels: jnp.ndarray
    count: jnp.ndarray
    rounds: jnp.ndarray


def cluster_edges(state: State, rigid: jnp.ndarray, cfg: Config) -> jnp.ndarray:
    """[C, K] bool: list slot k of particle i joins two rigid sand particles closer than the support
    h̄_ij = (h_i + h_j)/2 (thesis: "neighboring particles and within a support range")."""
    c = state.capacity
    x = jax.lax.stop_gradient(state.x)
    h = jax.lax.stop_gradient(state.h)
    ok = jnp.concatenate([rigid & (state.kind == SAND), jnp.zeros((1,), bool)])
    x_pad, h_pad = pad(x, FAR), pad(h, 1.0)

    def column(_, col):
        dx = x - x_pad[col]
        hbar = 0.5 * (h + h_pad[col])
        near = jnp.sum(dx * dx, axis=-1) < hbar * hbar
        return None, near & ok[:c] & ok[col] & (col < c)

    _, cols = jax.lax.scan(column, None, state.nbr.T)
    return cols.T


def rigid_clusters(state: State, rigid: jnp.ndarray, cfg: Config) -> Clusters:
    """Connected components of the rigid sand particles (the thesis's breadth-first search).

    Min-label propagation over the neighbor list until nothing changes (lax.while_loop), each round:
    pull (l_i ← min(l_i, min_j l_j) over edges), push (l_j ← min(l_j, l_i), so an asymmetric list
    from an overflowed neighbor list still counts as undirected), hook (l[l_i] ← min(l[l_i], l_i),
    which moves the component's root) and two pointer jumps l ← l[l]. Every label is at all times
    a slot of the same component and never above the slot's own index, so the fixed point is the
    smallest index of each component; hooking and jumping only lower labels faster than plain
    propagation, so at most (diameter + 1) <= C rounds are needed and in practice O(log C).
    Inputs are stop_gradient'ed. rigid [C] bool -> Clusters (labels [C]: C on non-rigid slots).
    """
    c = state.capacity
    rigid = jax.lax.stop_gradient(rigid) & (state.kind == SAND)
    edges = cluster_edges(state, rigid, cfg)
    nbr_e = jnp.where(edges, state.nbr, c)  # [C, K], C where no edge
    idx = jnp.arange(c, dtype=jnp.int32)
    lab0 = jnp.concatenate([jnp.where(rigid, idx, c), jnp.array([c], jnp.int32)])  # [C + 1]

    def body(carry):
        lab, _, it = carry
        pulled = jnp.minimum(lab[:c], jnp.min(lab[nbr_e], axis=1))
        new = jnp.concatenate([pulled, jnp.array([c], jnp.int32)])
        new = new.at[lab[:c]].min(pulled)  # hook: the old root takes the new label
        new = new.at[nbr_e].min(jnp.where(edges, pulled[:, None], c))  # push along edges
        new = new.at[c].set(c)
        new = new[new]
        new = new[new]
        return new, jnp.any(new != lab), it + 1

    def cond(carry):
        return carry[1] & (carry[2] < c + 1)

    lab, _, rounds = jax.lax.while_loop(cond, body, (lab0, jnp.bool_(True), jnp.int32(0)))
    labels = lab[:c]
    count = jnp.sum(rigid & (labels == idx)).astype(jnp.int32)
    return Clusters(labels=labels, count=count, rounds=rounds)


# ---------------------------------------------------------------------------------------------
# 7. rigid-body motion of the clusters (eqs. 12–18, Baraff 1997)
# ---------------------------------------------------------------------------------------------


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


def _segsum(values, seg, n):
    return jax.ops.segment_sum(values, seg, num_segments=n)


def cluster_acceleration(acc, mass, labels, rigid_mask) -> jnp.ndarray:
    """[C, d] the mean acceleration Σ m_i a_i / Σ m_i of each rigid particle's cluster (thesis
    eq. 13 over M_k), zero off clusters. acc [C, d], mass [C], labels [C], rigid_mask [C]."""
    c = acc.shape[0]
    seg = jnp.where(rigid_mask, labels, c).astype(jnp.int32)
    m = jnp.where(rigid_mask, mass, 0.0)
    m_k = _segsum(m, seg, c + 1)
    f_k = _segsum(m[:, None] * acc, seg, c + 1)
    a_k = f_k / jnp.where(m_k > 0, m_k, 1.0)[:, None]
    return jnp.where(rigid_mask[:, None], a_k[seg], 0.0)


def cluster_inertia(mass, r, seg, n, dim: int) -> jnp.ndarray:
    """Thesis eq. (17) (Baraff 1997): I_k = Σ m_i ((r_i·r_i) 1 − r_i ⊗ r_i); in 2D the scalar
    Σ m_i r_i·r_i. mass [C], r [C, d], seg [C] -> [n] (2D) or [n, 3, 3] (3D)."""
    r2 = jnp.sum(r * r, axis=-1)
    if dim == 2:
        return _segsum(mass * r2, seg, n)
    eye = _eye(3, r.dtype)
    per = mass[:, None, None] * (r2[:, None, None] * eye - r[:, :, None] * r[:, None, :])
    return _segsum(per, seg, n)


def cluster_frame(x, v, mass, force, labels, rigid_mask, dim: int) -> ClusterFrame:
    """Thesis eqs. (12)–(14) (Baraff 1997) per cluster k, with jax.ops.segment_sum:
    M_k = Σ m_i, X_k = Σ m_i x_i / M_k, P_k = Σ m_i v_i, F_k = Σ F_i, r_i = x_i − X_k,
    τ_k = Σ r_i × F_i, L_k = Σ m_i r_i × v_i. Shapes in ``ClusterFrame``. Labels are slot indices
    (as ``rigid_clusters`` gives); the slot a label names serves only as the origin of the sums."""
    c = x.shape[0]
    n = c + 1
    seg = jnp.where(rigid_mask, labels, c).astype(jnp.int32)
    m = jnp.where(rigid_mask, mass, 0.0)
    m_k = _segsum(m, seg, n)
    count = _segsum(rigid_mask.astype(jnp.int32), seg, n)
    m_safe = jnp.where(m_k > 0, m_k, 1.0)
    # sums relative to a reference point of each cluster (the slot named by its label), and L from
    # v − P/M: identical in exact arithmetic, but in float32 they keep the rounding of X (of the
    # size of the positions) from leaking into r and, through (Σ m r) × P, into L
    anchor = pad(x, 0.0)[seg]
    dx = jnp.where(rigid_mask[:, None], x - anchor, 0.0)
    com_rel = _segsum(m[:, None] * dx, seg, n) / m_safe[:, None]
    com = pad(x, 0.0) + com_rel
    r = jnp.where(rigid_mask[:, None], dx - com_rel[seg], 0.0)
    f = jnp.where(rigid_mask[:, None], force, 0.0)
    momentum = _segsum(m[:, None] * v, seg, n)
    v_rel = v - (momentum / m_safe[:, None])[seg]
    return ClusterFrame(
        seg=seg,
        mass=m_k,
        com=com,
        r=r,
        momentum=momentum,
        force=_segsum(f, seg, n),
        torque=_segsum(cross(r, f), seg, n),
        angular_momentum=_segsum(m.reshape((-1,) + (1,) * (dim - 2)) * cross(r, v_rel), seg, n),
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
    tr = _trace(inertia)
    point = point | (tr <= 0.0)
    eye = _eye(3, inertia.dtype)
    scale = jnp.where(point, 1.0, tr / 3.0)
    degenerate = _det(inertia) < INERTIA_MIN_RATIO * scale**3
    reg = jnp.where(degenerate, 1.0e-6 * scale, 0.0)
    i_safe = jnp.where(point[:, None, None], eye, inertia + reg[:, None, None] * eye)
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


def rotate(r: jnp.ndarray, rotation: jnp.ndarray) -> jnp.ndarray:
    """Rotate r [..., d] by the rotation vector θ = ω Δt ([...] in 2D, [..., 3] in 3D), exactly
    (Rodrigues: r + (sin θ/θ) θ×r + (2 sin²(θ/2)/θ²) θ×(θ×r)), NaN-safe at θ = 0."""
    if r.shape[-1] == 2:
        c, s = jnp.cos(rotation), jnp.sin(rotation)
        return jnp.stack([c * r[..., 0] - s * r[..., 1], s * r[..., 0] + c * r[..., 1]], axis=-1)
    t2 = jnp.sum(rotation * rotation, axis=-1)
    small = t2 < 1.0e-8
    t = jnp.sqrt(jnp.where(small, 1.0, t2))
    a = jnp.where(small, 1.0 - t2 / 6.0, jnp.sin(t) / t)
    b = jnp.where(small, 0.5 - t2 / 24.0, 2.0 * jnp.sin(0.5 * t) ** 2 / (t * t))
    wr = jnp.cross(rotation, r)
    return r + a[..., None] * wr + b[..., None] * jnp.cross(rotation, wr)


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


# ---------------------------------------------------------------------------------------------
# 8. stress divergence (eqs. 19–20)
# ---------------------------------------------------------------------------------------------


def stress_divergence_acceleration(state: State, rho, sigma, cfg: Config) -> jnp.ndarray:
    """Thesis eqs. (19)–(20), in the symmetric SPH form of a = ∇·σ/ρ (Monaghan 1992; Libersky &
    Petschek 1991): a_i = Σ_j m_j (σ_i/ρ_i² + σ_j/ρ_j²) ∇W̄_ij over the sand neighbors j of sand i.

    The pair force m_i a_ij is antisymmetric in i, j (∇W̄_ji = −∇W̄_ij), so Σ_i m_i a_i = 0 and
    momentum is conserved (the thesis's Solenthaler et al. 2007 elastic-force form was not used
    because it is not symmetric unless the volumes match). With σ = −pI this is the usual pressure
    acceleration −Σ_j m_j (p_i/ρ_i² + p_j/ρ_j²) ∇W̄_ij. rho [C], sigma [C, d, d] (tension
    positive) -> [C, d], zero on non-sand rows.
    """
    sand = state.kind == SAND
    rho_safe = jnp.where(sand & (rho > 0), rho, 1.0)
    s = jnp.where(sand[:, None, None], sigma / (rho_safe**2)[:, None, None], 0.0)
    m_sand = jnp.where(sand, state.mass, 0.0)
    own = (state.x, state.h, s)
    other = (pad(state.x, FAR), pad(state.h, 1.0), pad(m_sand, 0.0), pad(s, 0.0))

    def term(o, t):
        x_i, h_i, s_i = o
        x_j, h_j, m_j, s_j = t
        g = pair_geometry(x_i, x_j, h_i, h_j, cfg.dim, _uniform(cfg))
        grad = (m_j * g.f)[..., None] * g.x_ij
        return jnp.einsum("...ab,...b->...a", s_i + s_j, grad)

    acc = pair_sum(term, state.nbr, own, other, cfg.pair_loop)
    return jnp.where(sand[:, None], acc, 0.0)


class PressureTerms(NamedTuple):
    """``pressure_acceleration``'s outcome: acceleration [C, d] and confining pressure [C]."""

    acceleration: jnp.ndarray
    confining: jnp.ndarray


def pressure_acceleration(state: State, rho, p, cfg: Config) -> PressureTerms:
    """The isotropic part of eqs. (19)–(20) and the confining pressure of the yield test, in one
    pass over the sand neighbors j of each sand particle i:

        a_i = −Σ_j m_j (p_i/ρ_i² + p_j/ρ_j²) ∇W̄_ij        (σ = −pI in the symmetric form)
        p̄_i = Σ_j V_j p_j W̄_ij / Σ_j V_j W̄_ij           (j = i included; Shepard 1968)

    p̄ confines the yield test (eq. 10) and scales the friction (eq. 8). The summation density of
    the outer layer of a pile, within one support of the free surface, misses part of its
    neighborhood, and its Tait pressure clamps to zero; eq. (8) then gives it no friction and the
    yield test no strength, so that layer flows like a liquid and drains off the pile (the top of a
    20-particle-wide column sank 15 % in 2 s). The kernel average fills it with the pressure of the
    particles below it, about the overburden ρ g h/2 of one support; inside the pile it is the
    pressure, smoothed. rho, p [C] -> PressureTerms, zero on non-sand rows.
    """
    sand = state.kind == SAND
    rho_safe = jnp.where(sand & (rho > 0), rho, 1.0)
    p = jnp.where(sand, p, 0.0)
    q = p / rho_safe**2
    m_sand = jnp.where(sand, state.mass, 0.0)
    vol = m_sand / rho_safe
    h = jnp.where(sand, state.h, 1.0)
    own = (state.x, h, q)
    other = (
        pad(state.x, FAR),
        pad(state.h, 1.0),
        pad(m_sand, 0.0),
        pad(q, 0.0),
        pad(vol, 0.0),
        pad(p, 0.0),
    )

    def term(o, t):
        x_i, h_i, q_i = o
        x_j, h_j, m_j, q_j, vol_j, p_j = t
        g = pair_geometry(x_i, x_j, h_i, h_j, cfg.dim, _uniform(cfg))
        acc = -(m_j * (q_i + q_j) * g.f)[..., None] * g.x_ij
        return acc, vol_j * p_j * g.w, vol_j * g.w

    acc, num, den = pair_sum(term, state.nbr, own, other, cfg.pair_loop)
    self_w = vol * kernels.w(0.0, h, cfg.dim)
    den = den + self_w
    p_bar = (num + self_w * p) / jnp.where(den > 0, den, 1.0)
    return PressureTerms(
        acceleration=jnp.where(sand[:, None], acc, 0.0),
        confining=jnp.where(sand & (den > 0), p_bar, 0.0),
    )


# ---------------------------------------------------------------------------------------------
# 8b. sand–water coupling
# ---------------------------------------------------------------------------------------------


def water_force_on_sand(state: State, rho, p, params: Params, cfg: Config) -> jnp.ndarray:
    """The reaction on sand of the pair forces ``fluid.water_acceleration`` applies to water from
    its sand neighbors, so that the sand–water interface conserves momentum (Newton's third law).

    ``fluid.water_acceleration`` sums ``fluid.pair_acceleration`` over *all* neighbors of a water
    particle, sand included: the pressure force (thesis eq. 4), eq. (5) viscosity, Monaghan's
    artificial viscosity and Becker–Teschner cohesion. Each of these pair terms obeys
    m_i a_ij = −m_j a_ji, so the force on sand particle i from water neighbor j is m_i a_ij, the
    same ``fluid.pair_acceleration`` with i the sand particle. This sums it over the water
    neighbors of each sand particle: the neighbor side carries zero mass on every non-water slot
    (every pair term is proportional to m_j), so sand–sand pairs add nothing (they are the stress
    divergence's business). rho, p [C] are the densities and pressures of this step (water's Tait
    pressure on water rows, sand's on sand rows). Returns the force in N, [C, d], zero on non-sand
    rows.
    """
    sand = state.kind == SAND
    water = state.kind == WATER
    rho_safe = jnp.where(state.alive & (rho > 0), rho, 1.0)
    own = fluid.pair_side(state, rho_safe, p, cfg, padded=False)
    other = fluid.pair_side(
        state._replace(mass=jnp.where(water, state.mass, 0.0)), rho_safe, p, cfg, padded=True
    )
    acc = pair_sum(
        lambda o, t: fluid.pair_acceleration(o, t, params, cfg),
        state.nbr,
        own,
        other,
        cfg.pair_loop,
    )
    return jnp.where(sand[:, None], state.mass[:, None] * acc, 0.0)


# ---------------------------------------------------------------------------------------------
# 9. Coulomb friction against the walls
# ---------------------------------------------------------------------------------------------


def floor_friction(x, v, wall_acc, dt, friction, cfg: Config) -> jnp.ndarray:
    """Coulomb friction of sand against the box faces (Zhu & Bridson 2005's boundary friction).

    For each face (cfg.lower / cfg.upper of every axis, inward normal n) and each particle within
    WALL_CONTACT · Δx of it, the normal impulse per unit mass this step is
        j_n = Δt · max(a_wall·n, 0) + max(−v·n, 0) · [x + Δt v crosses the face],
    the push of the wall images' pressure (``boundary.image_pressure_acceleration``) plus the
    approach velocity the wall will remove from a particle that would cross it. The tangential
    velocity v_t = v − (v·n) n is reduced by min(|v_t|, μ j_n) along −v_t/|v_t| (μ = ``friction``,
    traced, e.g. tan φ): kinetic friction μ N while sliding, and static friction that stops but
    never reverses the motion, so sand at rest on a floor stays at rest. Faces are applied one
    after another (edges, corners).
    x, v (the velocity after all other accelerations), wall_acc [C, d] -> Δv [C, d].
    """
    lo = jnp.asarray(cfg.lower, x.dtype)
    hi = jnp.asarray(cfg.upper, x.dtype)
    reach = WALL_CONTACT * cfg.spacing
    out = v
    for a in range(cfg.dim):
        for sign, face in ((1.0, lo[a]), (-1.0, hi[a])):
            dist = sign * (x[:, a] - face)
            vn = sign * out[:, a]
            crossing = dist + dt * vn < 0.0
            jn = dt * jnp.maximum(sign * wall_acc[:, a], 0.0)
            jn = jn + jnp.where(crossing, jnp.maximum(-vn, 0.0), 0.0)
            jn = jnp.where(dist < reach, jn, 0.0)
            vt = out.at[:, a].set(0.0)
            speed, moving = _safe_norm(jnp.sum(vt * vt, axis=-1))
            cut = jnp.minimum(speed, friction * jn)
            factor = jnp.where(moving, cut / jnp.where(moving, speed, 1.0), 0.0)
            out = out - factor[:, None] * vt
    return out - v


# ---------------------------------------------------------------------------------------------
# 10. the sand stage
# ---------------------------------------------------------------------------------------------


class SandUpdate(NamedTuple):
    """The sand stage's outcome for one step (sand rows; every other row is passed through).

    x             [C, d]  positions at the end of the step: x + Δt v for flowing sand, the exact
                          rigid-body motion for rigid clusters (do not integrate sand again)
    v             [C, d]  velocities at the end of the step
    acceleration  [C, d]  a_i of flowing sand: stress divergence + walls + friction + force_other/m
    rigid_weight  [C]     1 rigid / 0 flowing (a sigmoid value with Config.smooth_yield)
    labels        [C]     cluster labels (C off clusters)
    pressure      [C]     sand pressure (eq. 7)
    """

    x: jnp.ndarray
    v: jnp.ndarray
    acceleration: jnp.ndarray
    rigid_weight: jnp.ndarray
    labels: jnp.ndarray
    pressure: jnp.ndarray


class SandDiagnostics(NamedTuple):
    """n_rigid (rigid sand particles), n_clusters, cluster_rounds (while_loop rounds), n_sand."""

    n_rigid: jnp.ndarray
    n_clusters: jnp.ndarray
    cluster_rounds: jnp.ndarray
    n_sand: jnp.ndarray


def sand_stage(state: State, rho, force_other, params: Params, cfg: Config, dt=None, images=None):
    """One step of the sand (thesis fig. 3.3, MODEL.md §3.3): stresses, yield, clusters, motion.

    rho [C]: densities of this step (``fluid.density_summation``).
    force_other [C, d]: every force on the particles in N that is not sand–sand stress or the
    walls' pressure: gravity m g, damping, the sand–water coupling ``water_force_on_sand``, ...
    (only sand rows are read).
    dt: the step (default cfg.dt). images: the wall images (default ``fluid.wall_images``).

      1. p (eq. 7) and, in one pass (``pressure_acceleration``), the pressure acceleration a_p
         (eqs. 19–20 with σ = −pI) and the confining pressure p̄; a_p += the walls' pressure and
         force_other/m; the intermediate velocity v* = v + Δt a_p (the thesis: the pressure
         makes "the intermediate velocity field nearly incompressible"; Zhu & Bridson test after
         the pressure projection);
      2. ∇v*, D* (eq. 9), σ_r = ρ D* Δx²/Δt (eq. 12), the margin (eqs. 10–11) of −p̄I + σ_r,
         rigid weight w (hard, or the sigmoid of Config.smooth_yield). At rest under gravity the
         pressure balances the weight, D* = 0 and the particle is rigid; where the pressure cannot
         hold the sand (a free face, a slope) v* shears and the test compares the stress that
         would stop it with the strength; then clusters of the rigid particles, and the static
         test ``sliding_margin`` of each rigid particle away from the walls against what its
         cluster does (the margin is the smaller of the two): a slope steeper than φ yields even
         where it would slide as a whole. Particles it releases leave their clusters (the labels
         are not propagated again; a cluster it splits moves as one body for this step);
      3. frictional flow: a_f = ∇·((1 − w) σ_f(D*, p̄))/ρ (eqs. 8, 19–20); rigid particles carry
         only the isotropic pressure, so the forces inside a cluster are central and cancel in
         its force and torque; a = a_p + a_f; Coulomb wall friction (μ = tan φ) on the predicted
         velocity v + Δt a, turned into an acceleration;
      4. flowing: v ← v + Δt a, x ← x + Δt v; rigid (w > 0.5, stop_gradient): clusters, and
         ``rigid_body_motion`` with the total force F_i = m_i a_i on each member. With smooth_yield
         a member's result is blended, v = v_flow + w (v_rigid − v_flow) (likewise x). The blend
         jumps by (v_rigid − v_flow)/2 where w crosses 0.5 (membership is a discrete decision), so
         a finite-difference check of a rollout needs steps small enough not to cross it.

    In the hard mode and away from walls, total momentum of the sand is conserved up to
    Δt Σ force_other. Returns (SandUpdate, SandDiagnostics).
    """
    dt = cfg.dt if dt is None else dt
    dim = cfg.dim
    sand = state.kind == SAND
    phi, coh = params.friction_angle, params.cohesion

    p = jnp.where(sand, sand_pressure(rho, params, cfg), 0.0)
    rho_s = jnp.where(sand & (rho > 0), rho, params.sand_density)
    m_safe = jnp.where(sand & (state.mass > 0), state.mass, 1.0)
    pt = pressure_acceleration(state, rho_s, p, cfg)
    images = fluid.wall_images(state, cfg) if images is None else images
    a_wall = image_pressure_acceleration(
        state.x,
        fluid.safe_support(state),
        rho_s,
        p,
        jnp.where(sand, state.mass, 0.0),
        state.nbr,
        images,
        cfg,
        params.gravity,
    )
    a_wall = jnp.where(sand[:, None], a_wall, 0.0)
    a_p = pt.acceleration + a_wall + jnp.where(sand[:, None], force_other / m_safe[:, None], 0.0)
    v_star = state.v + dt * a_p

    d_rate = strain_rate(velocity_gradient(state._replace(v=v_star), rho_s, cfg))
    sigma_r = rigid_stress(d_rate, rho_s, cfg.spacing, dt)
    margin = mohr_coulomb_margin(trial_stress(pt.confining, sigma_r), phi, coh)
    w = jnp.where(sand, rigid_weight(margin, params.yield_temperature, cfg.smooth_yield), 0.0)
    rigid = sand & jax.lax.stop_gradient(w > 0.5)
    clusters = rigid_clusters(state, rigid, cfg)

    # the static test of the rigid particles, relative to their cluster's motion
    a_held = a_p + floor_friction(state.x, v_star, a_wall, dt, jnp.tan(phi), cfg) / dt
    a_rel = a_held - cluster_acceleration(a_held, state.mass, clusters.labels, rigid)
    slide = sliding_margin(a_rel, pt.acceleration + a_wall, rho_s, cfg.spacing, phi, coh)
    away = jnp.all(a_wall == 0.0, axis=-1)  # against a wall its friction and eq. (10) decide
    margin = jnp.where(rigid & away, jnp.minimum(margin, slide), margin)
    w = jnp.where(sand, rigid_weight(margin, params.yield_temperature, cfg.smooth_yield), 0.0)
    rigid = sand & jax.lax.stop_gradient(w > 0.5)
    labels = jnp.where(rigid, clusters.labels, state.x.shape[0])

    sigma_f = (1.0 - w)[:, None, None] * frictional_stress(d_rate, pt.confining, phi, dim)
    acc = a_p + stress_divergence_acceleration(state, rho_s, sigma_f, cfg)
    dv_fric = floor_friction(state.x, state.v + dt * acc, a_wall, dt, jnp.tan(phi), cfg)
    acc = jnp.where(sand[:, None], acc + dv_fric / dt, 0.0)

    v_flow = state.v + dt * acc
    x_flow = state.x + dt * v_flow
    body = rigid_body_motion(
        state.x, state.v, state.mass, state.mass[:, None] * acc, labels, rigid, dt, dim
    )
    wr = jnp.where(rigid, w, 0.0)[:, None]
    v_new = v_flow + wr * (body.v - v_flow)
    x_new = x_flow + wr * (body.x - x_flow)
    upd = SandUpdate(
        x=jnp.where(sand[:, None], x_new, state.x),
        v=jnp.where(sand[:, None], v_new, state.v),
        acceleration=acc,
        rigid_weight=w,
        labels=labels,
        pressure=p,
    )
    members = _segsum(rigid.astype(jnp.int32), labels, state.x.shape[0] + 1)[:-1]
    diag = SandDiagnostics(
        n_rigid=jnp.sum(rigid).astype(jnp.int32),
        n_clusters=jnp.sum(members > 0).astype(jnp.int32),
        cluster_rounds=clusters.rounds,
        n_sand=jnp.sum(sand).astype(jnp.int32),
    )
    return upd, diag


sand_stage_jit = jax.jit(sand_stage, static_argnames=("cfg",))
