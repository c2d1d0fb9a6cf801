"""jaxsand: a differentiable, jit-compiled SPH simulator of water and sand.

High level: ``load_scene`` (TOML or dict -> Scene) and ``simulate`` (run it, write frames).
Pure functional core: ``jaxsand.pipeline.step`` and ``jaxsand.rollout.advance`` / ``rollout``
over a ``State`` and its neighbor list, with traced ``Params`` and a static ``Config``.
"""

from .core.xla import set_cpu_flags

set_cpu_flags()  # before jax starts its CPU client (jaxsand.core.xla)

from .core.heap import release_after_compiles  # noqa: E402

release_after_compiles()  # a long compile's freed memory back to the system (jaxsand.core.heap)

from . import pipeline, rollout  # noqa: E402
from .core.errors import SimulationError  # noqa: E402
from .core.params import Config, Params, make_params  # noqa: E402
from .core.state import Frame, State  # noqa: E402
from .driver import Result, simulate  # noqa: E402
from .scene import Scene, SceneError, load_scene  # noqa: E402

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
