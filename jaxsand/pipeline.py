"""One time step as the stages of thesis fig. 3.9, over a small context record.

Each stage is a function ``stage(ctx) -> (ctx, report or None)`` in the module of its physics
(``jaxsand.core.context``); its report is filed under the stage's name in the step's diagnostics.
The forces on sand (water's reaction, gravity, damping) are summed before the sand stage, because
its yield test weighs every force a particle feels; the integrate stage moves particles, and
the colliders and boundaries stages only put back those that went into a solid.
Porous flow (thesis 3.4–3.5) runs after the neighbors; stages of later sections (adaptive
sampling after integration) slot into ``STAGES``.
"""

from __future__ import annotations

from .backends import resolve
from .boundary.colliders import colliders_stage
from .boundary.walls import boundaries_stage
from .core.context import Context
from .core.diagnostics import Diagnostics
from .core.params import Config, Params
from .core.state import State
from .physics import coupling, motion, porous, water
from .physics.sand import stage as sand
from .sph.neighbors import NeighborList, neighbors_stage

STAGES = (
    neighbors_stage,  # neighbor lists (Verlet skin)
    porous.porous_stage,  # absorption, diffusion, emission (eqs. 21-30); under PorousConfig.enabled
    water.densities_stage,  # wall images, eq. (6), eq. (7)
    water.forces_stage,  # eqs. (4)-(5), artificial viscosity, surface tension, walls
    coupling.stage_fn,  # the reaction on sand of water's pair forces
    motion.body_forces_stage,  # gravity, damping
    sand.stage_fn,  # frictional stress, yield, rigid clusters (eqs. 8-12, 19-20)
    motion.integrate_stage,  # symplectic Euler; rigid-body motion of the clusters (eqs. 12-18)
    colliders_stage,  # out of the static colliders (chapter 4), Coulomb friction of sand on them
    boundaries_stage,  # back inside the box; health
)


def step(state: State, nbrs: NeighborList, params: Params, cfg: Config):
    """Advance ``state`` by one fixed time step cfg.dt through the ``STAGES``. Pure; returns
    (state, nbrs, diagnostics): the diagnostics are {stage name: report}
    (``jaxsand.core.diagnostics``)."""
    ctx = Context(state=state, nbrs=nbrs, params=params, cfg=resolve(cfg))
    diag: Diagnostics = {}
    for stage in STAGES:
        ctx, report = stage(ctx)
        if report is not None:
            diag[stage.stage_name] = report
    return ctx.state, ctx.nbrs, diag
