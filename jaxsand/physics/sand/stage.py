"""The sand stage (thesis section 3.3, MODEL.md §3.3): stresses, yield test and rigid clusters.

After Zhu & Bridson 2005 ("Animating sand as a fluid"), moved onto SPH particles as in the thesis:
every sand particle is either *flowing* (it yields; the frictional stress of eq. 8 acts on it) or
*rigid* (the stress that would stop its deformation within one step is admissible, eqs. 10–12).
Rigid particles that touch form clusters that move as rigid bodies (eqs. 12–18); the motion
itself is the integrate stage's (``jaxsand.physics.motion``). The constitutive law is in
``law``, the clusters in ``clusters``, their motion in ``rigid``; the departures from a literal
reading of MODEL.md are listed, with the measurements behind them, in docs/model_notes.md.

Shapes: C slots, K neighbor slots, d = cfg.dim. Only sand particles (kind == 2) take part, and
only their sand neighbors count (the water's share enters through ``jaxsand.physics.coupling``);
non-sand rows of every output are zero. The friction angle φ (radians) and the cohesion c (Pa)
come in as traced arrays. Discrete decisions (the yield switch, cluster membership, the
correction fallback) are made on stop_gradient'ed or boolean values; where a fit needs a gradient
through the switch, SandConfig.smooth_yield turns it into a sigmoid (``law.rigid_weight``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ...backends import PassInputs, PassLists, Term
from ...boundary.friction import floor_friction
from ...boundary.images import Images
from ...core.context import Context, stage
from ...core.diagnostics import LAST, MAX, OR, new_flag, set_if
from ...core.formula import formula
from ...core.params import Config, Params
from ...core.state import SAND, State
from ...core.sweep import if_present
from ...sph.kernels import w as kernel_w
from ...sph.operators import corrected_gradient, symmetric_divergence
from ...sph.pairs import pair_pass
from .. import water
from ..water import pressure_acceleration
from . import elastoplastic
from .clusters import rigid_clusters
from .law import (
    frictional_stress,
    mohr_coulomb_margin,
    rigid_stress,
    rigid_weight,
    sand_pressure,
    sliding_margin,
    strain_rate,
    trial_stress,
)
from .rigid import cluster_acceleration, segment_sum


def velocity_gradient(state: State, nbr, rho: jnp.ndarray, cfg: Config) -> jnp.ndarray:
    """Thesis eq. (9) form (Solenthaler et al. 2007), with the kernel-gradient correction:
    ∇v_i = (Σ_j V_j (v_j − v_i) ⊗ ∇W̄_ij) L_i (``operators.corrected_gradient``), V_j = m_j/ρ_j,
    over the sand neighbors j of sand particles i. rho [C] -> [C, d, d], zero off sand."""
    sand = state.kind == SAND
    vol = jnp.where(sand, state.mass / jnp.where(sand & (rho > 0), rho, 1.0), 0.0)
    grad_v = corrected_gradient(state.x, state.v, state.h, vol, nbr, cfg, rows=sand)
    return jnp.where(sand[:, None, None], grad_v, 0.0)


def stress_divergence_acceleration(state: State, nbr, rho, sigma, cfg: Config) -> jnp.ndarray:
    """Thesis eqs. (19)–(20), in the symmetric SPH form of a = ∇·σ/ρ (Monaghan 1992; Libersky &
    Petschek 1991): a_i = Σ_j m_j (σ_i/ρ_i² + σ_j/ρ_j²) ∇W̄_ij over the sand neighbors j of sand
    i (``operators.symmetric_divergence``). The pair force m_i a_ij is antisymmetric in i, j, so
    momentum is conserved (the thesis's Solenthaler et al. 2007 elastic-force form is not
    symmetric unless the volumes match). rho [C], sigma [C, d, d] (tension positive) -> [C, d]."""
    sand = state.kind == SAND
    rho_safe = jnp.where(sand & (rho > 0), rho, 1.0)
    s = jnp.where(sand[:, None, None], sigma / (rho_safe**2)[:, None, None], 0.0)
    m_sand = jnp.where(sand, state.mass, 0.0)
    acc = symmetric_divergence(state.x, state.h, s, m_sand, nbr, cfg, rows=sand)
    return jnp.where(sand[:, None], acc, 0.0)


@formula
def shepard_weight(vol_j, w):
    """V_j W̄_ij: the weight of neighbor j in a Shepard (1968) kernel average."""
    return vol_j * w


class ConfiningSide(NamedTuple):
    """Per-particle scalars of ``pressure_term``, [C] each (zero off sand): mass, q = p/ρ²,
    vol = m/ρ and the pressure p."""

    mass: jnp.ndarray
    q: jnp.ndarray
    vol: jnp.ndarray
    p: jnp.ndarray


@formula
def pressure_term(i, j, x0, x1, x2, r2, w, f, hbar, side, coef):
    """``pressure_terms``'s pair: the pressure force (``water.pressure_acceleration``)
    times x_ij (three components), and the Shepard numerator and weight of the confining
    pressure (``shepard_weight``)."""
    c = pressure_acceleration(f, side.q[i], side.q[j], side.mass[j])
    weight = shepard_weight(side.vol[j], w)
    return c * x0, c * x1, c * x2, weight * side.p[j], weight


pressure_pass = pair_pass(Term("neighbors", pressure_term, width=5))


class PressureTerms(NamedTuple):
    """``pressure_terms``'s outcome: acceleration [C, d] and confining pressure [C]."""

    acceleration: jnp.ndarray
    confining: jnp.ndarray


