"""A fit's problem: a scene, the parameters to learn and a target, as a residual function.

The residuals are the differences of the simulated and the target height profiles of each
material at each target time over the floor points (sand, water, and the water the sand has
absorbed: ``fitting.targets.MATERIALS``), in units of the scene's initial height
(``Problem.scale``): r(θ) [M·F·B]; the loss is their mean square. The simulation runs the scene
from its initial state on the JAX backend end to end (``fitting.runs.frames``: value and
gradient from the same arithmetic) to the last target time, saving a Frame at every frame time
of the scene; a target time must be one of them.

A collapse's loss is rough: its slope over a degree of φ can change severalfold when every
particle of the start moves by 1e-3 spacing (docs/fitting.md). A Problem with ``starts`` K > 1
runs each parameter set from K starts jittered by ``JITTER`` spacing (``fitting.runs.jittered``,
the same K starts for every parameter set: common random numbers) and stacks their residuals, so
its loss is the mean of the K starts' losses: the loss averaged over the starts, smoother at the
cost of K runs per set. With ``jitter`` = ``fitting.runs.PACKING`` (0.25 spacing) the K starts
are disordered packings: a collapse from the square lattice fails along the lattice's rows, so
its loss against a target dips and rises with φ in steps; over four packings the loss of the
collapse of docs/validation/sand.md is monotone on each side of its minimum on a 1° grid of φ.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxsand import rollout as ro
from jaxsand.backends import jax_only
from jaxsand.core import errors
from jaxsand.core.params import Params
from jaxsand.driver import more_wall_rows
from jaxsand.physics.water import IMAGE_OVERFLOW
from jaxsand.scene import Scene

from .parameters import Parameter, apply, check_scene
from .runs import check_frames, frames, jittered
from .sweep import over_devices
from .targets import MATERIALS, Target, floor_bins, material_profile

SMOOTHING = 2.0  # the profiles' Gaussian width in initial spacings (fitting.profiles)
JITTER = 1e-3  # the jittered starts' offsets, in initial spacings
JITTER_SEED = 1  # the jittered starts' random key (fixed: every parameter set sees the same starts)


class Problem(NamedTuple):
    """What ``residuals`` needs: the ``scene``, the ``parameters`` [P] to learn, the ``target``,
    the ``n_steps`` to its last time with a Frame every ``save_every`` steps, the rollout frames
    ``picked`` [F] that the target times are, the materials' rest ``densities`` {name: kg/m³},
    the profiles' ``scale`` [m], and the number of ``starts`` each set runs from (1: the scene's
    own; K > 1: K jittered starts, their residuals stacked [K·M·F·B]), moved by up to ±``jitter``
    initial spacings."""

    scene: Scene
    parameters: tuple[Parameter, ...]
    target: Target
    n_steps: int
    save_every: int
    picked: tuple[int, ...]
    densities: dict[str, float]
    scale: float
    starts: int = 1
    jitter: float = JITTER

    @property
    def n_residuals(self) -> int:
        return self.starts * int(np.prod(self.target.profiles.shape))

    @property
    def n_independent(self) -> float:
        """The number of independent residuals: the profiles are smoothed by a Gaussian of
        standard deviation w, whose correlation length is 2√π w, so a profile of length L holds
        about L/(2√π w) independent values (at least one per profile)."""
        t = self.target
        length = float(t.bins[-1] - t.bins[0])
        per_profile = max(1.0, length / (2.0 * math.sqrt(math.pi) * t.width))
        return per_profile * t.profiles.shape[0] * t.profiles.shape[1]


def profile_grid(scene: Scene) -> tuple[np.ndarray, float]:
    """The floor points and smoothing width of a scene's profiles: width ``SMOOTHING`` initial
    spacings, points every half width across the domain."""
    width = SMOOTHING * scene.cfg.spacing
    return floor_bins(scene.cfg.lower[0], scene.cfg.upper[0], width), width


def densities_of(scene: Scene) -> dict[str, float]:
    """The rest densities of the scene's materials {name: kg/m³}."""
    return {"water": float(scene.params.water.density), "sand": float(scene.params.sand.density)}


def frame_numbers(scene: Scene, times) -> np.ndarray:
    """The frame numbers k ≥ 1 [F] of ``times`` [F] (s) in a run of ``scene`` (t = k ·
    frame_every); a time that is not a frame time is a ValueError that says what to set."""
    times = np.asarray(times, float)
    k = np.round(times / scene.frame_every).astype(int)
    off = np.abs(k * scene.frame_every - times) > 1e-6 + 1e-3 * scene.cfg.dt
    if np.any(off) or np.any(k < 1):
        bad = [float(t) for t, o, kk in zip(times, off, k, strict=True) if o or kk < 1]
        raise ValueError(
            f"target times {bad} s are not frame times of the scene (every "
            f"{scene.frame_every:g} s from {scene.frame_every:g} s); set [time] frame_every so "
            "that every target time is a multiple of it"
        )
    return k


