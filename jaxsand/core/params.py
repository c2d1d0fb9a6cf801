"""Params (traced, differentiable) and Config (static, hashable), both nested per stage.

Params holds every physical constant a user may fit; its leaves are traced arrays, so ``jax.grad``,
``jax.vmap`` and ``jax.jit`` apply to all of them and changing a value never recompiles. A leaf
is named by its path, ``"sand.friction_angle"`` (``leaf``, ``with_leaf``).
Config holds sizes, switches and the time step: changing it recompiles.
"""

from __future__ import annotations

import dataclasses
import hashlib
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np


class WaterParams(NamedTuple):
    """Water (thesis sections 3.1–3.2). Scalar arrays, SI units.

    density               rest density ρ0                                        [kg/m³]
    viscosity             dynamic viscosity μ (thesis eq. 5)                     [Pa·s]
    artificial_viscosity  Monaghan's α, the WCSPH stabiliser (dimensionless)
    surface_tension       Becker & Teschner 2007 cohesion constant κ             [m^d/s²]
    """

    density: jnp.ndarray
    viscosity: jnp.ndarray
    artificial_viscosity: jnp.ndarray
    surface_tension: jnp.ndarray


class SandParams(NamedTuple):
    """Sand (thesis section 3.3). Scalar arrays, SI units.

    density               rest density ρ_s0 of the sand continuum                 [kg/m³]
    friction_angle        Mohr–Coulomb friction angle φ (radians)       (eqs. 8, 10; MODEL 3.3b)
    cohesion              Mohr–Coulomb cohesion c of dry sand                     [Pa]
    youngs_modulus        Young's modulus E of the elastoplastic law              [Pa]
    poisson_ratio         Poisson's ratio ν of the elastoplastic law
    artificial_viscosity  Monaghan's α between sand particles (elastoplastic law)
    yield_temperature     width of the smooth relaxation of the yield switch     [Pa]
                          (rigid-cluster model with SandConfig.smooth_yield only)
    porosity              initial porosity φ0 of the sand (thesis eq. 24)
    permeability          intrinsic permeability κ of Darcy's law (eqs. 26–29)   [m²]
    capillary_pressure    k_c of the capillary potential Ψ = k_c (1 − s) (eqs. 22–23)  [Pa]
    pore_modulus          k_p of the pore pressure p = k_p (s^7 − 1), s > 1 (eq. 25)   [Pa]
    effective_stress      β of the effective stress σ' = σ + β p I (eq. 32)
    capillary_cohesion    c_cap, the cohesion damp sand gains (MODEL.md 3.4)     [Pa]
    peak_saturation       the saturation s_p at which the capillary cohesion peaks
    drag                  rate c_d of the water–sand interface drag (thesis 3.5)  [1/s]

    The porous fields act only under PorousConfig.enabled (``physics.porous``).

    φ and c mean what they mean in a soil lab: the elastoplastic law's Drucker–Prager cone is
    matched to the Mohr–Coulomb criterion τ = c + σ_n tan φ in plane strain
    (``physics.sand.elastoplastic.drucker_prager``).
    """

    density: jnp.ndarray
    friction_angle: jnp.ndarray
    cohesion: jnp.ndarray
    youngs_modulus: jnp.ndarray
    poisson_ratio: jnp.ndarray
    artificial_viscosity: jnp.ndarray
    yield_temperature: jnp.ndarray
    porosity: jnp.ndarray
    permeability: jnp.ndarray
    capillary_pressure: jnp.ndarray
    pore_modulus: jnp.ndarray
    effective_stress: jnp.ndarray
    capillary_cohesion: jnp.ndarray
    peak_saturation: jnp.ndarray
    drag: jnp.ndarray


class Params(NamedTuple):
    """Every physical constant of a run: the shared ones and one record per material.

    gravity      magnitude of g, along −y (2D) or −z (3D)                         [m/s²]
    sound_speed  numerical speed of sound c0 of the Tait law (eq. 7)              [m/s]
    damping      linear velocity damping ζ, a = −ζ v, for settling runs           [1/s]
    water        WaterParams
    sand         SandParams
    """

    gravity: jnp.ndarray
    sound_speed: jnp.ndarray
    damping: jnp.ndarray
    water: WaterParams
    sand: SandParams