def pressure_terms(state: State, nbr, rho, p, cfg: Config) -> PressureTerms:
    """The isotropic part of eqs. (19)–(20) and the confining pressure of the yield test, in one
    pass over the sand neighbors j of each sand particle i:

        a_i = −Σ_j m_j (p_i/ρ_i² + p_j/ρ_j²) ∇W̄_ij        (``water.pressure_acceleration``)
        p̄_i = Σ_j V_j p_j W̄_ij / Σ_j V_j W̄_ij           (j = i included; ``shepard_weight``)

    p̄ confines the yield test (eq. 10) and scales the friction (eq. 8): the summation density of
    the outer layer of a pile is deficient and its Tait pressure clamps to zero, which would leave
    that layer without friction or strength (docs/model_notes.md). rho, p [C] -> PressureTerms."""
    sand = state.kind == SAND
    rho_safe = jnp.where(sand & (rho > 0), rho, 1.0)
    p = jnp.where(sand, p, 0.0)
    q = p / rho_safe**2
    m_sand = jnp.where(sand, state.mass, 0.0)
    vol = m_sand / rho_safe
    h = jnp.where(sand, state.h, 1.0)
    inputs = PassInputs(state.x, None, h, ConfiningSide(m_sand, q, vol, p), ())
    cols = pressure_pass(inputs, PassLists(nbr, rows=sand), cfg)
    acc, num, den = cols[:, : cfg.dim], cols[:, 3], cols[:, 4]
    self_w = shepard_weight(vol, kernel_w(0.0, h, cfg.dim))
    den = den + self_w
    p_bar = (num + self_w * p) / jnp.where(den > 0, den, 1.0)
    return PressureTerms(
        acceleration=jnp.where(sand[:, None], acc, 0.0),
        confining=jnp.where(sand & (den > 0), p_bar, 0.0),
    )


class SandForces(NamedTuple):
    """The sand stage's outcome for one step (zero / false / C off sand).

    acceleration  [C, d]  a_i of every sand particle: pressure, frictional stress divergence, the
                          walls' pressure and friction, and the accelerations it was given
    rigid_weight  [C]     1 rigid / 0 flowing (a sigmoid value with SandConfig.smooth_yield)
    rigid         [C]     bool, the particles that move with their cluster (weight > 0.5)
    labels        [C]     cluster labels of the rigid particles (C elsewhere)
    pressure      [C]     sand pressure (eq. 7)
    """

    acceleration: jnp.ndarray
    rigid_weight: jnp.ndarray
    rigid: jnp.ndarray
    labels: jnp.ndarray
    pressure: jnp.ndarray


