"""Scene files (TOML, or a dict of the same structure) -> Config, Params and an initial State.

This is the edge where user input is validated, once: every bad input raises ``SceneError``
with a message that names the key and the values it allows. Units are SI throughout.

Sampling (``bodies``): one global lattice of cell centres ``lower + (i + 0.5)·spacing`` covers
the domain; each lattice point goes to the first body that contains it (faces included), so
bodies never overlap. Every particle gets the support h = support·spacing and the mass
m = ρ0 / Σ_k W(|k|·spacing, h), the sum over all lattice offsets k (origin included), so the
density summation of an interior particle of the initial lattice gives ρ0 exactly.
"""

from __future__ import annotations

import math
import sys
from importlib.resources import files
from pathlib import Path
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ..backends import resolve
from ..boundary.colliders import collider_distance
from ..boundary.images import face_sets
from ..core.params import (
    BACKENDS,
    DEFAULTS,
    PAIR_SUMS,
    SAND_MODELS,
    WALL_FRICTIONS,
    Config,
    NeighborConfig,
    Params,
    PorousConfig,
    SandConfig,
    make_params,
)
from ..core.state import SAND, WATER, State, empty_state
from ..physics.sand.elastoplastic import wave_speed, youngs_modulus_for
from ..sph.timestep import stable_dt
from .bodies import lattice_density, mesh_infos, parse_bodies, sample
from .colliders import ColliderInfo, parse_colliders
from .mesh import MeshInfo
from .table import SceneError, Table, check_box

if sys.version_info >= (3, 11):
    import tomllib
else:
    import tomli as tomllib

DEFAULT_SCENE = files("jaxsand") / "scenes" / "default.toml"  # the scene of a bare `jaxsand run`
GRAVITY = 9.81  # [m/s²]
SOUND_SPEED_FACTOR = 10.0  # c0 = 10 · v_max keeps |ρ/ρ0 − 1| near 1 % (Tait law, eq. 7)
DT_SAFETY = 0.75  # default dt as a share of the largest stable dt
CAPACITY_HEADROOM = 1.25  # default capacity as a multiple of the initial particle count
SIZE_HEADROOM = 1.5  # cell capacities as a multiple of the expected counts
NEIGHBOR_HEADROOM = 1.3  # neighbor capacity as a multiple of the count at the initial spacing
CELL_SLACK = 4  # extra particles per search cell beyond SIZE_HEADROOM
WALL_HEADROOM = 2.0  # wall-image rows as a multiple of those of the initial particles

_SECTIONS = {
    "domain": ("dim", "lower", "upper", "spacing", "capacity", "support"),
    "time": ("duration", "frame_every", "dt", "damping"),
    "water": ("density", "viscosity", "artificial_viscosity", "surface_tension", "speed_of_sound"),
    "sand": (
        "density",
        "friction_angle",
        "cohesion",
        "model",
        "youngs_modulus",
        "poisson_ratio",
        "artificial_viscosity",
        "smooth_yield",
        "wall_friction",
        "yield_temperature",
        "porosity",
        "permeability",
        "capillary_pressure",
        "capillary_cohesion",
        "peak_saturation",
        "pore_modulus",
        "effective_stress",
        "drag",
    ),  # fmt: skip
    "neighbors": ("capacity", "cell_capacity", "skin", "wall_capacity", "backend", "pair_sum"),
    "output": ("formats", "preview", "checkpoint_every"),
}
_FORMATS = ("npz", "vtk", "surface")  # "surface": meshes of the materials, 3D scenes only
CHECKPOINT_EVERY = 10  # default frames between checkpoints
_DEFAULT_SUPPORT = {2: 3.0, 3: 2.0}  # kernel support radius in spacings