def make_problem(
    scene: Scene, parameters, target: Target, starts: int = 1, jitter: float = JITTER
) -> Problem:
    """The Problem of fitting ``parameters`` of ``scene`` to ``target``, each set run from
    ``starts`` starts moved by up to ±``jitter`` spacings (module docstring; ``PACKING`` for
    disordered packings). A target with another material than the scene's, a time that is not
    a frame time of the scene, or a jitter outside (0, 0.5) spacing is a ValueError that says
    so."""
    if int(starts) != starts or starts < 1:
        raise ValueError(f"starts must be a whole number of runs, at least 1; got {starts!r}")
    if not 0.0 < jitter < 0.5:
        raise ValueError(
            f"jitter must lie in (0, 0.5) spacings, so that no two particles meet; got {jitter!r}"
        )
    if scene.cfg.dim != 2:
        raise ValueError("a fit compares height profiles along the floor of a 2D scene (dim = 2)")
    check_scene(parameters, scene)
    kinds = np.asarray(scene.state.kind)
    present = {m for m, spec in MATERIALS.items() if np.any(kinds == spec.kind)}
    if "absorbed" in target.materials and not scene.cfg.porous.enabled:
        raise ValueError(
            "the target has a profile of absorbed water, but the scene's sand is not porous; "
            "set [sand] porosity (e.g. 0.4) and permeability"
        )
    if set(target.materials) - present:
        raise ValueError(
            f"the target has profiles of {list(target.materials)}, but the scene holds "
            f"{sorted(present)}; fit a scene with the same materials"
        )
    k = frame_numbers(scene, target.times)
    up = scene.cfg.dim - 1
    x = np.asarray(scene.state.x)[kinds != 0]
    scale = float(x[:, up].max() - scene.cfg.lower[up] + 0.5 * scene.cfg.spacing)
    return Problem(
        scene=scene,
        parameters=tuple(parameters),
        target=target,
        n_steps=int(k.max()) * scene.steps_per_frame,
        save_every=scene.steps_per_frame,
        picked=tuple(int(i) - 1 for i in k),
        densities=densities_of(scene),
        scale=scale,
        starts=int(starts),
        jitter=float(jitter),
    )


def checked(problem: Problem, values, margin: float = 1.5) -> Problem:
    """``problem`` with room for the runs at ``values`` [P]: the run from each of its starts
    (``start_states``) is made once (forward), its wall-image rows grown as ``jaxsand.simulate``
    grows them, then the problem is given ``margin`` times the most rows any start needed (the
    fit's other runs move particles elsewhere); any other raised flag is a ``SimulationError``
    that says what to change. A fit checks its start; a run later in the fit that raises a flag
    has NaN residuals (``fitting.runs.frames``), and the CLI's fit stops there with the error
    (``check_run``)."""
    scene = problem.scene
    params = apply(scene.params, problem.parameters, jnp.asarray(values, jnp.float32))
    cfg = jax_only(scene.cfg)
    rows = 0
    for k, state in enumerate(start_states(problem)):
        where = "the fit's run" + (f", start {k}" if problem.starts > 1 else "")
        while True:
            s, nbrs, _ = ro.initialize_jit(state, params, cfg)
            *_, diag = ro.rollout_jit(s, nbrs, params, cfg, problem.n_steps, problem.save_every)
            if errors.raised(diag) & IMAGE_OVERFLOW:
                cfg = more_wall_rows(cfg, jax.tree.map(lambda a: np.max(np.asarray(a)), diag))
                continue
            errors.check(diag, cfg, where)
            break
        rows = max(rows, int(np.max(np.asarray(diag["densities"].wall_images))))
    if rows * margin > cfg.neighbors.wall_capacity:
        most = (2**cfg.dim - 1) * cfg.capacity  # rows that can never overflow
        cfg = cfg.replace(neighbors={"wall_capacity": min(math.ceil(rows * margin), most)})
    return problem._replace(scene=scene._replace(cfg=cfg))


def check_run(problem: Problem, values) -> None:
    """Raise ``SimulationError``, with what to change, if the problem's run at ``values`` [P]
    (scene units) raises a diagnostics flag from any of its starts: the reason a fit's loss is
    NaN there (``fitting.runs.check_frames``). What the CLI's fit calls at a step whose loss or
    gradient is not finite."""
    scene = problem.scene
    params = apply(scene.params, problem.parameters, jnp.asarray(values, jnp.float32))
    shown = ", ".join(f"{p.name} = {float(v):.4g} {p.unit}"
                      for p, v in zip(problem.parameters, values, strict=True))  # fmt: skip
    for k, state in enumerate(start_states(problem)):
        where = f"the fit's run at {shown}" + (f", start {k}" if problem.starts > 1 else "")
        check_frames(scene, params, problem.n_steps, problem.save_every, state, where)


