"""The context record the stages of one step read and write, and the stage decorator."""

from __future__ import annotations

from typing import Any, NamedTuple

from .params import Config, Params
from .state import State


class Context(NamedTuple):
    """One step in progress (``jaxsand.pipeline``).

    state   the State; its x and v are those of the start of the step until the integrate stage,
            its rho that of this step from the densities stage on
    nbrs    the neighbor list (``jaxsand.sph.neighbors.NeighborList``)
    params  Params; cfg  Config (static)
    images  the wall images of this step (``jaxsand.boundary.images.Images``)
    p       [C] pressure (eq. 7)
    acc     [C, d] the acceleration of every particle, summed by the force stages
    rigid   (weight [C], mask [C], labels [C]) of the rigid sand, or None
    pore    [C] the pore pressure of the sand (thesis eq. 25) from the porous stage, or None
    """

    state: State
    nbrs: Any
    params: Params
    cfg: Config
    images: Any = None
    p: Any = None
    acc: Any = None
    rigid: Any = None
    pore: Any = None


def stage(name: str):
    """Mark ``fn(ctx) -> (ctx, report or None)`` as the stage ``name``: its report is filed under
    that name in the step's diagnostics."""

    def mark(fn):
        fn.stage_name = name
        return fn

    return mark
