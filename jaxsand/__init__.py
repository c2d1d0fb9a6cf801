"""jaxsand: a differentiable, jit-compiled SPH simulator of water and sand.

High level: ``load_scene`` (TOML or dict -> Scene) and ``simulate`` (run it, write frames).
Pure functional core: ``jaxsand.pipeline.step`` and ``jaxsand.rollout.advance`` / ``rollout``
over a ``State`` and its neighbor list, with traced ``Params`` and a static ``Config``.
"""

from . import pipeline, rollout
from .core.errors import SimulationError
from .core.params import Config, Params, make_params
from .core.state import Frame, State
from .driver import Result, simulate
from .scene import Scene, SceneError, load_scene

__all__ = [
    "Config",
    "Frame",
    "Params",
    "Result",
    "Scene",
    "SceneError",
    "SimulationError",
    "State",
    "load_scene",
    "make_params",
    "pipeline",
    "rollout",
    "simulate",
]