DEFAULTS = {
    "gravity": 9.81,
    "sound_speed": 30.0,
    "damping": 0.0,
    "water": {
        "density": 1000.0,
        "viscosity": 1.0e-3,
        "artificial_viscosity": 0.05,
        "surface_tension": 0.0,
    },
    "sand": {
        "density": 1600.0,
        "friction_angle": 0.5235987755982988,
        "cohesion": 0.0,
        "youngs_modulus": 1.0e6,
        "poisson_ratio": 0.3,
        "artificial_viscosity": 0.1,
        "yield_temperature": 1.0,
        "porosity": 0.4,
        "permeability": 1.0e-10,
        "capillary_pressure": 2000.0,
        "pore_modulus": 300.0,
        "effective_stress": 1.0,
        "capillary_cohesion": 0.0,
        "peak_saturation": 0.05,
        "drag": 0.0,
    },
}
_RECORDS = {"water": WaterParams, "sand": SandParams}


def make_params(water: dict | None = None, sand: dict | None = None, **shared: float) -> Params:
    """Params from values (float32 scalars); what is not given takes its value in DEFAULTS.

    ``make_params(gravity=0.0, water={"viscosity": 0.01}, sand={"cohesion": 100.0})``.
    """
    given = {"": shared, "water": water or {}, "sand": sand or {}}
    fields = {
        "": ("gravity", "sound_speed", "damping"),
        **{k: r._fields for k, r in _RECORDS.items()},
    }
    for group, values in given.items():
        unknown = sorted(set(values) - set(fields[group]))
        if unknown:
            prefix = f"{group}." if group else ""
            raise TypeError(
                f"unknown Params fields {[prefix + u for u in unknown]}; "
                f"known: {[prefix + f for f in fields[group]]}"
            )

    def value(group: str, name: str):
        default = DEFAULTS[group][name] if group else DEFAULTS[name]
        return jnp.asarray(given[group].get(name, default), dtype=jnp.float32)

    records = {k: r(*[value(k, f) for f in r._fields]) for k, r in _RECORDS.items()}
    return Params(*[value("", f) for f in fields[""]], **records)


def leaf(params: Params, path: str):
    """The leaf of ``params`` at ``path``, e.g. ``"sand.friction_angle"`` or ``"gravity"``."""
    node = params
    for part in path.split("."):
        if not hasattr(node, "_fields") or part not in node._fields:
            raise KeyError(f"Params has no leaf {path!r}")
        node = getattr(node, part)
    return node


def with_leaf(params: Params, path: str, value) -> Params:
    """``params`` with the leaf at ``path`` replaced by ``value`` (any array-like, traced too)."""
    head, _, rest = path.partition(".")
    if head not in params._fields:
        raise KeyError(f"Params has no leaf {path!r}")
    if rest:
        return params._replace(**{head: with_leaf(getattr(params, head), rest, value)})
    return params._replace(**{head: jnp.asarray(value, jnp.result_type(getattr(params, head)))})


BACKENDS = ("numba", "jax")
PAIR_SUMS = ("scan", "dense")


@dataclasses.dataclass(frozen=True)
class NeighborConfig:
    """Sizes of the neighbor search and of the wall images.

    capacity       K, neighbor slots per particle (search radius = largest h + skin)
    cell_capacity  particles one cell of the search grid may hold
    skin           Verlet skin [m]: lists are rebuilt once a particle moved more than skin/2
    wall_capacity  rows of wall images (``boundary.images.find_images``): one per particle near a
                   face, edge or corner; None allows every particle S of them (S = 3 in 2D,
                   7 in 3D)
    """

    capacity: int = 64
    cell_capacity: int = 32
    skin: float = 0.0
    wall_capacity: int | None = None

    def replace(self, **changes) -> NeighborConfig:
        return dataclasses.replace(self, **changes)