class SandReport(NamedTuple):
    """The sand stage's diagnostics: flags; n_rigid (rigid sand particles), n_clusters,
    cluster_rounds (while_loop rounds of the cluster search), n_sand; the counts are those of the
    last step."""

    flags: jnp.ndarray
    n_rigid: jnp.ndarray
    n_clusters: jnp.ndarray
    cluster_rounds: jnp.ndarray
    n_sand: jnp.ndarray

    REDUCE = {"flags": OR, "n_rigid": LAST, "n_clusters": LAST, "cluster_rounds": MAX,
              "n_sand": LAST}  # fmt: skip


SAND_LEFT_OUT = new_flag(
    "sand left out",
    lambda diag, cfg: (
        "the state holds sand but its Config was built without the sand stage "
        "(Config.sand.enabled = False, as load_scene sets for scenes without sand bodies); "
        "build the Config with sand={'enabled': True}"
    ),
)


def no_sand(state: State) -> tuple[SandForces, SandReport]:
    """The outcome of the stage for a state without sand."""
    c = state.capacity
    zero = jnp.int32(0)
    forces = SandForces(
        acceleration=jnp.zeros_like(state.x),
        rigid_weight=jnp.zeros_like(state.mass),
        rigid=jnp.zeros(c, bool),
        labels=jnp.full(c, c, jnp.int32),
        pressure=jnp.zeros_like(state.mass),
    )
    return forces, SandReport(zero, zero, zero, zero, zero)


def sand_forces(state: State, nbr, images: Images, rho, a_other, params: Params, cfg: Config):
    """One step of the sand's stresses (thesis fig. 3.3, MODEL.md §3.3).

    nbr [C, K]; images: the wall images; rho [C]: densities of this step; a_other [C, d]: every
    acceleration of the particles that is not sand–sand stress or the walls' pressure (gravity,
    damping, the sand–water coupling; only sand rows are read).

      1. p (eq. 7) and, in one pass (``pressure_terms``), the pressure acceleration a_p and
         the confining pressure p̄; a_p += the walls' pressure and a_other; the intermediate
         velocity v* = v + Δt a_p (the thesis: the pressure makes "the intermediate velocity field
         nearly incompressible"; Zhu & Bridson test after the pressure projection);
      2. ∇v*, D* (eq. 9), σ_r = ρ D* Δx²/Δt (eq. 12), the margin (eqs. 10–11) of −p̄I + σ_r, the
         rigid weight w; clusters of the rigid particles, and the static test ``sliding_margin``
         of each rigid particle away from the walls against what its cluster does (the margin is
         the smaller of the two). Particles it releases leave their clusters (the labels are not
         propagated again; a cluster it splits moves as one body for this step);
      3. frictional flow: a_f = ∇·((1 − w) σ_f(D*, p̄))/ρ (eqs. 8, 19–20); rigid particles carry
         only the isotropic pressure, so the forces inside a cluster are central and cancel in
         its force and torque; a = a_p + a_f; Coulomb wall friction (μ = tan φ) on the predicted
         velocity v + Δt a, turned into an acceleration.

    Returns (SandForces, SandReport).
    """
    dt = cfg.dt
    sand = state.kind == SAND
    phi, coh = params.sand.friction_angle, params.sand.cohesion
    temperature, smooth = params.sand.yield_temperature, cfg.sand.smooth_yield

    p = jnp.where(sand, sand_pressure(rho, params, cfg), 0.0)
    rho_s = jnp.where(sand & (rho > 0), rho, params.sand.density)
    pt = pressure_terms(state, nbr, rho_s, p, cfg)
    m_sand = jnp.where(sand, state.mass, 0.0)
    a_wall = water.image_pressure_acceleration(state, nbr, images, rho_s, p, m_sand, params, cfg)
    a_wall = jnp.where(sand[:, None], a_wall, 0.0)
    a_p = pt.acceleration + a_wall + jnp.where(sand[:, None], a_other, 0.0)
    v_star = state.v + dt * a_p

    d_rate = strain_rate(velocity_gradient(state._replace(v=v_star), nbr, rho_s, cfg))
    sigma_r = rigid_stress(d_rate, rho_s, cfg.spacing, dt)
    margin = mohr_coulomb_margin(trial_stress(pt.confining, sigma_r), phi, coh)
    w = jnp.where(sand, rigid_weight(margin, temperature, smooth), 0.0)
    rigid = sand & jax.lax.stop_gradient(w > 0.5)
    clusters = rigid_clusters(state, nbr, rigid, cfg)

    # the static test of the rigid particles, relative to their cluster's motion
    a_held = a_p + floor_friction(state.x, v_star, a_wall, dt, jnp.tan(phi), cfg) / dt
    a_rel = a_held - cluster_acceleration(a_held, state.mass, clusters.labels, rigid)
    slide = sliding_margin(a_rel, pt.acceleration + a_wall, rho_s, cfg.spacing, phi, coh)
    away = jnp.all(a_wall == 0.0, axis=-1)  # against a wall its friction and eq. (10) decide
    margin = jnp.where(rigid & away, jnp.minimum(margin, slide), margin)
    w = jnp.where(sand, rigid_weight(margin, temperature, smooth), 0.0)
    rigid = sand & jax.lax.stop_gradient(w > 0.5)
    labels = jnp.where(rigid, clusters.labels, state.capacity)

    sigma_f = (1.0 - w)[:, None, None] * frictional_stress(d_rate, pt.confining, phi, cfg.dim)
    acc = a_p + stress_divergence_acceleration(state, nbr, rho_s, sigma_f, cfg)
    dv_fric = floor_friction(state.x, state.v + dt * acc, a_wall, dt, jnp.tan(phi), cfg)
    acc = jnp.where(sand[:, None], acc + dv_fric / dt, 0.0)

    members = segment_sum(rigid.astype(jnp.int32), labels, state.capacity + 1)[:-1]
    report = SandReport(
        flags=jnp.int32(0),
        n_rigid=jnp.sum(rigid).astype(jnp.int32),
        n_clusters=jnp.sum(members > 0).astype(jnp.int32),
        cluster_rounds=clusters.rounds,
        n_sand=jnp.sum(sand).astype(jnp.int32),
    )
    return SandForces(acc, w, rigid, labels, p), report