class Scene(NamedTuple):
    """A validated scene, ready for ``jaxsand.simulate``.

    cfg              static Config (sizes, box, dt)
    params           traced Params (physical constants)
    state            initial State, the first n of its C slots alive
    duration         requested simulated time [s]
    frame_every      simulated time between frames [s] (an exact multiple of cfg.dt)
    steps_per_frame  time steps per frame
    n_frames         frames after the initial one; n_frames·frame_every >= duration
    output           {"formats": list of "npz" | "vtk" | "surface", "preview": bool,
                     "checkpoint_every": frames between checkpoints}
    name             scene name (default output folder ./out/<name>)
    meshes           a MeshInfo per mesh body (file, faces, watertight, holes, hole-filled volume)
    colliders        a ColliderInfo per [[collider]] (label, shape, MeshInfo of a mesh)
    """

    cfg: Config
    params: Params
    state: State
    duration: float
    frame_every: float
    steps_per_frame: int
    n_frames: int
    output: dict
    name: str
    meshes: tuple[MeshInfo, ...] = ()
    colliders: tuple[ColliderInfo, ...] = ()


def load_scene(source: str | Path | dict) -> Scene:
    """Read and validate a scene: a TOML file path (str, Path or importlib Traversable) or a dict.

    Raises SceneError for every malformed input, naming the key.
    """
    if isinstance(source, dict):
        data, default_name, base = source, "scene", None
    else:
        path = Path(source) if isinstance(source, str) else source
        try:
            text = path.read_bytes().decode("utf-8")
        except (OSError, UnicodeDecodeError) as e:
            raise SceneError(f"cannot read scene file {str(path)!r}: {e}") from None
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise SceneError(f"scene file {str(path)!r} is not valid TOML: {e}") from None
        default_name = Path(path.name).stem
        base = Path(str(path)).parent
    return _build(data, default_name, base)