@dataclasses.dataclass(frozen=True)
class PorousConfig:
    """Switches and static sizes of the porous stage (``physics.porous``, thesis 3.4–3.5).

    enabled           sand is porous: the porous stage runs after the neighbors, and the sand
                      law feels absorbed water (eqs. 31–32, wet cohesion, interface drag);
                      False leaves all of it out of the compiled step
    max_emit          water particles one step may draw from the free pool (case C)
    release_fraction  a water particle whose mass falls below this share of ρ_w Δx^d hands the
                      rest to its sand neighbor with the most room and is released (case B)
    emit_fraction     the excess over a sand particle's pore volume, as a share of ρ_w Δx^d,
                      above which a surface particle with no water near emits a new one (case C)
    max_diffusion     the largest explicit diffusion number Δt·(∂ṁ_f/∂m_f) the stage accepts
    max_fill          the largest pore fill s* = m_f/(ρ_w φ V) a transfer may bring a sand
                      particle to: above 1 the pore water is compressed, and its pore pressure
                      (eq. 25) drives it on, as a saturated column under a head needs
    """

    enabled: bool = False
    max_emit: int = 16
    release_fraction: float = 0.02
    emit_fraction: float = 0.05
    max_diffusion: float = 0.5
    max_fill: float = 1.5

    def replace(self, **changes) -> PorousConfig:
        return dataclasses.replace(self, **changes)


SAND_MODELS = ("elastoplastic", "clusters")
WALL_FRICTIONS = ("contact", "load")


@dataclasses.dataclass(frozen=True)
class SandConfig:
    """Switches of the sand stage.

    enabled       the state may hold sand; False leaves the sand stage out of the compiled step
                  (no process turns water into sand, so a scene without sand bodies never
                  needs it)
    model         "elastoplastic": the continuous Drucker–Prager law of MODEL.md 3.3b, the
                  calibration model (``physics.sand.elastoplastic``); "clusters": the thesis's
                  Zhu & Bridson switch with rigid clusters (``physics.sand.stage``)
    smooth_yield  relax the clusters model's Mohr–Coulomb switch into a sigmoid
    wall_friction who feels the elastoplastic law's Coulomb friction on the box faces
                  (``boundary.friction.floor_friction``): "contact", the particles within
                  ``boundary.friction.WALL_CONTACT`` spacings of a face, each with its own push
                  of the wall images (about 0.85 of the face's load at a support of 3 spacings);
                  "load", every particle the wall images push, so the friction is μ times the
                  face's whole load at any support (docs/validation/sand.md)
    """

    enabled: bool = True
    model: str = "elastoplastic"
    smooth_yield: bool = False
    wall_friction: str = "contact"

    def __post_init__(self):
        if self.model not in SAND_MODELS:
            raise ValueError(f"SandConfig.model must be one of {SAND_MODELS}, got {self.model!r}")
        if self.wall_friction not in WALL_FRICTIONS:
            raise ValueError(
                f"SandConfig.wall_friction must be one of {WALL_FRICTIONS}, "
                f"got {self.wall_friction!r}"
            )

    def replace(self, **changes) -> SandConfig:
        return dataclasses.replace(self, **changes)


@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class ColliderField:
    """The signed distance of the static colliders, sampled on a regular grid at the edge
    (``jaxsand.scene.colliders``) and read in the step by interpolation
    (``jaxsand.boundary.colliders``).

    origin   [d] the first grid node [m]
    cell     the node spacing [m]
    phi      [n_1, ..., n_d] float32: signed distance to the nearest collider surface, < 0 inside
             a collider, clamped a few spacings from it [m]
    normal   [n_1, ..., n_d, d] float32: the unit gradient of phi (central differences)
    contact  δ [m]: the collider holds particles at phi >= δ
    Hashes and compares by a digest of its arrays, as a static part of Config.
    """

    origin: tuple[float, ...]
    cell: float
    phi: np.ndarray
    normal: np.ndarray
    contact: float

    def __post_init__(self):
        h = hashlib.sha256(repr((self.origin, self.cell, self.contact)).encode())
        h.update(np.ascontiguousarray(self.phi, np.float32).tobytes())
        h.update(np.ascontiguousarray(self.normal, np.float32).tobytes())
        object.__setattr__(self, "digest", h.hexdigest()[:16])

    def __hash__(self):
        return hash(self.digest)

    def __eq__(self, other):
        return isinstance(other, ColliderField) and self.digest == other.digest

    def __repr__(self):
        return f"ColliderField(shape={self.phi.shape}, cell={self.cell:g}, digest={self.digest})"