def plastic_stage(ctx: Context):
    """The elastoplastic law (``elastoplastic.elastoplastic_forces``, wet where ctx.pore is set
    by the porous stage): the sand rows of ctx.acc and the sand's stress in ctx.state; skipped
    without sand."""
    s = ctx.state
    sand = s.kind == SAND
    forces, report = if_present(
        jnp.any(sand),
        lambda: elastoplastic.elastoplastic_forces(
            s, ctx.nbrs.nbr, ctx.images, ctx.acc, ctx.params, ctx.cfg, ctx.pore
        ),
        lambda: elastoplastic.no_plastic(s),
        ctx.cfg,
    )
    acc = jnp.where(sand[:, None], forces.acceleration, ctx.acc)
    return ctx._replace(state=s._replace(stress=forces.stress), acc=acc), report


@stage("sand")
def stage_fn(ctx: Context):
    """The sand's stresses under SandConfig.model: the elastoplastic law (``plastic_stage``), or
    the thesis's switch and clusters, ``sand_forces`` on the sand rows of ctx.acc (which then
    hold the sand's whole acceleration) and ctx.rigid for the integrate stage; skipped without
    sand, left out of the compiled step under SandConfig.enabled = False (a flag if sand
    appears anyway)."""
    s, cfg = ctx.state, ctx.cfg
    sand = s.kind == SAND
    if not cfg.sand.enabled:
        plastic = cfg.sand.model == "elastoplastic"
        report = (elastoplastic.no_plastic(s) if plastic else no_sand(s))[1]
        return ctx, report._replace(flags=set_if(jnp.any(sand), SAND_LEFT_OUT))
    if cfg.sand.model == "elastoplastic":
        return plastic_stage(ctx)
    forces, report = if_present(
        jnp.any(sand),
        lambda: sand_forces(s, ctx.nbrs.nbr, ctx.images, s.rho, ctx.acc, ctx.params, cfg),
        lambda: no_sand(s),
        cfg,
    )
    acc = jnp.where(sand[:, None], forces.acceleration, ctx.acc)
    rigid = (forces.rigid_weight, forces.rigid, forces.labels)
    return ctx._replace(acc=acc, rigid=rigid), report