def _build(data: dict, default_name: str, base: Path | None = None) -> Scene:
    """Validate the parsed scene ``data`` and assemble Config, Params and the initial State;
    relative mesh files are resolved against ``base`` (default: the current directory)."""
    name = _check_top_level(data, default_name)
    tables = {s: Table(f"[{s}]", data.get(s, {}), keys) for s, keys in _SECTIONS.items()}
    dom, tim, wat, snd, nbr, out = (tables[s] for s in _SECTIONS)

    dim, lower, upper, spacing, support = _domain(dom)
    duration = tim.number("duration", positive=True)
    frame_every = tim.number("frame_every", positive=True)
    if frame_every > duration:
        raise tim.fail("frame_every", f"({frame_every:g} s) must be <= duration ({duration:g} s)")
    dt_given = tim.number("dt", None, positive=True)
    damping = tim.number("damping", 0.0, nonnegative=True)

    rho_water = wat.number("density", 1000.0, positive=True)
    viscosity = wat.number("viscosity", 1.0e-3, nonnegative=True)
    sound_speed = wat.number("speed_of_sound", None, positive=True)
    rho_sand = snd.number("density", 1600.0, positive=True)
    friction_deg = snd.number("friction_angle", 30.0)
    if not 0.0 < friction_deg < 90.0:
        raise snd.fail("friction_angle", f"must be in (0, 90) degrees, got {friction_deg:g}")
    model = snd.choice("model", SAND_MODELS, SAND_MODELS[0])
    youngs_modulus = snd.number("youngs_modulus", None, positive=True)
    poisson_ratio = snd.number("poisson_ratio", 0.3, nonnegative=True)
    if not poisson_ratio < 0.5:
        raise snd.fail("poisson_ratio", f"must be in [0, 0.5), got {poisson_ratio:g}")
    smooth_yield = snd.boolean("smooth_yield", False)
    wall_friction = snd.choice("wall_friction", WALL_FRICTIONS, WALL_FRICTIONS[0])
    if wall_friction != WALL_FRICTIONS[0] and model != "elastoplastic":
        raise snd.fail(
            "wall_friction",
            f'({wall_friction!r}) applies to model = "elastoplastic" only; '
            f"leave it out with model = {model!r}",
        )
    yield_temperature = snd.number("yield_temperature", None, positive=True)
    water = dict(
        density=rho_water,
        viscosity=viscosity,
        artificial_viscosity=wat.number("artificial_viscosity", 0.05, nonnegative=True),
        surface_tension=wat.number("surface_tension", 0.0, nonnegative=True),
    )
    sand = dict(
        density=rho_sand,
        friction_angle=math.radians(friction_deg),
        cohesion=snd.number("cohesion", 0.0, nonnegative=True),
        poisson_ratio=poisson_ratio,
        artificial_viscosity=snd.number("artificial_viscosity", 0.1, nonnegative=True),
    )
    if yield_temperature is not None:  # else the default of make_params
        sand["yield_temperature"] = yield_temperature
    porous = _porous(snd)
    sand.update(porous)
    neighbor_capacity = nbr.integer("capacity", None, positive=True)
    cell_capacity = nbr.integer("cell_capacity", None, positive=True)
    wall_capacity = nbr.integer("wall_capacity", None, positive=True)
    skin = nbr.number("skin", 0.3, nonnegative=True) * spacing
    backend = nbr.choice("backend", BACKENDS, BACKENDS[0])
    pair_sum = nbr.choice("pair_sum", PAIR_SUMS, PAIR_SUMS[0])
    formats = out.raw("formats", list(_FORMATS))
    if not isinstance(formats, list) or any(f not in _FORMATS for f in formats):
        raise out.fail("formats", f"must be a list drawn from {list(_FORMATS)}, got {formats!r}")
    output = {
        "formats": list(dict.fromkeys(formats)),
        "preview": out.boolean("preview", True),
        "checkpoint_every": out.integer("checkpoint_every", CHECKPOINT_EVERY, positive=True),
    }

    bodies = parse_bodies(data.get("body"), dim, lower, upper, base)
    field, colliders = parse_colliders(data.get("collider"), dim, lower, upper, spacing, base)
    x, v, kind, sat = sample(bodies, lower, upper, spacing, _clear_of(field, spacing))
    if np.any(sat > 0) and not porous:
        raise SceneError("[[body]] saturation needs porous sand: set [sand] porosity (e.g. 0.4)")
    n = x.shape[0]
    capacity = dom.integer("capacity", None, positive=True)
    if capacity is None:
        capacity = 64 * math.ceil(math.ceil(CAPACITY_HEADROOM * n) / 64)
    elif capacity < n:
        raise dom.fail(
            "capacity",
            f"({capacity}) is smaller than the {n} particles of the bodies; "
            f"raise it to at least {n} or leave it out",
        )

    # time step: c0 and the CFL limit from the fastest flow the scene can make
    height = float(np.max(x[:, dim - 1]) - lower[dim - 1])
    body_speed = max(float(np.linalg.norm(b.velocity)) for b in bodies)
    v_max = max(math.sqrt(2.0 * GRAVITY * height), body_speed)
    c0 = sound_speed if sound_speed is not None else SOUND_SPEED_FACTOR * v_max
    # the sand's elastic waves travel at c0 unless [sand] youngs_modulus says otherwise
    if youngs_modulus is None:
        youngs_modulus = youngs_modulus_for(c0, poisson_ratio, rho_sand)
    sand["youngs_modulus"] = youngs_modulus
    c_sand = float(wave_speed(youngs_modulus, poisson_ratio, rho_sand))
    c_max = max(c0, c_sand) if np.any(kind == SAND) and model == "elastoplastic" else c0
    dt_max = stable_dt(spacing, c_max, v_max, viscosity, rho_water)
    if dt_given is not None and dt_given > dt_max:
        raise tim.fail(
            "dt",
            f"({dt_given:g} s) is above the largest stable dt {dt_max:.4g} s "
            f"(wave speed {c_max:.3g} m/s, v_max {v_max:.3g} m/s); "
            "lower it or leave it out",
        )
    dt = dt_given if dt_given is not None else DT_SAFETY * dt_max
    steps_per_frame = max(1, math.ceil(frame_every / dt * (1.0 - 1e-9)))
    n_frames = math.ceil(duration / frame_every * (1.0 - 1e-9))

    porous_sand = bool(porous) and bool(np.any(kind == SAND))
    cfg = Config(
        dim=dim,
        capacity=capacity,
        spacing=spacing,
        support=support,
        dt=frame_every / steps_per_frame,
        lower=tuple(float(a) for a in lower),
        upper=tuple(float(a) for a in upper),
        backend=backend,
        pair_sum=pair_sum,
        neighbors=NeighborConfig(skin=skin),
        sand=SandConfig(
            enabled=bool(np.any(kind == SAND)),
            model=model,
            smooth_yield=smooth_yield,
            wall_friction=wall_friction,
        ),
        water=bool(np.any(kind == WATER)) or porous_sand,
        colliders=field,
        porous=PorousConfig(enabled=porous_sand),
    )
    cfg = resolve(_search_sizes(cfg, neighbor_capacity, cell_capacity))
    cfg = cfg.replace(neighbors={"wall_capacity": wall_capacity or _wall_rows(cfg, x)})
    rho0 = np.where(kind == SAND, rho_sand, rho_water)
    mass = rho0 / lattice_density(spacing, support, dim)
    state = empty_state(capacity, dim)
    state = state._replace(
        x=state.x.at[:n].set(jnp.asarray(x, jnp.float32)),
        v=state.v.at[:n].set(jnp.asarray(v, jnp.float32)),
        kind=state.kind.at[:n].set(jnp.asarray(kind, jnp.int32)),
        mass=state.mass.at[:n].set(jnp.asarray(mass, jnp.float32)),
        h=state.h.at[:n].set(jnp.float32(support)),
        rho=state.rho.at[:n].set(jnp.asarray(rho0, jnp.float32)),
    )
    if porous:  # the pores' water of the bodies' saturation, at the porosity φ0 of the lattice
        held = sat * rho_water * porous["porosity"] * mass / rho_sand
        state = state._replace(
            absorbed=state.absorbed.at[:n].set(jnp.asarray(held, jnp.float32)),
            saturation=state.saturation.at[:n].set(jnp.asarray(sat, jnp.float32)),
        )
    return Scene(
        cfg,
        make_params(gravity=GRAVITY, sound_speed=c0, damping=damping, water=water, sand=sand),
        state,
        duration,
        frame_every,
        steps_per_frame,
        n_frames,
        output,
        name,
        mesh_infos(bodies),
        colliders,
    )