@dataclasses.dataclass(frozen=True)
class Config:
    """Static description of a simulation: sizes, box, time step, switches.

    dim              2 or 3
    capacity         C, the number of particle slots (alive + free pool)
    spacing          initial particle spacing Δx [m]
    support          kernel support radius h of a particle at the initial spacing [m]
    dt               fixed time step [s]
    lower, upper     the domain box [m]; its faces are solid walls
    gamma            Tait exponent (eq. 7)
    uniform_support  every particle has the support ``support`` (no adaptive sampling): pair
                     terms then use one kernel of that constant radius, which equals the
                     shooting–gathering average and costs half as much
    backend          where the pair passes run (``jaxsand.backends``): "numba", compiled parallel
                     loops on the CPU (values; gradients from the JAX code), or "jax"; a run on
                     an accelerator or in float64 resolves "numba" to "jax"
    pair_sum         how the JAX pair sums run: "scan" (a loop over neighbor slots) or "dense"
                     (one [C, K] gather); gradients run "dense" (``backends.jax_only``)
    neighbors        NeighborConfig
    sand             SandConfig
    water            the state may hold water; False leaves the water force pass and the
                     coupling out of the compiled step (``load_scene`` sets it where no body is
                     water and the sand is not porous; a flag if water appears anyway)
    skip_absent      stages skip a material the state does not hold, by a lax.cond on its
                     presence (``core.sweep.if_present``); False runs them as the switches
                     say. Reverse mode through such a cond stores the taken branch's residuals
                     as the cond's outputs, copied out of it, and the other branch fills them
                     with zeros; ``backends.jax_only`` turns it off
    colliders        ColliderField of the static colliders, or None (no colliders stage)
    porous           PorousConfig
    """

    dim: int
    capacity: int
    spacing: float
    support: float
    dt: float
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    gamma: float = 7.0
    uniform_support: bool = True
    backend: str = "numba"
    pair_sum: str = "scan"
    neighbors: NeighborConfig = NeighborConfig()
    sand: SandConfig = SandConfig()
    water: bool = True
    skip_absent: bool = True
    colliders: ColliderField | None = None
    porous: PorousConfig = PorousConfig()

    def __post_init__(self):
        if self.dim not in (2, 3):
            raise ValueError(f"Config.dim must be 2 or 3, got {self.dim}")
        if len(self.lower) != self.dim or len(self.upper) != self.dim:
            raise ValueError("Config.lower and Config.upper need one entry per dimension")
        if self.backend not in BACKENDS:
            raise ValueError(f"Config.backend must be one of {BACKENDS}, got {self.backend!r}")
        if self.pair_sum not in PAIR_SUMS:
            raise ValueError(f"Config.pair_sum must be one of {PAIR_SUMS}, got {self.pair_sum!r}")

    @property
    def search_radius(self) -> float:
        """Neighbor search radius: the largest support plus the Verlet skin."""
        return self.support + self.neighbors.skin

    @property
    def image_rows(self) -> int:
        """Rows of wall images: ``neighbors.wall_capacity``, or (2^d − 1) per particle slot."""
        if self.neighbors.wall_capacity is not None:
            return self.neighbors.wall_capacity
        return (2**self.dim - 1) * self.capacity

    @property
    def grid_shape(self) -> tuple[int, ...]:
        """Cells of the search grid per axis (cell edge >= search radius)."""
        r = self.search_radius
        return tuple(
            max(1, int((u - l) // r)) for l, u in zip(self.lower, self.upper, strict=False)
        )

    def replace(self, **changes) -> Config:
        """A copy with ``changes``; a dict for ``neighbors``, ``sand`` or ``porous`` changes those
        fields."""
        for key in ("neighbors", "sand", "porous"):
            if isinstance(changes.get(key), dict):
                changes[key] = getattr(self, key).replace(**changes[key])
        return dataclasses.replace(self, **changes)