def start_states(problem: Problem) -> list:
    """The States the problem's runs start from: the scene's own, or its ``problem.starts``
    jittered starts (``jittered_starts``) one by one."""
    if problem.starts == 1:
        return [problem.scene.state]
    stacked = jittered_starts(problem)
    return [jax.tree.map(lambda a, k=k: a[k], stacked) for k in range(problem.starts)]


def jittered_starts(problem: Problem):
    """The ``problem.starts`` starts jittered by ``problem.jitter``, stacked States [K, ...]
    (module docstring)."""
    scene, amplitude = problem.scene, problem.jitter
    keys = jax.random.split(jax.random.PRNGKey(JITTER_SEED), problem.starts)
    return jax.vmap(lambda k: jittered(scene.state, scene.cfg.spacing, amplitude, k))(keys)


def simulated_profiles(problem: Problem, params: Params, state=None) -> jnp.ndarray:
    """The height profiles [M, F, B] of the run with ``params`` at the target's times, from
    ``state`` (default: the scene's)."""
    fr = frames(problem.scene, params, problem.n_steps, problem.save_every, state)
    picked = jax.tree.map(lambda a: a[jnp.asarray(problem.picked)], fr)
    bins = jnp.asarray(problem.target.bins, jnp.float32)
    w, dens = problem.target.width, problem.densities
    return jnp.stack(
        [
            jax.vmap(lambda f, m=m: material_profile(f, m, dens, bins, w))(picked)
            for m in problem.target.materials
        ]
    )


def start_residuals(problem: Problem, values, state=None) -> jnp.ndarray:
    """r(θ) [M·F·B] of one run from ``state`` (default: the scene's): simulated minus target
    profiles over ``problem.scale``, for the parameters at ``values`` [P] (scene units)."""
    params = apply(problem.scene.params, problem.parameters, values)
    target = jnp.asarray(problem.target.profiles, jnp.float32)
    return ((simulated_profiles(problem, params, state) - target) / problem.scale).ravel()


def residuals(problem: Problem, values) -> jnp.ndarray:
    """r(θ) [M·F·B], or [K·M·F·B] from K starts (``start_residuals``)."""
    if problem.starts == 1:
        return start_residuals(problem, values)
    runs = jax.lax.map(lambda s: start_residuals(problem, values, s), jittered_starts(problem))
    return runs.ravel()


def start_replicates(problem: Problem, starts: int = 8):
    """values [P] -> r [K, M·F·B]: the residuals (``start_residuals``) of the runs at ``values``
    from K = ``starts`` starts jittered by ``JITTER`` spacing (those of a K-start problem),
    split over the jax devices (``fitting.sweep.over_devices``), whose scatter ``calibrate`` adds
    to its std. The problem must run from one start (a K-start problem's residuals hold that
    scatter already); K < 2 is a ValueError."""
    if problem.starts != 1:
        raise ValueError(f"replicates of a problem of {problem.starts} starts; use one start")
    if int(starts) != starts or starts < 2:
        raise ValueError(f"a scatter needs at least 2 jittered starts, got {starts!r}")
    scene = problem.scene
    keys = jax.random.split(jax.random.PRNGKey(JITTER_SEED), int(starts))

    def replicates(values):
        def one(k):
            state = jittered(scene.state, scene.cfg.spacing, JITTER, keys[k])
            return start_residuals(problem, values, state)

        return over_devices(one)(jnp.arange(int(starts)))

    return replicates


def loss(problem: Problem, values) -> jnp.ndarray:
    """The fit's loss: the mean square of ``residuals``."""
    r = residuals(problem, values)
    return jnp.mean(r * r)


def series_residuals(scene: Scene, parameters, observable, times, target, scale: float = 1.0):
    """values [P] -> r [F]: ``observable`` (a function of a Frame, e.g. a wetting depth or the
    absorbed fraction of ``fitting.profiles``) in the run of ``scene`` with ``parameters`` at
    ``values`` (scene units) at the frame times ``times`` [F] (s), minus ``target`` [F], over
    ``scale`` (the target's units: the residuals come out dimensionless). For ``calibrate``."""
    k = frame_numbers(scene, times)
    n_steps, save = int(k.max()) * scene.steps_per_frame, scene.steps_per_frame
    target = jnp.asarray(target, jnp.float32)

    def fn(values):
        fr = frames(scene, apply(scene.params, parameters, values), n_steps, save)
        picked = jax.tree.map(lambda a: a[jnp.asarray(k - 1)], fr)
        return (jax.vmap(observable)(picked) - target) / scale

    return fn
