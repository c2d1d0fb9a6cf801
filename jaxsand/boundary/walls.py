"""The walls' share of the forces: image pressure, wall viscosity, and the last-resort clamp.

An image carries its particle's pressure continued hydrostatically to where it sits
(``image_pressure``, the wall pressure of Adami et al. 2012), so that a resting column is in
equilibrium right down to the floor and the first layer of particles sits half a spacing from it.
Without gravity the mirrored system is the material doubled, and the images' pressure forces are
the exact gradient of its Tait energy: the walls conserve energy.

Wall viscosity treats the wall side as fixed layers of material at rest, summed in closed form
(``kernels.wall_tables``): Monaghan's artificial viscosity towards every face, and its no-slip
drag along the floor and the ceiling only (the faces normal to the vertical axis, along which
gravity acts). Along the floor that drag is the bed's resistance to a thin sheet of water, which
slows a dam-break front; along a side wall it would be numerical (water's own boundary layer,
√(νt) < 1 mm, is far thinner than a particle), and it held a collapsing column up at the back
wall (docs/model_notes.md, "Walls"). A particle that would still cross a face is put back on it
and loses its outward normal velocity (``enforce_walls``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..core.context import Context, stage
from ..core.diagnostics import LAST, MAX, OR, new_flag, set_if
from ..core.formula import F, floor_index, formula, maximum, minimum
from ..core.params import Config
from ..sph import kernels
from ..sph.timestep import CFL_NUMBER


@formula
def image_pressure(p_j, rho_j, z_j, z_image, gravity):
    """Adami et al. 2012's wall pressure for an image: the pressure p_j of its particle continued
    hydrostatically from height z_j to the image's height z', max(p_j + ρ_j g (z_j − z'), 0)."""
    return maximum(p_j + rho_j * gravity * (z_j - z_image), F(0.0))


class WallGeometry(NamedTuple):
    """The box and the wall-viscosity tables, as the wall terms read them.

    lower, upper  [d] the faces
    q0, dq        [] the first point and the step of the tables' uniform grid of q = d/h
    vn, vt        [n] ``kernels.wall_tables``
    """

    lower: jnp.ndarray
    upper: jnp.ndarray
    q0: jnp.ndarray
    dq: jnp.ndarray
    vn: jnp.ndarray
    vt: jnp.ndarray


def wall_geometry(cfg: Config) -> WallGeometry:
    """The WallGeometry of a Config (float32 arrays)."""
    qs, vn, vt = kernels.wall_tables(cfg.dim, round(cfg.spacing / cfg.support, 6))

    def f32(a):
        return jnp.asarray(a, jnp.float32)

    return WallGeometry(
        f32(cfg.lower), f32(cfg.upper), f32(qs[0]), f32(qs[1] - qs[0]), f32(vn), f32(vt)
    )


@formula
def wall_table(q, walls):
    """(vn(q), vt(q)) of ``kernels.wall_tables``, interpolated linearly on its uniform grid and
    held at the end values beyond it."""
    n = walls.vn.shape[0]
    t = minimum(maximum((q - walls.q0) / walls.dq, F(0.0)), F(n - 1))
    k = minimum(floor_index(t), n - 2)
    frac = t - F(k)
    vn = walls.vn[k] + frac * (walls.vn[k + 1] - walls.vn[k])
    vt = walls.vt[k] + frac * (walls.vt[k + 1] - walls.vt[k])
    return vn, vt


@formula
def wall_viscosity_factor(rho_i, h_i, rho0, alpha, sound_speed):
    """α c0 (ρ0/ρ̄)/(2 h_i) with ρ̄ = (ρ_i + ρ0)/2: the scale of the walls' artificial viscosity."""
    return alpha * sound_speed * rho0 / ((rho_i + rho0) * h_i)


@formula
def wall_viscous_acceleration(v_a, vn_lo, vn_hi, vt_along, factor):
    """Monaghan's artificial viscosity between a particle and the walls' layers (at rest), summed
    in closed form, on one axis a: a_a = −factor · (vn(d_lo/h) min(v_a, 0) + vn(d_hi/h) max(v_a, 0)
    + vt_along v_a); the normal part acts only towards a face, vt_along (the tables' vt of the
    floor and the ceiling, for a horizontal axis a) is a no-slip drag."""
    normal = minimum(v_a, F(0.0)) * vn_lo + maximum(v_a, F(0.0)) * vn_hi
    return -factor * (normal + vt_along * v_a)


@formula
def wall_viscosity_term(i, a, x, v, side, coef, walls):
    """The walls' viscosity on axis a of particle i (``wall_viscous_acceleration``); side: h, rho
    of the particles; coef: rho0, artificial_viscosity, sound_speed."""
    h = side.h[i]
    factor = wall_viscosity_factor(
        side.rho[i], h, coef.rho0, coef.artificial_viscosity, coef.sound_speed
    )
    vn_lo = vn_hi = along = F(0.0) * h
    up = walls.lower.shape[0] - 1  # the vertical axis
    for b in range(walls.lower.shape[0]):
        vn_l, vt_l = wall_table((x[i, b] - walls.lower[b]) / h, walls)
        vn_u, vt_u = wall_table((walls.upper[b] - x[i, b]) / h, walls)
        if b == a:
            vn_lo, vn_hi = vn_l, vn_u
        elif b == up:
            along = along + (vt_l + vt_u)
    return wall_viscous_acceleration(v[i, a], vn_lo, vn_hi, along, factor)


def enforce_walls(x: jnp.ndarray, v: jnp.ndarray, cfg: Config):
    """Put particles that crossed a face back on it and remove their outward velocity.

    x, v [C, d] -> (x, v). A last resort: the images' pressure keeps particles away in normal flow.
    """
    lo = jnp.asarray(cfg.lower, x.dtype)
    hi = jnp.asarray(cfg.upper, x.dtype)
    below, above = x < lo, x > hi
    v = jnp.where(below, jnp.maximum(v, 0.0), jnp.where(above, jnp.minimum(v, 0.0), v))
    return jnp.clip(x, lo, hi), v


class HealthReport(NamedTuple):
    """The boundaries stage's diagnostics, the health of the state at the end of a step: flags;
    max_speed [m/s]; kinetic_energy Σ ½ m v² [J] (of the last step)."""

    flags: jnp.ndarray
    max_speed: jnp.ndarray
    kinetic_energy: jnp.ndarray

    REDUCE = {"flags": OR, "max_speed": MAX, "kinetic_energy": LAST}


NOT_FINITE = new_flag(
    "not finite",
    lambda diag, cfg: (
        "a particle position or velocity became NaN or infinite: the time step is too large "
        f"for the forces (dt = {cfg.dt:g} s); lower [time] dt, or raise [water] "
        "artificial_viscosity"
    ),
)
UNSTABLE_DT = new_flag(
    "unstable dt",
    lambda diag, cfg: (
        f"the flow reached {float(np.max(np.asarray(diag['boundaries'].max_speed))):.3g} m/s, "
        f"beyond what dt = {cfg.dt:g} s resolves (CFL); lower [time] dt or raise [water] "
        "speed_of_sound"
    ),
)


@stage("boundaries")
def boundaries_stage(ctx: Context):
    """Particles back inside the box (``enforce_walls``), free slots at rest at the origin, and
    the health of the result: NaN, and the CFL condition at the speed reached."""
    s, cfg = ctx.state, ctx.cfg
    x, v = enforce_walls(s.x, s.v, cfg)
    alive = s.alive[:, None]
    x, v = jnp.where(alive, x, 0.0), jnp.where(alive, v, 0.0)
    speed2 = jnp.sum(v * v, axis=-1)
    max_speed = jnp.sqrt(jax.lax.stop_gradient(jnp.max(speed2)))  # a health figure, not a loss
    finite = jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(v))
    unstable = cfg.dt * (ctx.params.sound_speed + max_speed) > CFL_NUMBER * 1.5 * cfg.spacing
    report = HealthReport(
        flags=set_if(~finite, NOT_FINITE) | set_if(unstable, UNSTABLE_DT),
        max_speed=max_speed,
        kinetic_energy=0.5 * jnp.sum(s.mass * speed2),
    )
    return ctx._replace(state=s._replace(x=x, v=v)), report