def _clear_of(field, spacing: float):
    """The test of ``bodies.sample`` that keeps the lattice points at least the contact distance
    from every collider (None without colliders)."""
    if field is None:
        return None

    def clear(p: np.ndarray) -> np.ndarray:
        phi, _ = collider_distance(field, jnp.asarray(p, jnp.float32))
        return np.asarray(phi) >= field.contact - 1e-3 * spacing

    return clear


def _porous(snd: Table) -> dict:
    """The porous keys of [sand] -> the SandParams fields they set, {} when the sand is not
    porous ([sand] porosity absent or 0; then no other porous key may be given). Ranges:
    porosity in [0, 1), peak_saturation in (0, 1), the others >= 0 (permeability > 0)."""
    keys = ("permeability", "capillary_pressure", "capillary_cohesion", "peak_saturation",
            "pore_modulus", "effective_stress", "drag")  # fmt: skip
    porosity = snd.number("porosity", 0.0, nonnegative=True)
    if not porosity < 1.0:
        raise snd.fail("porosity", f"must be in [0, 1), got {porosity:g}")
    if porosity == 0.0:
        given = [k for k in keys if k in snd.data]
        if given:
            raise snd.fail(given[0], "needs porous sand: set [sand] porosity (e.g. 0.4)")
        return {}
    sand = DEFAULTS["sand"]
    out = {"porosity": porosity}
    out["permeability"] = snd.number("permeability", sand["permeability"], positive=True)
    for k in keys[1:]:
        out[k] = snd.number(k, sand[k], nonnegative=True)
    if not 0.0 < out["peak_saturation"] < 1.0:
        raise snd.fail("peak_saturation", f"must be in (0, 1), got {out['peak_saturation']:g}")
    return out


def _check_top_level(data: dict, default_name: str) -> str:
    """Reject unknown sections, require [domain] and [time]; return the scene name."""
    allowed = [f"[{s}]" for s in _SECTIONS] + ["[[body]]", "[[collider]]", "name"]
    for key in data:
        if key not in _SECTIONS and key not in ("body", "collider", "name"):
            raise SceneError(f"unknown section {key!r}; allowed: {', '.join(allowed)}")
    name = data.get("name", default_name)
    if not isinstance(name, str) or not name or any(c in name for c in "/\\"):
        raise SceneError(f"name must be a non-empty string without '/' or '\\', got {name!r}")
    if "domain" not in data:
        raise SceneError("section [domain] is required (dim, lower, upper, spacing)")
    if "time" not in data:
        raise SceneError("section [time] is required (duration, frame_every)")
    return name


def _domain(dom: Table):
    """[domain] -> (dim, lower [d], upper [d], spacing, support radius h [m])."""
    dim = dom.integer("dim")
    if dim not in (2, 3):
        raise dom.fail("dim", f"must be 2 or 3, got {dim}")
    lower, upper = dom.vector("lower", dim), dom.vector("upper", dim)
    check_box("[domain]", lower, upper)
    spacing = dom.number("spacing", positive=True)
    if np.any(upper - lower < spacing):
        raise dom.fail("spacing", f"({spacing:g} m) is larger than the domain {upper - lower}")
    support = dom.number("support", _DEFAULT_SUPPORT[dim], positive=True) * spacing
    return dim, lower, upper, spacing, support


def _wall_rows(cfg: Config, x: np.ndarray) -> int:
    """Default rows of wall images (``boundary.images.find_images``): WALL_HEADROOM x those of the
    initial particles x [n, d], at least half the capacity, at most the (2^d − 1) per slot that
    can never overflow."""
    lower, upper = np.array(cfg.lower), np.array(cfg.upper)
    near = np.minimum(x - lower, upper - x) < cfg.support  # [n, d]
    sets = face_sets(cfg.dim)
    needed = int(np.sum(np.all(np.where(sets[None], near[:, None, :], True), axis=-1)))
    full = (2**cfg.dim - 1) * cfg.capacity
    return min(full, max(math.ceil(WALL_HEADROOM * needed), cfg.capacity // 2))


def _search_sizes(cfg: Config, neighbor_capacity: int | None, cell_capacity: int | None):
    """Fill in the neighbor-search sizes not given: NEIGHBOR_HEADROOM x the particles of the
    initial spacing in a search ball, SIZE_HEADROOM x those in a search cell (+ CELL_SLACK), but
    never fewer per cell than
    the lattice points one cell can hold (a cell a little wider than 2 spacings holds 3 per axis).
    """
    dim, spacing = cfg.dim, cfg.spacing
    if neighbor_capacity is None:
        r = cfg.search_radius
        ball = math.pi * r**2 if dim == 2 else 4.0 / 3.0 * math.pi * r**3
        neighbor_capacity = math.ceil(NEIGHBOR_HEADROOM * ball / spacing**dim)
    if cell_capacity is None:
        extent = np.array(cfg.upper) - np.array(cfg.lower)
        edge = extent / np.array(cfg.grid_shape) / spacing
        lattice_max = int(np.prod(np.floor(edge + 1e-9) + 1))
        mean = float(np.prod(edge))
        cell_capacity = max(math.ceil(SIZE_HEADROOM * mean), lattice_max) + CELL_SLACK
    return cfg.replace(neighbors={"capacity": neighbor_capacity, "cell_capacity": cell_capacity})
